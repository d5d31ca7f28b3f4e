"""Seeded, bounded fuzzers for the two readers that take files from the field: GoPro telemetry
(GPMF payloads and whole MP4s) and PLY point clouds (`reeffield cover`'s input).

    python -m bench.fuzz --cases 100000          # each fuzzer, then bench/results/fuzz.md

A case passes when the reader returns, or raises the project's own error (a ReeffieldError, or
for a GPMF payload the parser's GpmfError, which read_telemetry turns into a warning). Anything else
is a finding: its seed and exception are printed, and it belongs in tests/test_catalogue.py as a
regression case. The mutations: random bytes flipped, runs zeroed or set to 0xFF, bytes inserted
and deleted, the file cut short, and, for the structured parts (KLV headers, MP4 box sizes and
sample tables, PLY header tokens), values replaced by extremes (0, 0xFFFFFFF0, -1, nan, inf, a word).
tests/test_catalogue.py runs a few thousand cases of each; the long run is this module's.
"""

from __future__ import annotations

import argparse
import platform
import resource
import struct
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from reeffield.errors import ReeffieldError
from reeffield.io.ply import VERTEX, header, ply_points, read_ply
from reeffield.ortho import ortho_grid_chunked
from reeffield.synth import gpmf
from reeffield.telemetry import GpmfError, _streams_of_payload, parse_klv, read_telemetry

EXTREMES = (b"\x00\x00\x00\x00", b"\xff\xff\xff\xf0", b"\xff\xff\xff\xff", b"\x00\x00\x00\x01", b"\x7f\xff\xff\xff")
PLY_WORDS = ("0", "-1", "1e300", "nan", "inf", "-inf", "x", "4294967295", "99999999999999999999", "", "#", "ééé",
             "\x1b[2J", "property", "element", "list", "float", "uchar", "comment", "class")


