"""Checkpoints of a long map (``reeffield map --resume``), and the key a map's inputs are known by.

A checkpoint is everything stage 2 (tracking and fusion) holds in memory at a frame boundary: the
depth-pose window, the depth sweep's window, the TSDF's live blocks, the camera path, what was noted
of the streamed cloud, marker sightings, timings. The cloud's finished blocks are already on disk
(the stream file beside it); the checkpoint records how many points of it count. So a kill costs
what was mapped since the last checkpoint, and a resumed map is the uninterrupted one: every
stateful step is a deterministic function of its state and the frames that follow.

The state is a tree of dicts, lists, numbers, strings and numpy arrays, stored as one ``.npz``
(no pickle: a checkpoint is data, never code). It is written to a temporary name, synced and
renamed, so a kill while writing leaves the previous checkpoint whole.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import OutputError

FORMAT = 1
SAMPLE = 1 << 20  # bytes read from each file's head, middle and tail for its content key


def content_key(files: list[Path], models: list[str], config: dict) -> str:
    """The key a map's inputs are known by: its files' names, sizes and sampled content, the models'
    sha256, the configuration. Reading 3 MiB a file keeps a 4 GB chapter's key to milliseconds."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f)
        size = f.stat().st_size
        h.update(f"{f.name}:{size}".encode())
        with open(f, "rb") as fh:
            for at in (0, max(0, size // 2 - SAMPLE // 2), max(0, size - SAMPLE)):
                fh.seek(at)
                h.update(fh.read(SAMPLE))
    h.update(json.dumps({"models": models, "config": config}, sort_keys=True).encode())
    return h.hexdigest()


def pack(tree) -> tuple[object, dict[str, np.ndarray]]:
    """(JSON-able skeleton, arrays): every numpy array of ``tree`` replaced by {"@": name}."""
    arrays: dict[str, np.ndarray] = {}

    def walk(x):
        if isinstance(x, np.ndarray):
            name = f"a{len(arrays)}"
            arrays[name] = x
            return {"@": name}
        if isinstance(x, dict):
            if "@" in x:
                raise ValueError("a checkpoint dict may not have the key '@'")
            return {str(k): walk(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v) for v in x]
        if isinstance(x, np.generic):
            return x.item()
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        raise TypeError(f"cannot checkpoint a {type(x).__name__}")

    return walk(tree), arrays


def unpack(skeleton, arrays) -> object:
    """The tree :func:`pack` took apart (tuples come back as lists)."""

    def walk(x):
        if isinstance(x, dict):
            if set(x) == {"@"}:
                return arrays[x["@"]]
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(skeleton)


class Checkpoints:
    """The checkpoint folder of one map (``reef.resume/`` beside ``reef.ply``): ``state.npz`` and
    the cloud's stream file ``cloud.points`` it counts into."""

    def __init__(self, folder: Path, key: str):
        self.folder = Path(folder)
        self.key = key
        self.state_path = self.folder / "state.npz"
        self.body_path = self.folder / "cloud.points"

    def exists(self) -> bool:
        return self.state_path.is_file()

    def saved_key(self) -> str | None:
        """The key of the map the folder's checkpoint belongs to (None: no readable checkpoint)."""
        try:
            with np.load(self.state_path, allow_pickle=False) as z:
                return json.loads(bytes(z["__meta__"]).decode())["key"]
        except (OSError, ValueError, KeyError):
            return None

    def load(self) -> dict | None:
        """The saved state (None: none). A checkpoint of another map raises (see saved_key)."""
        if not self.exists():
            return None
        try:
            with np.load(self.state_path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["__meta__"]).decode())
                arrays = {k: z[k] for k in z.files if k != "__meta__"}
        except (OSError, ValueError, KeyError) as e:
            raise OutputError(f"the checkpoint {self.state_path} cannot be read ({e})",
                              f"remove {self.folder} to start the map over") from None
        if meta.get("format") != FORMAT or meta.get("key") != self.key:
            raise OutputError(f"{self.folder} holds a checkpoint of another map (other inputs, models or settings)",
                              "pass --force to start over, or resume with the options it was started with")
        return unpack(meta["state"], arrays)

    def save(self, state: dict) -> int:
        """Write ``state`` atomically; returns its size in bytes."""
        skeleton, arrays = pack(state)
        meta = json.dumps({"format": FORMAT, "key": self.key, "state": skeleton}).encode()
        self.folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".state.", suffix=".npz", dir=self.folder)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, __meta__=np.frombuffer(meta, np.uint8), **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.state_path)
        except OSError as e:
            raise OutputError(f"cannot write the checkpoint in {self.folder} ({e.strerror})",
                              "free some disk space, or map without --resume") from None
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return self.state_path.stat().st_size

    def remove(self) -> None:
        """The map is done: its checkpoint goes."""
        for p in (self.state_path, self.body_path):
            p.unlink(missing_ok=True)
        for stale in self.folder.glob(".state.*.npz"):
            stale.unlink(missing_ok=True)
        try:
            self.folder.rmdir()
        except OSError:
            pass
