"""Write GoPro telemetry: GPMF payloads and a ``gpmd`` track appended to an MP4.

Synthetic dives carry the gravity stream a HERO10 records (GRAV, one sample per frame, in the
camera frame, SCAL 32767), in a ``gpmd`` metadata track, plus ``udta`` FIRM and GPMF boxes, laid
out as GoPro does: ``moov`` after the media data. The MP4 written by ffmpeg has its ``moov`` last;
we cut it off, append an ``mdat`` with the payloads (64-bit size on request), and write the
``moov`` again with one more ``trak`` (chunk offsets in ``co64`` on request), so the video track's
offsets stay valid.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np


def klv(key: str, type_char: str, size: int, repeat: int, data: bytes) -> bytes:
    body = data + b"\x00" * ((-len(data)) % 4)
    return key.encode("ascii") + struct.pack(">cBH", type_char.encode("ascii"), size, repeat) + body


def nest(key: str, children: list[bytes]) -> bytes:
    data = b"".join(children)  # children are 4-byte aligned already
    return key.encode("ascii") + struct.pack(">BBH", 0, 1, len(data)) + data


def string(key: str, text: str) -> bytes:
    raw = text.encode("latin-1")
    return klv(key, "c", len(raw), 1, raw)


def gravity_payload(gravity: np.ndarray, device: str = "reeffield synth") -> bytes:
    """One payload (typically one second) of unit gravity vectors (n, 3) in the camera frame."""
    g = np.round(np.clip(gravity, -1, 1) * 32767).astype(">i2")
    accl = np.round(np.clip(gravity * 9.81, -30, 30) * 418).astype(">i2")  # GoPro ACCL scale 418
    strm_grav = nest("STRM", [string("STNM", "Gravity Vector"), klv("SCAL", "s", 2, 1, struct.pack(">h", 32767)),
                              klv("GRAV", "s", 6, len(g), g.tobytes())])
    strm_accl = nest("STRM", [string("STNM", "Accelerometer"), string("SIUN", "m/s2"),
                              klv("SCAL", "s", 2, 1, struct.pack(">h", 418)), klv("ACCL", "s", 6, len(accl), accl.tobytes())])
    return nest("DEVC", [klv("DVID", "L", 4, 1, struct.pack(">I", 1)), string("DVNM", device), strm_accl, strm_grav])


def udta_gpmf(camera: str, lens: str, fov_deg: float, stabilization: str) -> bytes:
    return nest("DEVC", [string("MINF", camera), string("VFOV", lens), klv("ZFOV", "f", 4, 1, struct.pack(">f", fov_deg)),
                         string("EISE", stabilization)])


def box(typ: bytes, payload: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(payload), typ) + payload


def full_box(typ: bytes, version: int, flags: int, payload: bytes) -> bytes:
    return box(typ, struct.pack(">I", (version << 24) | flags) + payload)


def _top_boxes(f):
    f.seek(0, 2)
    end = f.tell()
    off = 0
    while off + 8 <= end:
        f.seek(off)
        size, typ = struct.unpack(">I4s", f.read(8))
        hdr = 8
        if size == 1:
            size = struct.unpack(">Q", f.read(8))[0]
            hdr = 16
        elif size == 0:
            size = end - off
        yield typ, off, hdr, size
        off += size


def _gpmd_trak(track_id: int, sizes: list[int], offsets: list[int], durations: list[int], timescale: int,
               co64: bool) -> bytes:
    total = sum(durations)
    tkhd = full_box(b"tkhd", 0, 3, struct.pack(">IIIII", 0, 0, track_id, 0, total * 1000 // timescale)
                    + b"\x00" * 8 + struct.pack(">hhhh", 0, 0, 0, 0)
                    + struct.pack(">9i", 0x10000, 0, 0, 0, 0x10000, 0, 0, 0, 0x40000000) + struct.pack(">II", 0, 0))
    mdhd = full_box(b"mdhd", 0, 0, struct.pack(">IIIIHH", 0, 0, timescale, total, 0x55C4, 0))
    hdlr = full_box(b"hdlr", 0, 0, struct.pack(">I4s", 0, b"meta") + b"\x00" * 12 + b"\x0bGoPro MET\x00")
    gmhd = box(b"gmhd", box(b"gmin", struct.pack(">IHHHHHH", 0, 64, 32768, 32768, 32768, 0, 0)))
    dinf = box(b"dinf", full_box(b"dref", 0, 0, struct.pack(">I", 1) + full_box(b"url ", 0, 1, b"")))
    stsd = full_box(b"stsd", 0, 0, struct.pack(">I", 1) + box(b"gpmd", b"\x00" * 6 + struct.pack(">HI", 1, 0)))
    # stts: runs of equal durations
    runs = []
    for d in durations:
        if runs and runs[-1][1] == d:
            runs[-1][0] += 1
        else:
            runs.append([1, d])
    stts = full_box(b"stts", 0, 0, struct.pack(">I", len(runs)) + b"".join(struct.pack(">II", c, d) for c, d in runs))
    stsc = full_box(b"stsc", 0, 0, struct.pack(">IIII", 1, 1, 1, 1))
    stsz = full_box(b"stsz", 0, 0, struct.pack(">II", 0, len(sizes)) + struct.pack(f">{len(sizes)}I", *sizes))
    if co64:
        stco = full_box(b"co64", 0, 0, struct.pack(">I", len(offsets)) + struct.pack(f">{len(offsets)}Q", *offsets))
    else:
        stco = full_box(b"stco", 0, 0, struct.pack(">I", len(offsets)) + struct.pack(f">{len(offsets)}I", *offsets))
    stbl = box(b"stbl", stsd + stts + stsc + stsz + stco)
    minf = box(b"minf", gmhd + dinf + stbl)
    return box(b"trak", tkhd + box(b"mdia", mdhd + hdlr + minf))


def add_gpmf_track(path: str | Path, payloads: list[bytes], durations_s: list[float], udta: bytes | None = None,
                   firmware: str = "H21.01.01.62.00", timescale: int = 1000, large: bool = False) -> None:
    """Append a gpmd track with ``payloads`` (one per ``durations_s`` entry) to the MP4 at ``path``.
    ``large`` writes the new mdat with a 64-bit size and the chunk offsets as co64."""
    path = Path(path)
    with open(path, "r+b") as f:
        boxes = list(_top_boxes(f))
        moov = next((b for b in boxes if b[0] == b"moov"), None)
        if moov is None or moov is not boxes[-1]:
            raise ValueError("add_gpmf_track needs an MP4 whose moov comes last (write it without faststart)")
        _, moov_off, moov_hdr, moov_size = moov
        f.seek(moov_off + moov_hdr)
        moov_body = f.read(moov_size - moov_hdr)
        f.truncate(moov_off)
        f.seek(moov_off)
        data = b"".join(payloads)
        header = struct.pack(">I4sQ", 1, b"mdat", 16 + len(data)) if large else struct.pack(">I4s", 8 + len(data), b"mdat")
        f.write(header + data)
        offsets, o = [], moov_off + len(header)
        for p in payloads:
            offsets.append(o)
            o += len(p)
        # walk moov's children: bump next_track_ID, keep everything, add udta and the new trak
        out, off, next_id = [], 0, 2
        while off < len(moov_body):
            size, typ = struct.unpack(">I4s", moov_body[off:off + 8])
            chunk = moov_body[off:off + size]
            if typ == b"mvhd":
                version = chunk[8]
                pos = 12 + (104 if version == 1 else 92)  # next_track_ID, the last field
                next_id = struct.unpack(">I", chunk[pos:pos + 4])[0]
                chunk = chunk[:pos] + struct.pack(">I", next_id + 1) + chunk[pos + 4:]
            if typ != b"udta":
                out.append(chunk)
            off += size
        trak = _gpmd_trak(next_id, [len(p) for p in payloads], offsets,
                          [max(1, int(round(d * timescale))) for d in durations_s], timescale, large)
        udta_box = box(b"udta", box(b"FIRM", firmware.encode("ascii")) + (box(b"GPMF", udta) if udta else b""))
        new_moov = b"".join(out) + udta_box + trak
        f.write(box(b"moov", new_moov))
        f.flush()
        os.fsync(f.fileno())
