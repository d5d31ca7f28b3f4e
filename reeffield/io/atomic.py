"""Atomic outputs: write to a temporary sibling, then rename, so a failed run leaves no half file."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from ..errors import OutputError


def check_writable(path: Path, force: bool) -> None:
    """Refuse an existing output without ``force`` and a folder we cannot write into."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a folder", f"give --out a file name inside it, e.g. {path}/reef.ply")
    if path.exists() and not force:
        raise OutputError(f"{path} already exists", "pass --force to overwrite it, or choose another --out")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        what = "is a file, not a folder" if parent.exists() else "does not exist"
        raise OutputError(f"output folder {parent} {what}", "create the folder first or choose another --out")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"cannot write into {parent}", "choose a writable --out location")


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to ``path``; on success it is renamed onto ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextmanager
def atomic_dir(path: str | Path, force: bool = False):
    """Yield a temporary folder next to ``path``; on success it replaces ``path``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} exists and is not a folder", "choose another --out")
    if path.exists() and any(path.iterdir()) and not force:
        raise OutputError(f"{path} already exists and is not empty", "pass --force to replace it, or choose another --out")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=parent))
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private; the result should look like mkdir's
    except OSError as e:
        raise OutputError(f"cannot create {path} ({e.strerror})", "choose a writable --out location") from None
    try:
        yield tmp
        if path.exists():
            old = parent / f".{path.name}.old"
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def output_folder(folder: Path):
    """Create ``folder`` (and missing parents) if it does not exist; if the block then fails, remove
    again the folders it created while they are empty, so a refused run leaves nothing."""
    folder = Path(folder) if str(folder) else Path(".")
    created = []
    p = folder
    while not p.exists():
        created.append(p)
        p = p.parent
    if p.exists() and not p.is_dir():
        raise OutputError(f"output folder {p} is a file, not a folder", "choose another --out")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create the output folder {folder} ({e.strerror})",
                          "choose a writable --out location") from None
    try:
        yield folder
    except BaseException:
        for d in created:  # deepest first
            try:
                d.rmdir()
            except OSError:
                break
        raise


def _journal_path(first: Path) -> Path:
    return first.parent / f".{first.name}.commit"


def recover(finals) -> None:
    """What a run killed outright (SIGKILL, power loss) left beside ``finals``: finish the renames of
    an interrupted commit (its journal), then remove stale staged and temporary files of these
    names. Call only while holding the OutputLock on them."""
    finals = [Path(f) for f in finals]
    journal = _journal_path(finals[0])
    if journal.exists():
        try:
            pairs = json.loads(journal.read_text())
        except (OSError, ValueError):
            pairs = []
        for tmp, final in pairs:
            if not tmp:  # an earlier run's output this commit supersedes without rewriting
                Path(final).unlink(missing_ok=True)
            elif Path(tmp).exists():
                os.replace(tmp, final)
        journal.unlink()
    for final in finals:
        for pattern in (f".{final.name}.*.staged", f".{final.name}.*.partial", f"..{final.name}.*"):
            for stale in final.parent.glob(pattern):
                if stale.is_file():
                    stale.unlink()


class OutputLock:
    """An exclusive lock on one output name for the life of a run (``.NAME.lock`` beside it, held
    with flock): a second ``reeffield map`` into the same ``--out`` is refused at once instead of
    overwriting the first one's results. The lock file is removed on release. Where flock does not
    exist (Windows) no lock is taken."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.lock_path = self.path.parent / f".{self.path.name}.lock"
        self._fd: int | None = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return
        while True:
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                raise OutputError(f"cannot write next to {self.path} ({e.strerror})", "choose a writable --out") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise OutputError(f"another reeffield run is writing {self.path}",
                                  "wait for it to finish, or choose another --out") from None
            # the holder before us may have removed the file after we opened it: lock the one on disk
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                return
            os.close(fd)

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.lock_path.unlink()
        except FileNotFoundError:
            pass
        os.close(self._fd)  # closing drops the flock
        self._fd = None


class StagedOutputs:
    """The outputs of one run, each written to a hidden sibling (``staged[role]``) and renamed onto
    its name only by :meth:`commit`, all together at the end, so a run that fails or is stopped at
    any point before it leaves the earlier results as they were and nothing of its own. Used as a
    context manager: takes the :class:`OutputLock` on the first output, removes what was staged
    unless committed, releases the lock.

    ``finals`` maps roles to output paths; ``force`` allows replacing outputs that exist."""

    def __init__(self, finals: dict[str, Path], force: bool = False):
        self.finals = {k: Path(v) for k, v in finals.items()}
        self.force = force
        self._staged: dict[str, Path] = {}
        self._lock = OutputLock(next(iter(self.finals.values())))
        self.committed = False

    def __enter__(self) -> "StagedOutputs":
        self._lock.acquire()
        try:
            recover(self.finals.values())
        except BaseException:
            self._lock.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            if not self.committed:
                self.abort()
        finally:
            self._lock.release()

    def __getitem__(self, role: str) -> Path:
        """The staged path of ``role`` (reserved on first use; written by the caller)."""
        if role not in self._staged:
            final = self.finals[role]
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".staged", dir=final.parent)
            except OSError as e:
                raise OutputError(f"cannot write next to {final} ({e.strerror})", "choose a writable --out") from None
            os.close(fd)
            os.unlink(tmp)  # only the name is reserved: a writer that renames onto it finds no file
            self._staged[role] = Path(tmp)
        return self._staged[role]

    def commit(self) -> list[Path]:
        """Rename every staged file that was written onto its output name; returns those outputs.
        Refuses (and removes the staged files) if an output appeared meanwhile and ``force`` is off.
        With ``force``, an output of an earlier run that this one did not write (a mosaic, markers)
        is removed in the same step: it described the map that is being replaced."""
        written = [(role, tmp) for role, tmp in self._staged.items() if tmp.exists()]
        superseded = [] if not self.force else [
            final for role, final in self.finals.items()
            if final.exists() and role not in {r for r, _ in written}]
        if not self.force:
            for role, _ in written:
                if self.finals[role].exists():
                    raise OutputError(f"{self.finals[role]} appeared while this run was working",
                                      "pass --force to overwrite it, or choose another --out")
        # the journal makes the renames one step: a run killed between two of them is completed by
        # the next run into the same output (recover), so the outputs are all old or all new
        journal = _journal_path(next(iter(self.finals.values())))
        write_text_atomic(journal, json.dumps([[str(tmp), str(self.finals[role])] for role, tmp in written]
                                              + [["", str(final)] for final in superseded]))
        for role, tmp in written:
            os.replace(tmp, self.finals[role])
        for final in superseded:
            final.unlink(missing_ok=True)
        journal.unlink()
        self.committed = True
        return [self.finals[role] for role, _ in written]

    def abort(self) -> None:
        for tmp in self._staged.values():
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
