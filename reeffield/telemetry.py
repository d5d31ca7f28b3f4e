"""GoPro telemetry (GPMF) from MP4 files, pure Python — no compiled parser, so it runs wherever
reeffield does (macOS and Windows field laptops included).

The ``gpmd`` track is found by walking the MP4 boxes with seeks (64-bit box sizes, ``co64`` chunk
offsets; ``moov`` usually comes after a multi-GB ``mdat``, which is never read). Its samples are
GPMF KLV payloads: 8-byte headers (FourCC, type char, struct size, big-endian repeat), data padded
to 4 bytes, big-endian, type 0 = nested, ``SCAL`` divides. GRAV / CORI / ACCL / ... samples get
times from the track's sample table, spread uniformly over each payload. Camera model, firmware,
lens mode and stabilisation come from ``udta`` (``FIRM`` and the global ``GPMF`` box). Chapters of
one recording become one timeline. A truncated or corrupt track gives warnings and what could be
read — never an exception.

Axes: GRAV is reported in the camera frame; for an upright camera it is ≈ (0, 1, 0), i.e. x right,
y down, z forward — the OpenCV frame reeffield uses (checked on the GoPro MAX sample).
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("reeffield")

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"udta", b"edts", b"dinf"}
WANTED = {"GRAV", "CORI", "IORI", "ACCL", "GYRO", "MAGN", "GPS5", "GPS9"}
_TYPES = {"b": ("b", 1), "B": ("B", 1), "c": ("c", 1), "d": ("d", 8), "f": ("f", 4), "F": ("4s", 4), "j": ("q", 8),
          "J": ("Q", 8), "l": ("i", 4), "L": ("I", 4), "q": ("i", 4), "Q": ("q", 8), "s": ("h", 2), "S": ("H", 2)}
# lens modes (VFOV) that a pinhole model cannot describe
NON_PINHOLE = {"S": "SuperView", "H": "HyperView", "M": "Max SuperView", "X": "wide 360 / fisheye"}


class GpmfError(ValueError):
    pass


@dataclass
class KLV:
    key: str
    type: str
    size: int
    repeat: int
    raw: bytes = b""
    children: list = field(default_factory=list)

    def values(self) -> np.ndarray | str | list:
        """Decoded data: (repeat, elements) float/int array, or a string for type c/U."""
        if self.type in ("c", "U"):
            return _text(self.raw[: self.size * self.repeat])
        if self.type not in _TYPES:
            return self.raw
        fmt, width = _TYPES[self.type]
        if self.type == "F":
            n = self.size // 4
            return [_text(self.raw[i * 4:i * 4 + 4]) for i in range(n * self.repeat)]
        n = self.size // width
        count = n * self.repeat
        if count == 0:
            return np.zeros((0, 0))
        with np.errstate(invalid="ignore", over="ignore"):  # damaged values are judged by their use
            arr = np.frombuffer(self.raw[: count * width], dtype=np.dtype(">" + fmt)).astype(np.float64)
        if self.type == "q":
            arr = arr / 65536.0
        elif self.type == "Q":
            arr = arr / 4294967296.0
        return arr.reshape(self.repeat, n)


def _text(raw: bytes) -> str:
    """A GPMF or ``udta`` string: up to its first NUL, printable characters only (a corrupt file's
    control bytes must not reach the terminal or the report)."""
    return "".join(c for c in raw.split(b"\x00")[0].decode("latin-1") if c.isprintable()).strip()


def parse_klv(buf: bytes, start: int = 0, end: int | None = None) -> list[KLV]:
    """Parse a GPMF byte string into a KLV tree. Raises GpmfError on a malformed header."""
    end = len(buf) if end is None else end
    out = []
    off = start
    while off + 8 <= end:
        key_b = buf[off:off + 4]
        if key_b == b"\x00\x00\x00\x00":
            break  # padding at the end of a payload
        try:
            key = key_b.decode("ascii")
        except UnicodeDecodeError:
            raise GpmfError(f"bad FourCC at byte {off}") from None
        typ = buf[off + 4]
        size = buf[off + 5]
        repeat = struct.unpack(">H", buf[off + 6:off + 8])[0]
        length = size * repeat
        padded = (length + 3) & ~3
        if off + 8 + padded > end:
            raise GpmfError(f"KLV {key} at byte {off} runs past the payload")
        item = KLV(key, chr(typ) if typ else "\x00", size, repeat)
        if typ == 0:
            item.children = parse_klv(buf, off + 8, off + 8 + length)
        else:
            item.raw = buf[off + 8:off + 8 + length]
        out.append(item)
        off += 8 + padded
    return out


# --- MP4 boxes ---------------------------------------------------------------------------------

def _iter_boxes(f, start: int, end: int):
    """(type, payload offset, payload size) of the boxes in [start, end) of an open file."""
    off = start
    while off + 8 <= end:
        f.seek(off)
        head = f.read(16)
        if len(head) < 8:
            return
        size, typ = struct.unpack(">I4s", head[:8])
        hdr = 8
        if size == 1:
            if len(head) < 16:
                return
            size = struct.unpack(">Q", head[8:16])[0]
            hdr = 16
        elif size == 0:
            size = end - off
        if size < hdr:
            raise GpmfError(f"box {typ!r} at {off} has an impossible size {size}")
        yield typ, off + hdr, size - hdr
        off += size


def top_level_boxes(path: str | Path) -> list[bytes]:
    """Types of a file's top-level MP4 boxes, in order ([] for a file that is not one; a box that
    claims more bytes than the file holds still counts). Reads the 16-byte headers only."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            return [typ for typ, _, _ in _iter_boxes(f, 0, f.tell())]
    except (OSError, GpmfError):
        return []


