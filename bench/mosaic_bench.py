"""The orthomosaic's sharpness against its source frames, and what it costs the map.

    python -m bench.mosaic_bench                     # a synthetic dive rendered here (1280x720, 12 s)
    python -m bench.mosaic_bench --video ../shared/data/reef/demo_input.mp4   # and a real clip

Sharpness: the mean Sobel gradient of the mosaic's grey levels, over the pixels one keyframe sees,
against that keyframe alone projected onto the same pixels (what the video itself holds at that
pixel size): 1.0 is as sharp as the source, less is blur from blending views that do not register
exactly. The 5 cm-cell ortho colour map (reef.ortho.tif), upsampled to the same pixels, is measured
the same way for contrast. Cost: `reeffield map` of the same dive with and without the mosaic, in
the same run, wall time and the mosaic stage's seconds; the mosaic's size. Writes
bench/results/mosaic.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from .common import write_section


def _grad(grey: np.ndarray) -> np.ndarray:
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return np.hypot(gx, gy)


def _map(video: Path, out: Path, extra: list[str]) -> tuple[float, dict]:
    from reeffield.cli import app

    t = time.perf_counter()
    app(["map", str(video), "--out", str(out / "reef.ply"), "--force", *extra], standalone_mode=False)
    return time.perf_counter() - t, json.loads((out / "reef.run.json").read_text())


def single_view_sharpness(out: Path, video: Path, keyframes: int = 5) -> dict:
    """Mean gradient of the mosaic, of one keyframe alone, and of the upsampled grid, over the
    pixels each of ``keyframes`` evenly spread keyframes sees (medians over them)."""
    from reeffield.camera import FrameAdapter
    from reeffield.io.geotiff import read_geotiff
    from reeffield.io.ply import ply_points
    from reeffield.io.trajectory import read_tum
    from reeffield.mosaic import MosaicBuilder, MosaicGrid, filled_heights, footprint_tiles
    from reeffield.ortho import ortho_grid_chunked
    from reeffield.pipeline import load_camera
    from reeffield.video import Dive

    run = json.loads((out / "reef.run.json").read_text())
    mosaic, mi = read_geotiff(out / "reef.mosaic.tif")
    ortho, _ = read_geotiff(out / "reef.ortho.tif")
    grid = ortho_grid_chunked(ply_points(out / "reef.ply"), run["ortho"]["cell"], run["config"]["ortho"]["top_fraction"])
    dem = filled_heights(grid)
    rows, cols = mosaic.shape[:2]
    mg = MosaicGrid((mi["origin"][0], mi["origin"][1] - rows * mi["cell"]), mi["cell"], (rows, cols))
    dive = Dive.open([video])
    cam = load_camera(run["config"]["video"]["camera"], dive.width, dive.height)
    adapter = FrameAdapter(cam, (dive.width, dive.height))
    K = adapter.camera.K
    times, poses = read_tum(out / "reef.trajectory.txt")
    pick = set(np.linspace(0, len(times) - 1, keyframes + 2).round().astype(int)[1:-1].tolist())
    wanted = {float(times[i]): poses[i] for i in pick}
    grid_up = cv2.resize(ortho, (cols, rows), interpolation=cv2.INTER_NEAREST)

    def grey(a):
        return cv2.cvtColor(np.ascontiguousarray(a[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)

    g_mosaic, g_grid = _grad(grey(mosaic)), _grad(grey(grid_up))
    ratios, grid_ratios = [], []
    for f in dive.frames(run["frame_step"]):
        T = next((p for t, p in wanted.items() if abs(t - f.t) < 1e-3), None)
        if T is None:
            continue
        one = np.zeros((rows, cols, 4), np.uint8)
        tiles = footprint_tiles(mg, dem, K, T, (dive.width, dive.height))
        b = MosaicBuilder(mg, grid, dem, one, {t: 0 for t in tiles})
        b.add(0, adapter(f.rgb), K, T, tiles)
        b.close()
        both = (one[..., 3] > 0) & (mosaic[..., 3] > 0) & (grid_up[..., 3] > 0)
        both = cv2.erode(both.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # off the seams of the alpha
        if both.sum() < 1000:
            continue
        g_one = _grad(grey(one))
        ratios.append(float(g_mosaic[both].mean() / max(g_one[both].mean(), 1e-6)))
        grid_ratios.append(float(g_grid[both].mean() / max(g_one[both].mean(), 1e-6)))
    return {"mosaic": float(np.median(ratios)) if ratios else float("nan"),
            "grid": float(np.median(grid_ratios)) if grid_ratios else float("nan"), "views": len(ratios),
            "px": mi["cell"], "shape": [rows, cols]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, action="append", default=[], help="real clips to measure too")
    ap.add_argument("--work", type=Path, default=Path("data/mosaic_bench"))
    args = ap.parse_args(argv)
    from reeffield.cli import app

    synth = args.work / "synth"
    if not (synth / "dive.mp4").exists():
        app(["synth", "--out", str(synth), "--seed", "11", "--size", "1280x720", "--duration", "12", "--force"],
            standalone_mode=False)
    lines = ["| dive | mosaic | px | sharpness vs one keyframe (median of views) | the 5 cm grid, the same way | "
             "map wall, with / without mosaic | mosaic stage | mosaic file |", "|---|---|---|---|---|---|---|---|"]
    for video in [synth / "dive.mp4", *args.video]:
        name = "synthetic 1280x720, 12 s" if video.parent == synth else video.name
        out_with, out_without = args.work / (video.stem + "_with"), args.work / (video.stem + "_without")
        wall_without, _ = _map(video, out_without, ["--no-mosaic"])
        wall_with, run = _map(video, out_with, ["--mosaic"])
        s = single_view_sharpness(out_with, video)
        size = (out_with / "reef.mosaic.tif").stat().st_size / 1e6
        lines.append(f"| {name} | {s['shape'][1]}x{s['shape'][0]} | {s['px']:.4g} {run['units']} | "
                     f"**{s['mosaic']:.2f}** ({s['views']} views) | {s['grid']:.2f} | {wall_with:.1f} s / "
                     f"{wall_without:.1f} s ({wall_with / wall_without:.2f}x) | {run['timings_s']['mosaic']:.1f} s | "
                     f"{size:.1f} MB |")
    body = ("Sharpness 1.0 = as sharp as the video at the mosaic's pixel size (one keyframe projected alone onto the "
            "same pixels); the grid column is the 5 cm-cell colour map upsampled the same way. Both maps of each "
            "dive run in this process, one after the other.\n\n" + "\n".join(lines))
    cmd = "python -m bench.mosaic_bench" + "".join(f" --video {v}" for v in args.video)
    write_section("mosaic", "The orthomosaic: sharpness against its source frames, and its cost", cmd, body)


if __name__ == "__main__":
    main()
