"""reeffield — dive video to semantic 3D reef maps, offline, on a laptop CPU.

The runtime never imports torch; training and conversion live in ``export/``.
"""

import os
import tempfile

__version__ = "0.1.0"

__all__ = ["__version__"]


def numba_cache_dir(package_dir: str, home: str, env: dict) -> str | None:
    """Where numba should cache reeffield's compiled functions, if not where it looks by itself.

    numba caches next to the source (``__pycache__``) or, where that is read-only (a system-wide
    install), under the user's home; with neither writable (a service account, a read-only home)
    every compiled function raised at first use. Then the cache goes to a private folder of the
    system's temporary directory. Returns None when numba's own choice works (or the user set
    ``NUMBA_CACHE_DIR``)."""
    if env.get("NUMBA_CACHE_DIR"):
        return None
    if _writable(os.path.join(package_dir, "__pycache__")) or _writable(package_dir):
        return None
    xdg = env.get("XDG_CACHE_HOME") or os.path.join(home, ".cache")
    for candidate in (os.path.join(xdg, "numba"), xdg, home):
        if _writable(candidate):
            return None
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"reeffield-numba-{uid}")


def _writable(path: str) -> bool:
    return os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)


# before any reeffield module imports numba (it reads NUMBA_CACHE_DIR when it loads)
_cache = numba_cache_dir(os.path.dirname(os.path.abspath(__file__)), os.path.expanduser("~"), dict(os.environ))
if _cache:
    os.environ["NUMBA_CACHE_DIR"] = _cache


def map_video(videos, out, config=None, force: bool = False, progress=None):
    """Map a dive: ``videos`` (one path, or a recording's chapters in order) into ``out`` (the
    cloud, e.g. ``reef.ply``; every other output goes next to it), as ``reeffield map`` does.

    ``config``: a :class:`reeffield.config.MapConfig` (default: the balanced preset; start from
    ``preset("fast")`` and ``with_overrides(cfg, **{"depth.rate_fps": 10})``); ``progress``: a
    callable ``(stage, done, total)``. Returns a RunResult: ``paths`` (role -> file) and ``record``
    (a :class:`reeffield.record.RunRecord`: what ``reef.run.json`` holds). Raises ReeffieldError
    subclasses for bad input."""
    from pathlib import Path

    from .config import preset
    from .pipeline import run

    paths = [videos] if isinstance(videos, (str, os.PathLike)) else list(videos)
    return run(config or preset("balanced"), [Path(v) for v in paths], Path(out), force=force, progress=progress)


_LAZY = {"MapConfig": "config", "preset": "config", "with_overrides": "config", "cover_from_cloud": "cover",
         "RunResult": "pipeline", "RunRecord": "record", "ReeffieldError": "errors"}
__all__ += ["map_video", *_LAZY]


def __getattr__(name):
    # the API's names load their modules on first use: `import reeffield` (and the CLI's --help)
    # stays free of numba and onnxruntime
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'reeffield' has no attribute {name!r}")