def _children(f, off: int, size: int) -> dict:
    out: dict = {}
    for typ, o, s in _iter_boxes(f, off, off + size):
        out.setdefault(typ, []).append((o, s))
    return out


def _read(f, off: int, size: int) -> bytes:
    # a damaged box or sample size can claim exabytes: never ask the file for more than it holds
    if off < 0 or size < 0 or off + size > os.fstat(f.fileno()).st_size:
        raise GpmfError("file ends inside a box (truncated?)")
    f.seek(off)
    data = f.read(size)
    if len(data) < size:
        raise GpmfError("file ends inside a box (truncated?)")
    return data


@dataclass
class _Track:
    handler: bytes
    fmt: bytes
    timescale: int
    sample_sizes: list
    sample_offsets: list
    sample_durations: list
    duration: float


def _sample_table(f, stbl_off: int, stbl_size: int):
    kids = _children(f, stbl_off, stbl_size)
    f.seek(0, 2)
    max_samples = f.tell()  # a sample is at least a byte of the file

    def box(name):
        if name not in kids:
            return None
        o, s = kids[name][0]
        return _read(f, o, s)

    stsd = box(b"stsd")
    fmt = stsd[12:16] if stsd and len(stsd) >= 16 else b""
    # every count below is bounded by the bytes that could hold it: a damaged table claiming
    # billions of entries must not become a billion-element list
    sizes = []
    stsz = box(b"stsz")
    if stsz:
        uniform, count = struct.unpack(">II", stsz[4:12])
        if uniform:
            sizes = [uniform] * min(count, max_samples)
        else:
            sizes = list(struct.unpack(f">{count}I", _entries(stsz, 12, count, 4)))
    offsets_chunks = []
    if box(b"co64") is not None:
        co = box(b"co64")
        n = struct.unpack(">I", co[4:8])[0]
        offsets_chunks = list(struct.unpack(f">{n}Q", _entries(co, 8, n, 8)))
    elif box(b"stco") is not None:
        co = box(b"stco")
        n = struct.unpack(">I", co[4:8])[0]
        offsets_chunks = list(struct.unpack(f">{n}I", _entries(co, 8, n, 4)))
    stsc = box(b"stsc")
    runs = []
    if stsc:
        n = struct.unpack(">I", stsc[4:8])[0]
        _entries(stsc, 8, n, 12)
        runs = [struct.unpack(">III", stsc[8 + 12 * i:20 + 12 * i]) for i in range(n)]
    # expand sample-to-chunk into per-sample file offsets
    offsets = []
    s = 0
    for ci, chunk_off in enumerate(offsets_chunks):
        per_chunk = 1
        for first, spc, _ in runs:
            if ci + 1 >= first:
                per_chunk = spc
        o = chunk_off
        for _ in range(per_chunk):
            if s >= len(sizes):
                break
            offsets.append(o)
            o += sizes[s]
            s += 1
    durations = []
    stts = box(b"stts")
    if stts:
        n = struct.unpack(">I", stts[4:8])[0]
        _entries(stts, 8, n, 8)
        for i in range(n):
            cnt, delta = struct.unpack(">II", stts[8 + 8 * i:16 + 8 * i])
            durations += [delta] * min(cnt, len(sizes) - len(durations))
            if len(durations) >= len(sizes):
                break
    return fmt, sizes, offsets, durations