def seed_payload(rng: np.random.Generator) -> bytes:
    """A valid GPMF payload like a HERO's: gravity, accelerometer and a camera orientation stream,
    each with SCAL, in one DEVC."""
    g = rng.normal(size=(int(rng.integers(1, 12)), 3))
    base = gpmf.gravity_payload(g / np.linalg.norm(g, axis=1, keepdims=True))
    accl = (rng.normal(size=(int(rng.integers(1, 20)), 3)) * 100).astype(">i2").tobytes()
    extra = gpmf.nest("STRM", [gpmf.klv("SCAL", "s", 2, 1, struct.pack(">h", 418)),
                               gpmf.string("STNM", "Accelerometer"),
                               gpmf.klv("ACCL", "s", 6, len(accl) // 6, accl)])
    return base + gpmf.nest("DEVC", [extra])


def mutate(buf: bytes, rng: np.random.Generator, structured: bool = True) -> bytes:
    """One to four random mutations of ``buf`` (see the module docstring)."""
    b = bytearray(buf)
    for _ in range(int(rng.integers(1, 5))):
        if not b:
            break
        op = int(rng.integers(0, 7 if structured else 5))
        i = int(rng.integers(0, len(b)))
        if op == 0:
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:
            n = int(rng.integers(1, 9))
            b[i:i + n] = bytes([0 if rng.random() < 0.5 else 0xFF]) * len(b[i:i + n])
        elif op == 2:
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        elif op == 3:
            del b[i:i + int(rng.integers(1, 9))]
        elif op == 4:
            del b[int(rng.integers(0, len(b) + 1)):]
        elif op == 5:  # a 4-byte field (box size, count, repeat+size) set to an extreme
            j = i - i % 4
            b[j:j + 4] = EXTREMES[int(rng.integers(0, len(EXTREMES)))]
        else:  # a KLV type byte set to another GPMF type (or none)
            b[i] = ord("bBcdfFjJlLqQsSU?\x00"[int(rng.integers(0, 17))])
    return bytes(b)


def _run_case(fn, *args) -> str | None:
    try:
        fn(*args)
    except (ReeffieldError, GpmfError):
        return None
    except Exception as e:  # noqa: BLE001 - what the fuzzer is for
        return f"{type(e).__name__}: {str(e)[:160]}"
    return None


def fuzz_payloads(cases: int, seed: int = 0) -> dict:
    """GPMF payloads through the parser and the stream decoder (what each telemetry sample meets)."""
    rng = np.random.default_rng(seed)
    findings = []
    for k in range(cases):
        buf = mutate(seed_payload(rng), rng)
        bad = _run_case(lambda b: _streams_of_payload(parse_klv(b)), buf)
        if bad:
            findings.append((seed, k, bad))
    return {"cases": cases, "findings": findings}


def seed_mp4(folder: Path) -> Path:
    """A small MP4 with a gpmd track and udta camera info, as `reeffield synth` writes them."""
    from reeffield.synth.dive import VideoSink

    path = folder / "seed.mp4"
    sink = VideoSink(path, 64, 48, 10.0, "h264", 30)
    for i in range(6):
        sink.write(np.full((48, 64, 3), 40 * i, np.uint8))
    sink.close()
    rng = np.random.default_rng(0)
    payloads = [seed_payload(rng) for _ in range(3)]
    gpmf.add_gpmf_track(path, payloads, [0.2, 0.2, 0.2], gpmf.udta_gpmf("HERO10 Black", "L", 87.0, "N"))
    return path


def fuzz_mp4(cases: int, seed: int = 0, folder: Path | None = None) -> dict:
    """Whole MP4s through read_telemetry (which promises never to raise): the box tree, the sample
    tables and the payloads, mutated where the metadata is (the moov box and the payloads)."""
    rng = np.random.default_rng(seed)
    findings = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(folder or tmp)
        data = seed_mp4(folder).read_bytes()
        case = folder / "case.mp4"
        for k in range(cases):
            case.write_bytes(mutate(data, rng))
            bad = _run_case(read_telemetry, [case], None)
            if bad:
                findings.append((seed, k, bad))
    return {"cases": cases, "findings": findings}


def seed_plys() -> tuple[bytes, bytes]:
    """A 200-point reeffield cloud, binary (as map writes it) and ASCII (as other programs save it)."""
    from reeffield.classes import CORALSCAPES

    rng = np.random.default_rng(1)
    v = np.zeros(200, VERTEX)
    v["x"], v["y"], v["z"] = rng.uniform(0, 2, 200), rng.uniform(0, 1, 200), rng.normal(0, 0.1, 200)
    v["scalar_class"] = rng.choice([5, 12, 22], 200)
    v["red"], v["scalar_confidence"] = 100, 0.8
    head = header(len(v), "metres", "fuzz", CORALSCAPES.subset([5, 12, 22]))
    binary = head + v.tobytes()
    text = head.replace(b"binary_little_endian", b"ascii") + "".join(
        " ".join(f"{x:g}" for x in row) + "\n" for row in v.tolist()).encode()
    return binary, text


def mutate_ply(buf: bytes, rng: np.random.Generator) -> bytes:
    """Half the time a header token replaced, a header line repeated or dropped; else bytes."""
    end = buf.find(b"end_header")
    if rng.random() < 0.5 and end > 0:
        lines = buf[:end].decode("ascii").split("\n")
        i = int(rng.integers(1, len(lines)))
        op = int(rng.integers(0, 3))
        if op == 0 and lines[i].split():
            words = lines[i].split(" ")
            words[int(rng.integers(0, len(words)))] = PLY_WORDS[int(rng.integers(0, len(PLY_WORDS)))]
            lines[i] = " ".join(words)
        elif op == 1:
            lines.insert(i, lines[i])
        else:
            del lines[i]
        return "\n".join(lines).encode("utf-8", "replace") + buf[end:]
    return mutate(buf, rng, structured=False)


def _read_and_grid(path: Path) -> None:
    read_ply(path)
    ortho_grid_chunked(ply_points(path), 0.05)


def fuzz_ply(cases: int, seed: int = 0, folder: Path | None = None, ascii_share: float = 0.3) -> dict:
    """PLY clouds (binary and ASCII) through read_ply and the ortho grid (`reeffield cover`)."""
    rng = np.random.default_rng(seed)
    findings = []
    binary, text = seed_plys()
    with tempfile.TemporaryDirectory() as tmp:
        case = Path(folder or tmp) / "case.ply"
        for k in range(cases):
            case.write_bytes(mutate_ply(text if rng.random() < ascii_share else binary, rng))
            bad = _run_case(_read_and_grid, case)
            if bad:
                findings.append((seed, k, bad))
    return {"cases": cases, "findings": findings}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=100_000, help="cases per fuzzer")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from .common import write_section

    rows = ["| fuzzer | cases | non-project exceptions | seconds |", "|---|---|---|---|"]
    every = []
    for name, fn in (("GPMF payloads", fuzz_payloads), ("MP4 telemetry", fuzz_mp4), ("PLY clouds", fuzz_ply)):
        t0 = time.perf_counter()
        r = fn(args.cases, args.seed)
        rows.append(f"| {name} | {r['cases']:,} | {len(r['findings'])} | {time.perf_counter() - t0:.0f} |")
        every += [(name, *f) for f in r["findings"]]
        print(rows[-1], flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    body = ("\n".join(rows) + f"\n\nPeak memory of the whole run: {peak_mb:.0f} MB. Seed {args.seed}; "
            f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}.")
    if every:
        body += "\n\nFindings (fuzzer, seed, case, exception):\n\n" + "\n".join(f"- {f}" for f in every[:50])
    write_section("fuzz", "Fuzzed readers (telemetry, PLY)", f"python -m bench.fuzz --cases {args.cases}", body)
    for f in every[:20]:
        print(f)


if __name__ == "__main__":
    main()
