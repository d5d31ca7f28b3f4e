"""Semantic point clouds as binary little-endian PLY, streamed to disk.

Vertex layout (DESIGN.md): ``x y z`` float32, ``red green blue`` uchar, ``scalar_class`` uchar,
``scalar_confidence`` float32 — CloudCompare loads ``scalar_*`` as scalar fields. Header comments
carry the units, the reeffield version and the class table (``class <id> <name> #rrggbb``).

:class:`PlyStreamWriter` appends points to a temporary file as they are finalised (memory does not
grow with the dive) and on ``close`` writes the final file without the points above an uncertainty
threshold (the caller's: :class:`reeffield.fusion.CloudSamples`), atomically.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..classes import ClassTable
from ..errors import InputError, OutputError
from ..tsdf import Points

VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                   ("scalar_class", "u1"), ("scalar_confidence", "<f4")])
_RECORD = np.dtype(VERTEX.descr + [("uncertainty", "<f4")])


def _records(points: Points, dtype=_RECORD) -> np.ndarray:
    rec = np.empty(len(points), dtype)
    rec["x"], rec["y"], rec["z"] = points.xyz[:, 0], points.xyz[:, 1], points.xyz[:, 2]
    rec["red"], rec["green"], rec["blue"] = points.rgb[:, 0], points.rgb[:, 1], points.rgb[:, 2]
    rec["scalar_class"] = points.label
    rec["scalar_confidence"] = points.confidence
    if "uncertainty" in dtype.names:
        rec["uncertainty"] = points.uncertainty
    return rec


def header(n: int, units: str, version: str, classes: ClassTable, comments=()) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment reeffield {version}", f"comment units {units}"]
    lines += [f"comment {c}" for c in comments]
    lines += [f"comment class {c.id} {c.name.replace(' ', '_')} {c.hex}" for c in classes]
    lines += [f"element vertex {n}", "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue", "property uchar scalar_class",
              "property float scalar_confidence", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


class PlyStreamWriter:
    """Append point batches to a temporary file; ``close(threshold, ...)`` writes the final PLY
    without the points more uncertain than ``threshold`` and renames it onto ``path``.
    ``abort()`` leaves nothing behind."""

    def __init__(self, path: str | Path, units: str, version: str, classes: ClassTable,
                 body: Path | None = None, resume_count: int | None = None):
        """body: keep the points in this file (a resumable map's checkpoint folder) instead of a
        temporary one; it then outlives :meth:`abort` and :meth:`close`. resume_count: go on from
        the first ``resume_count`` points already in ``body`` (those after them are cut off)."""
        self.path = Path(path)
        self.units, self.version, self.classes = units, version, classes
        self.count = 0
        self.lower = None  # after close: (3,) f8 lowest x, y, z of the points written (None: none)
        self._keep_body = body is not None
        try:
            if body is None:
                fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".points", dir=self.path.parent)
                self._tmp = Path(tmp)
                self._f = os.fdopen(fd, "wb")
            elif resume_count is not None:
                self._tmp = Path(body)
                self._f = open(body, "r+b")
                if os.fstat(self._f.fileno()).st_size < resume_count * _RECORD.itemsize:
                    self._f.close()
                    raise OutputError(f"{body} holds fewer points than its checkpoint counts",
                                      f"remove {Path(body).parent} to start the map over")
                self._f.truncate(resume_count * _RECORD.itemsize)
                self._f.seek(0, os.SEEK_END)
                self.count = int(resume_count)
            else:
                self._tmp = Path(body)
                self._f = open(body, "wb")
        except FileNotFoundError:
            raise OutputError(f"the checkpoint's points {body} are missing",
                              f"remove {Path(body).parent} to start the map over") from None
        except OSError as e:
            raise OutputError(f"cannot write next to {self.path} ({e.strerror})", "choose a writable --out") from None

    def sync(self) -> int:
        """Make the points written so far durable (a checkpoint counts on them); returns their count."""
        self._f.flush()
        os.fsync(self._f.fileno())
        return self.count

    def append(self, points: Points) -> None:
        if len(points):
            self._f.write(_records(points).tobytes())
            self.count += len(points)

    def close(self, threshold: float = np.inf, comments=(),
              transform: tuple[np.ndarray, np.ndarray] | None = None) -> int:
        """Write the final PLY of the points whose uncertainty is at most ``threshold``, positions
        mapped by ``transform`` = (A 3x3, b) as A p + b; returns the number of points kept and
        leaves their lowest corner in ``lower``."""
        self._f.close()
        kept = 0
        chunk = 1 << 20
        with open(self._tmp, "rb") as src:
            for _ in range(0, self.count, chunk):
                rec = np.frombuffer(src.read(chunk * _RECORD.itemsize), _RECORD)
                kept += int((rec["uncertainty"] <= threshold).sum())
        fd, final_tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent)
        try:
            with os.fdopen(fd, "wb") as out, open(self._tmp, "rb") as src:
                out.write(header(kept, self.units, self.version, self.classes, comments))
                for _ in range(0, self.count, chunk):
                    rec = np.frombuffer(src.read(chunk * _RECORD.itemsize), _RECORD)
                    keep = np.ascontiguousarray(rec[rec["uncertainty"] <= threshold][list(VERTEX.names)]).astype(VERTEX)
                    if transform is not None:
                        A, b = transform
                        p = np.stack([keep["x"], keep["y"], keep["z"]], 1).astype(np.float64) @ np.asarray(A).T + b
                        keep["x"], keep["y"], keep["z"] = p[:, 0], p[:, 1], p[:, 2]
                    out.write(keep.tobytes())
                    if len(keep):
                        lo = np.array([keep["x"].min(), keep["y"].min(), keep["z"].min()], np.float64)
                        self.lower = lo if self.lower is None else np.minimum(self.lower, lo)
            os.chmod(final_tmp, 0o644)
            os.replace(final_tmp, self.path)
        finally:
            if os.path.exists(final_tmp):
                os.unlink(final_tmp)
            if not self._keep_body:
                self._tmp.unlink(missing_ok=True)
        return kept

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        if not self._keep_body:
            self._tmp.unlink(missing_ok=True)


# PLY's scalar types and their aliases
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "ascii"}


def read_header(path: str | Path) -> tuple[int, int, dict]:
    """(offset of the vertex data, vertex count, header info) of a PLY point cloud.

    info: ``units`` ("model units" unless a ``comment units`` line says), ``units_stated`` (whether
    one did), ``classes`` (the ``comment class`` table, [] if none), ``format`` ("<", ">" or "ascii")
    and ``dtype``, the vertex records as stored. reeffield's own layout (VERTEX) is read as it is; a
    cloud saved again by another program (CloudCompare writes ``scalar_class`` as float and drops
    the comments) is read by its header, as long as it has x, y, z and a class field."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head_bytes = f.read(1 << 16)
            size = os.fstat(f.fileno()).st_size
    except FileNotFoundError:
        raise InputError(f"point cloud not found: {path}", "check the path") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not a point cloud", "give a .ply written by reeffield map") from None
    marker = head_bytes.find(b"end_header")
    if not head_bytes.startswith(b"ply") or marker < 0:
        raise InputError(f"{path} is not a PLY file", "give a cloud written by reeffield map")
    eol = head_bytes.find(b"\n", marker)
    offset = eol + 1 if eol >= 0 else len(head_bytes)
    head = head_bytes[:marker].decode("ascii", "replace").replace("\r", "").splitlines()
    info: dict = {"units": "model units", "units_stated": False, "classes": [], "format": None}
    n, fields, element = 0, [], None
    for line in head:
        parts = line.split()
        if line.startswith("comment units "):
            info["units"], info["units_stated"] = line[len("comment units "):], True
        elif line.startswith("comment class ") and len(parts) >= 5:
            info["classes"].append(_class_line(parts, line, path))
        elif parts[:1] == ["format"] and len(parts) > 1:
            info["format"] = _FORMATS.get(parts[1])
        elif parts[:1] == ["element"] and len(parts) > 2:
            if element is None and parts[1] != "vertex":
                raise InputError(f"{path} stores {parts[1]} records before its points",
                                 "save the cloud alone (points only) as PLY")
            element = parts[1]
            if element == "vertex":
                if not parts[2].isdigit():
                    raise InputError(f"{path}: its point count '{parts[2]}' is not a whole number",
                                     "the header is damaged: write the cloud again")
                n = int(parts[2])
        elif parts[:1] == ["property"] and element == "vertex":
            if len(parts) != 3 or parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise InputError(f"{path}: cannot read the point property '{' '.join(parts[1:])}'",
                                 "save the cloud as a plain PLY point cloud")
            if any(parts[2] == name for name, _ in fields):
                raise InputError(f"{path}: the point property '{parts[2]}' is named twice",
                                 "the header is damaged: write the cloud again")
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    if info["format"] is None:
        raise InputError(f"{path} is a PLY of an unknown format", "save it as binary or ASCII PLY")
    names = {name for name, _ in fields}
    if not {"x", "y", "z"} <= names:
        raise InputError(f"{path} has no x, y, z point coordinates", "give a cloud written by reeffield map")
    if _class_field(names) is None:
        raise InputError(f"{path} has no class field (scalar_class)",
                         "give a cloud written by reeffield map, or keep its scalar fields when saving it elsewhere")
    order = "<" if info["format"] == "ascii" else info["format"]
    info["dtype"] = np.dtype([(name, order + t) for name, t in fields])
    if info["format"] != "ascii" and size - offset < n * info["dtype"].itemsize:
        raise InputError(f"{path} is truncated ({size - offset} bytes for {n} points)", "write the cloud again")
    return offset, n, info


def _class_line(parts: list[str], line: str, path: Path) -> dict:
    """One ``comment class ID NAME #RRGGBB`` line -> {id, name, color}; a damaged one is refused."""
    cid, name, hexcol = parts[2], parts[3], parts[4]
    ok = cid.isdigit() and int(cid) <= 255 and len(hexcol) == 7 and hexcol[0] == "#"
    try:
        color = [int(hexcol[i:i + 2], 16) for i in (1, 3, 5)] if ok else None
    except ValueError:
        color, ok = None, False
    if not ok or not name.isprintable():
        shown = line if len(line) <= 80 else line[:79] + "…"
        raise InputError(f"{path}: cannot read its class table line {shown!r}",
                         "the header is damaged: write the cloud again, or save it with reeffield's header")
    return {"id": int(cid), "name": name.replace("_", " "), "color": color}


def _class_field(names) -> str | None:
    """The name of the class property: reeffield's ``scalar_class``, or ``class`` as some programs
    save a scalar field back."""
    for name in ("scalar_class", "class", "scalar_Class", "Class"):
        if name in names:
            return name
    return None


def _as_vertex(raw: np.ndarray, path: Path) -> np.ndarray:
    """Records of any readable layout -> VERTEX records (colour 128 grey and confidence 1 where the
    file has none; a class stored as float must be a whole number 0-255)."""
    if raw.dtype == VERTEX:
        return raw
    names = raw.dtype.names
    v = np.empty(len(raw), VERTEX)
    for k in ("x", "y", "z"):
        v[k] = raw[k]
    for k in ("red", "green", "blue"):
        v[k] = raw[k] if k in names else 128
    cls = np.asarray(raw[_class_field(names)], np.float64)
    if len(cls) and (np.any(cls != np.round(cls)) or cls.min() < 0 or cls.max() > 255):
        raise InputError(f"{path}: its class field holds values that are not class ids (0-255)",
                         "give a cloud written by reeffield map, with its scalar_class field unchanged")
    v["scalar_class"] = cls
    v["scalar_confidence"] = raw["scalar_confidence"] if "scalar_confidence" in names else 1.0
    return v


def _read_records(f, info: dict, count: int) -> np.ndarray:
    if info["format"] != "ascii":
        raw = np.fromfile(f, info["dtype"], count=count)
    else:
        if count == 0:
            return np.empty(0, info["dtype"])
        lines = []
        for _ in range(count):  # stops at the end of the file, whatever count the header claims
            line = f.readline()
            if not line:
                break
            lines.append(line)
        if len(lines) < count or (lines and not lines[-1].strip()):
            raise InputError(f"{f.name} is truncated (fewer points than its header says)", "write the cloud again")
        try:
            values = np.loadtxt(lines, dtype=np.float64, ndmin=2)
        except ValueError:  # a line cut short, or a word where a number belongs
            raise InputError(f"{f.name}: a point's values cannot be read (truncated or damaged)",
                             "write the cloud again") from None
        if values.shape[1] != len(info["dtype"].names):
            raise InputError(f"{f.name}: a point has {values.shape[1]} values, the header names "
                             f"{len(info['dtype'].names)}", "write the cloud again")
        raw = np.empty(len(values), info["dtype"])
        with np.errstate(invalid="ignore", over="ignore"):  # out-of-range words are judged by _as_vertex
            for i, name in enumerate(info["dtype"].names):
                raw[name] = values[:, i]
    if len(raw) < count:
        raise InputError(f"{f.name} is truncated ({len(raw)} of {count} points)", "write the cloud again")
    return raw


def read_ply(path: str | Path) -> tuple[np.ndarray, dict]:
    """Read a PLY point cloud -> (vertex records with VERTEX fields, header info: units, classes)."""
    offset, n, info = read_header(path)
    with open(path, "rb") as f:
        f.seek(offset)
        return _as_vertex(_read_records(f, info, n), Path(path)), info


def ply_chunks(path: str | Path, chunk: int = 1 << 20):
    """The vertex records (VERTEX fields) of a PLY point cloud, ``chunk`` at a time (memory
    bounded by the chunk)."""
    offset, n, info = read_header(path)
    with open(path, "rb") as f:
        f.seek(offset)
        for start in range(0, n, chunk):
            yield _as_vertex(_read_records(f, info, min(chunk, n - start)), Path(path))


def ply_points(path: str | Path, transform=None, chunk: int = 1 << 20):
    """A re-iterable source of (xyz (n, 3) f8, rgb (n, 3) u1, label (n,) u1) chunks of a reeffield
    PLY, positions mapped by ``transform`` (a callable on (n, 3) f8) — what
    :func:`reeffield.ortho.ortho_grid_chunked` takes."""

    def chunks():
        for v in ply_chunks(path, chunk):
            with np.errstate(invalid="ignore", over="ignore"):
                xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
            yield (transform(xyz) if transform is not None else xyz,
                   np.stack([v["red"], v["green"], v["blue"]], 1), np.ascontiguousarray(v["scalar_class"]))

    return chunks
