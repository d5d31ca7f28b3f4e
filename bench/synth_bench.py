"""Synthetic dive renderer: frames/s at 608x352 and 1920x1080, and memory over a 30-minute dive.

    python -m bench.synth_bench            # writes bench/results/synth.md

Goals (issue 2): >= 20 frames/s at 608x352 and >= 3 frames/s at 1920x1080 on 2 cores for the
renderer; memory that does not grow with the length of the dive.

Absolute rates depend on the machine; to see whether a change to the kernel made it faster, time
it against another revision in one process: ``python -m lab.render_ab --against REV``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


from reeffield.synth import Dive, DiveSpec, write_dive

from .common import median, rss_mb, write_section


def render_rate(width: int, height: int, frames: int) -> dict:
    """Median render time per frame over ``frames`` consecutive frames (after a warm-up frame)."""
    dive = Dive(DiveSpec(width=width, height=height))
    dive.render(0)  # compile / load the numba cache, make the first tiles
    times = []
    for k in range(1, frames + 1):
        t = time.perf_counter()
        dive.render(k)
        times.append(time.perf_counter() - t)
    return {"ms": 1e3 * median(times), "fps": 1.0 / median(times)}


def end_to_end_rate(width: int, height: int, seconds: float) -> float:
    """Frames/s of `reeffield synth` as a whole (render, H.264, ground truth every 5th frame)."""
    with tempfile.TemporaryDirectory() as tmp:
        spec = DiveSpec(width=width, height=height, duration_s=seconds)
        Dive(spec).render(0)  # compile outside the timing
        t = time.perf_counter()
        write_dive(spec, Path(tmp) / "d")
        return spec.fps * seconds / (time.perf_counter() - t)


def long_dive_memory(minutes: float) -> dict:
    """RSS samples while writing a long low-resolution dive through the real writer."""
    samples = []
    spec = DiveSpec(width=96, height=64, fps=2.0, duration_s=60.0 * minutes, gt_every=120, codec="mp4v")
    t0 = time.perf_counter()

    def progress(k, n):
        if k % 120 == 0 or k == n:
            samples.append((k / spec.fps / 60.0, rss_mb()))

    with tempfile.TemporaryDirectory() as tmp:
        write_dive(spec, Path(tmp) / "d", progress=progress)
    return {"samples": samples, "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--minutes", type=float, default=30.0)
    args = ap.parse_args()
    small = render_rate(608, 352, args.frames)
    large = render_rate(1920, 1080, max(5, args.frames // 4))
    e2e_small = end_to_end_rate(608, 352, 4.0)
    mem = long_dive_memory(args.minutes)
    s = mem["samples"]
    first = [r for m, r in s if m >= 2.0][:1] or [s[0][1]]
    body = f"""
| renderer | size | ms / frame (median) | frames / s | goal |
|---|---|---|---|---|
| render only | 608x352 | {small['ms']:.1f} | {small['fps']:.1f} | >= 20 |
| render only | 1920x1080 | {large['ms']:.1f} | {large['fps']:.2f} | >= 3 |
| `reeffield synth` end to end (H.264 + GT every 5th frame) | 608x352 | | {e2e_small:.1f} | |

Memory over a {args.minutes:.0f}-minute dive (96x64, 2 fps, through `write_dive`, {mem['wall_s']:.0f} s wall):
RSS {s[0][1]:.0f} MiB at the start, {first[0]:.0f} MiB after 2 minutes, {max(r for _, r in s):.0f} MiB peak,
{s[-1][1]:.0f} MiB at minute {s[-1][0]:.0f} — growth after minute 2: {s[-1][1] - first[0]:+.1f} MiB.

| dive minute | {' | '.join(f'{m:.0f}' for m, _ in s[::max(1, len(s) // 10)])} |
|---|{'---|' * len(s[::max(1, len(s) // 10)])}
| RSS MiB | {' | '.join(f'{r:.0f}' for _, r in s[::max(1, len(s) // 10)])} |
"""
    write_section("synth", "Synthetic dives (`reeffield synth`)", "python -m bench.synth_bench", body)


if __name__ == "__main__":
    main()