def _entries(table: bytes, start: int, count: int, width: int) -> bytes:
    """The ``count`` entries of ``width`` bytes from ``start`` of a sample table box; GpmfError if
    the box is shorter than its count says."""
    if count * width > len(table) - start:
        raise GpmfError(f"a sample table claims {count} entries in {len(table)} bytes")
    return table[start:start + count * width]


def _tracks(f, moov_off: int, moov_size: int) -> list[_Track]:
    tracks = []
    for typ, o, s in _iter_boxes(f, moov_off, moov_off + moov_size):
        if typ != b"trak":
            continue
        trak = _children(f, o, s)
        if b"mdia" not in trak:
            continue
        mdia = _children(f, *trak[b"mdia"][0])
        hdlr = _read(f, *mdia[b"hdlr"][0]) if b"hdlr" in mdia else b""
        handler = hdlr[8:12] if len(hdlr) >= 12 else b""
        timescale, duration = 1, 0.0
        if b"mdhd" in mdia:
            mdhd = _read(f, *mdia[b"mdhd"][0])
            if mdhd[0] == 1:
                timescale, dur = struct.unpack(">IQ", mdhd[20:32])
            else:
                timescale, dur = struct.unpack(">II", mdhd[12:20])
            timescale = max(timescale, 1)  # a damaged mdhd's 0 would divide every sample time
            duration = dur / timescale
        if b"minf" not in mdia:
            continue
        minf = _children(f, *mdia[b"minf"][0])
        if b"stbl" not in minf:
            continue
        fmt, sizes, offsets, durations = _sample_table(f, *minf[b"stbl"][0])
        tracks.append(_Track(handler, fmt, timescale, sizes, offsets, durations, duration))
    return tracks


# --- the result ----------------------------------------------------------------------------------

@dataclass
class Stream:
    """Samples of one stream: times (N,) seconds from the dive's start, values (N, k) scaled."""

    key: str
    times: np.ndarray
    values: np.ndarray
    units: str = ""


@dataclass
class Telemetry:
    camera: str | None = None
    firmware: str | None = None
    lens: str | None = None  # VFOV code: W wide, L linear, N narrow, S SuperView, H HyperView, ...
    fov_deg: float | None = None
    stabilization: str | None = None  # EISE: Y / N (HyperSmooth / electronic stabilisation)
    streams: dict = field(default_factory=dict)
    payloads: int = 0
    warnings: list = field(default_factory=list)
    sources: list = field(default_factory=list)

    @property
    def has_gravity(self) -> bool:
        return "GRAV" in self.streams and len(self.streams["GRAV"].times) > 0

    def gravity_at(self, times: np.ndarray) -> np.ndarray:
        """Unit gravity (M, 3) in the camera frame at ``times`` (linear interpolation)."""
        g = self.streams["GRAV"]
        out = np.stack([np.interp(times, g.times, g.values[:, i]) for i in range(3)], 1)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)

    def summary(self) -> str:
        parts = [f"{k} ({len(s.times)})" for k, s in sorted(self.streams.items())]
        return ", ".join(parts) if parts else "none"


def _scale_of(strm: list[KLV], n_elems: int) -> np.ndarray:
    for k in strm:
        if k.key == "SCAL":
            vals = k.values()
            if not isinstance(vals, np.ndarray):  # a SCAL of text or an unknown type: no usable scale
                continue
            v = vals.ravel()
            v = np.where((v == 0) | ~np.isfinite(v), 1.0, v)
            if len(v) == 1:
                return np.full(n_elems, v[0])
            if len(v) == n_elems:
                return v
    return np.ones(n_elems)


def _streams_of_payload(tree: list[KLV]) -> dict[str, np.ndarray]:
    """{key: (n, k) scaled values} for the wanted streams of one payload."""
    out: dict[str, list] = {}
    for devc in tree:
        if devc.key != "DEVC":
            continue
        for strm in devc.children:
            if strm.key != "STRM":
                continue
            for item in strm.children:
                if item.key in WANTED and item.type in _TYPES:
                    vals = item.values()
                    if not isinstance(vals, np.ndarray) or vals.size == 0:
                        continue
                    vals = vals / _scale_of(strm.children, vals.shape[1])[None, :]
                    out.setdefault(item.key, []).append(vals)
    # a damaged payload can give one stream rows of different widths: keep the common columns
    return {k: np.concatenate([a[:, :min(a.shape[1] for a in v)] for a in v]) for k, v in out.items()}


