"""How much nearer the truth the depth sweep (reeffield.mvs) brings the network's depth.

    python -m lab.depth_sweep --dives data/synth/val_camera/dive2102 data/synth/val_camera/dive2104
    python -m lab.depth_sweep --dives D [D ...] --settings "levels=(SweepLevel(1.0, 0.2, 21, 7),)"

Per dive: the balanced preset's depth frames (network depth, network poses refined as the map
refines them) at every keyframe that has a GT frame, swept against the frames the map uses
(``depth.sweep_baseline_s``); the mean absolute relative error of the network's depth and of the
swept depth against the true depth, over pixels of classes that go into the cloud, the network's
depth scaled by the Sim(3) of its poses (as bench.cover_bench registers the map); the same over
the farther half of each frame; the share of pixels with a sure match; milliseconds a frame.
Prints a table; the depth-pose run of each dive is cached under runs/ (ignored by git).
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

import numpy as np

from reeffield import mvs
from reeffield.depthpose import DepthPoseEstimator
from reeffield.evaluate import align, load_truth
from reeffield.video import Dive

from .cover_sources import Runtime


def depth_frames(dive: Path, rt: Runtime) -> list[tuple]:
    """(index, t, rgb, depth, T_world_cam) of the balanced preset's depth frames, cached."""
    cache = Path("runs") / f"depth_frames_{dive.name}.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    video = Dive.open([dive / "dive.mp4"])
    step = max(1, int(round(video.fps / rt.cfg.depth.rate_fps)))
    est = DepthPoseEstimator(rt.dp, rt.dp_sess, rt.cfg.depth.stride, K=rt.K, refine=rt.cfg.depth.refine)
    frames = [(df.index, df.t, df.rgb, df.depth, df.T_world_cam)
              for df in est.run((f.index, f.t, rt.depth_adapter(f.rgb), None) for f in video.frames(step))]
    cache.parent.mkdir(exist_ok=True)
    cache.write_bytes(pickle.dumps(frames))
    return frames


def measure(dive: Path, settings: mvs.SweepSettings) -> dict:
    truth = load_truth(dive)
    rt = Runtime(Dive.open([dive / "dive.mp4"]))
    frames = depth_frames(dive, rt)
    _, (s, _, _), _, _ = align(np.array([f[1] for f in frames]), np.stack([f[4] for f in frames]), truth)
    gt_every = truth["scene"]["spec"]["gt_every"]
    offsets = mvs.neighbour_offsets(rt.cfg.depth.rate_fps, rt.cfg.depth.sweep_baseline_s)
    rows = {"net": [], "swept": [], "net_far": [], "swept_far": [], "sure": []}
    seconds = 0.0
    f0 = frames[0]
    mvs.refine_depth(f0[2], f0[3], rt.K, f0[4], [(f0[2], f0[4])], settings)  # compiled before it is timed
    for i, (index, _, rgb, depth, T) in enumerate(frames):
        if index % gt_every or i % rt.cfg.segment.every:
            continue
        nb = [(frames[i + o][2], frames[i + o][4]) for o in offsets if 0 <= i + o < len(frames)]
        t0 = time.perf_counter()
        swept, sure = mvs.refine_depth(rgb, depth, rt.K, T, nb, settings)
        seconds += time.perf_counter() - t0
        gt = rt.gt(dive, index, "depth").astype(np.float32)
        mask = (gt > 0) & (depth > 0) & rt.in_cloud[rt.gt(dive, index, "labels")]
        far = mask & (gt > np.median(gt[mask]))
        for name, d in (("net", depth), ("swept", swept)):
            err = np.abs(d[mask] * s - gt[mask]) / gt[mask]
            rows[name].append(err.mean())
            rows[name + "_far"].append((np.abs(d[far] * s - gt[far]) / gt[far]).mean())
        rows["sure"].append(sure)
    out = {k: float(np.mean(v)) for k, v in rows.items()}
    out["frames"] = len(rows["net"])
    out["ms"] = 1000 * seconds / max(1, out["frames"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dives", nargs="+", type=Path, required=True)
    ap.add_argument("--settings", default="", help="SweepSettings fields, e.g. 'min_zncc=0.8, sigma=4.0'")
    args = ap.parse_args()
    settings = eval(f"SweepSettings({args.settings})", {"SweepSettings": mvs.SweepSettings,  # noqa: S307
                                                         "SweepLevel": mvs.SweepLevel})
    print(f"settings: {settings}")
    print("| dive | frames | network depth | swept | network, far half | swept, far half | sure | ms a frame |")
    print("|---|---|---|---|---|---|---|---|")
    for dive in args.dives:
        r = measure(dive, settings)
        print(f"| {dive.name} | {r['frames']} | {r['net']:.4f} | {r['swept']:.4f} | {r['net_far']:.4f} | "
              f"{r['swept_far']:.4f} | {r['sure']:.2f} | {r['ms']:.0f} |")


if __name__ == "__main__":
    main()
