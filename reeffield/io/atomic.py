"""Atomic outputs: write to a temporary sibling, then rename, so a failed run leaves no half file."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from ..errors import OutputError


def check_writable(path: Path, force: bool) -> None:
    """Refuse an existing output without ``force`` and a folder we cannot write into."""
    path = Path(path)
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
