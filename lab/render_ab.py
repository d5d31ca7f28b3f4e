"""The synth renderer's kernel against the one of another git revision, paired in one process.

    python -m lab.render_ab --against HEAD~1 [--size 1920x1080] [--frames 10]

On a shared, noisy machine the same kernel's time a frame varies by +-30% between processes, so a
speed-up of a few percent cannot be seen by timing two runs one after the other. Here both kernels
render the same frames of one dive in one process, alternating frame by frame (the order flipped
every frame); the result is the median of the per-frame ratios, for wall and CPU time, and a check
that both kernels give the same images.

Only ``reeffield/synth/render.py`` is taken from the other revision (its relative imports made
absolute, numba's cache off); the rest of the dive (tiles, path, fish, markers) is this tree's. So
this compares kernels whose ``render_frame`` signature is the same. Prints a table; writes nothing.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import reeffield.synth.dive as dive_module
from reeffield.synth import Dive, DiveSpec

from bench.common import machine

ROOT = Path(__file__).resolve().parent.parent


def load_kernel(source: str, name: str, folder: Path):
    """``render_frame`` of a render.py source text, imported as a separate module."""
    source = (source.replace("from .. import classes as C", "from reeffield import classes as C")
              .replace("from .noise import", "from reeffield.synth.noise import")
              .replace("from .world import", "from reeffield.synth.world import")
              .replace("cache=True", "cache=False"))
    path = folder / f"{name}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module.render_frame


def paired(kernels: dict, width: int, height: int, frames: int) -> dict:
    """Per kernel: per-frame wall and CPU seconds over frames 1..frames, alternating kernels."""
    dive = Dive(DiveSpec(width=width, height=height))
    for kernel in kernels.values():  # compile outside the timing
        dive_module.render_frame = kernel
        dive.render(0)
    names = list(kernels)
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for k in range(1, frames + 1):
        for n in names if k % 2 else names[::-1]:
            dive_module.render_frame = kernels[n]
            t, c = time.perf_counter(), time.process_time()
            dive.render(k)
            wall[n].append(time.perf_counter() - t)
            cpu[n].append(time.process_time() - c)
    images = {}
    for n in names:
        dive_module.render_frame = kernels[n]
        images[n] = dive.render(frames // 2)[:3]
    same = all(np.array_equal(a, b) for a, b in zip(*images.values()))
    return {"wall": {n: np.array(v) for n, v in wall.items()}, "cpu": {n: np.array(v) for n, v in cpu.items()},
            "same": same}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="git revision whose render.py is the baseline")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=10)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    base = subprocess.run(["git", "show", f"{args.against}:reeffield/synth/render.py"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    here = (ROOT / "reeffield/synth/render.py").read_text()
    original = dive_module.render_frame
    try:
        with tempfile.TemporaryDirectory() as tmp:
            kernels = {args.against: load_kernel(base, "render_baseline", Path(tmp)),
                       "this tree": load_kernel(here, "render_this_tree", Path(tmp))}
            r = paired(kernels, width, height, args.frames)
    finally:
        dive_module.render_frame = original
    b = args.against
    print(f"{machine()}; {args.size}, frames 1..{args.frames} of the default dive, kernels alternating\n")
    print("| kernel | wall ms / frame (median) | CPU ms / frame (median) | wall ratio | CPU ratio |")
    print("|---|---|---|---|---|")
    for n in kernels:
        w, c = r["wall"][n], r["cpu"][n]
        print(f"| {n} | {1e3 * np.median(w):.1f} | {1e3 * np.median(c):.1f} | "
              f"{np.median(w / r['wall'][b]):.3f} | {np.median(c / r['cpu'][b]):.3f} |")
    print(f"\nsame rgb, depth and labels on frame {args.frames // 2}: {r['same']}")


if __name__ == "__main__":
    main()