def _udta_info(tel: Telemetry, f, udta_off: int, udta_size: int) -> None:
    kids = _children(f, udta_off, udta_size)
    if b"FIRM" in kids:
        tel.firmware = _text(_read(f, *kids[b"FIRM"][0])) or None
    if b"GPMF" not in kids:
        return
    try:
        tree = parse_klv(_read(f, *kids[b"GPMF"][0]))
    except GpmfError as e:
        tel.warnings.append(f"udta GPMF is corrupt ({e})")
        return

    def walk(items):
        for it in items:
            if it.children:
                walk(it.children)
            elif it.key == "MINF":
                tel.camera = str(it.values())
            elif it.key == "VFOV":
                tel.lens = str(it.values())
            elif it.key == "EISE":
                tel.stabilization = str(it.values())
            elif it.key == "ZFOV":
                v = it.values()
                tel.fov_deg = float(np.asarray(v).ravel()[0]) if isinstance(v, np.ndarray) and v.size else None

    walk(tree)


def read_telemetry(paths, chapter_durations: list[float] | None = None) -> Telemetry:
    """Telemetry of one recording (several chapters play back to back). Never raises for bad
    telemetry: problems become warnings."""
    tel = Telemetry()
    t0 = 0.0
    parts: dict[str, list] = {}
    for ci, path in enumerate(Path(p) for p in paths):
        tel.sources.append(str(path))
        offset = t0
        try:
            with open(path, "rb") as f:
                f.seek(0, 2)
                end = f.tell()
                moov = next(((o, s) for typ, o, s in _iter_boxes(f, 0, end) if typ == b"moov"), None)
                if moov is None:
                    tel.warnings.append(f"{path.name}: no moov box (not an MP4, or truncated)")
                    continue
                kids = _children(f, *moov)
                if b"udta" in kids and ci == 0:
                    _udta_info(tel, f, *kids[b"udta"][0])
                tracks = _tracks(f, *moov)
                video = next((t for t in tracks if t.handler == b"vide"), None)
                length = chapter_durations[ci] if chapter_durations else (video.duration if video else 0.0)
                gpmd = next((t for t in tracks if t.fmt == b"gpmd"), None)
                if gpmd is None:
                    t0 += length
                    continue
                t = 0.0
                for i, (o, s) in enumerate(zip(gpmd.sample_offsets, gpmd.sample_sizes)):
                    dur = gpmd.sample_durations[i] / gpmd.timescale if i < len(gpmd.sample_durations) else 1.0
                    try:
                        payload = _read(f, o, s)
                        streams = _streams_of_payload(parse_klv(payload))
                    except GpmfError as e:
                        tel.warnings.append(f"{path.name}: telemetry payload {i} is unreadable ({e}); "
                                            "the rest is used")
                        t += dur
                        continue
                    tel.payloads += 1
                    for key, vals in streams.items():
                        n = len(vals)
                        times = offset + t + dur * np.arange(n) / n
                        parts.setdefault(key, []).append((times, vals))
                    t += dur
                t0 += length or t
        except (OSError, GpmfError, struct.error, IndexError, KeyError) as e:
            tel.warnings.append(f"{path.name}: telemetry could not be read ({e}); using vision only")
    for key, chunks in parts.items():
        k = min(c[1].shape[1] for c in chunks)
        tel.streams[key] = Stream(key, np.concatenate([c[0] for c in chunks]),
                                  np.concatenate([c[1][:, :k] for c in chunks]))
    if tel.payloads == 0 and not tel.warnings:
        tel.warnings.append("no GoPro telemetry in the video (re-exported or not a GoPro file); using vision only")
    elif tel.payloads and not tel.has_gravity:
        tel.warnings.append("the telemetry has no gravity stream (GRAV needs a HERO8 Black, MAX or newer); "
                            "levelling from the cloud's dominant plane")
    if tel.lens in NON_PINHOLE:
        tel.warnings.append(f"lens mode {NON_PINHOLE[tel.lens]} is not a pinhole lens: use Linear mode for mapping, "
                            "or give --camera with a calibration of this mode")
    if tel.stabilization == "Y":
        tel.warnings.append("HyperSmooth / electronic stabilisation was on: frames are warped, which bends poses "
                            "and intrinsics; turn it off for surveys")
    return tel
