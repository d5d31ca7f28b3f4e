"""What the video filmed of the corridor, against what the ground-truth path's cloud holds
(docs/decisions.md, "Eighth session", item 2: 2101's perfect vote is 1.05 points off because 9% of
its corridor, the lee of colonies seen 11 degrees down, is never filmed).

    python -m lab.experiments.coverage data/synth/val_camera/dive2101

Per dive: the share of the corridor's 5 cm cells that some pixel of some GT frame sees (any class
that belongs in the cloud, back-projected with the true depth and pose) and the share the cloud
occupies; then, over each of the two cell sets, the worst major class of "seen" (the true cover of
those cells alone) and "vote" (each cell given the majority class of its true nodes), with its
signed error.
"""

from __future__ import annotations

import numpy as np

from reeffield.evaluate import load_truth, seen_truth
from reeffield.ortho import ortho_grid
from reeffield.video import Dive

from ..cover_sources import CELL, Runtime
from .common import class_name, parser, true_cover, truth_path_cloud, worst


def filmed_xy(dive, truth, rt: Runtime) -> np.ndarray:
    """(n, 2) world x, y of every GT frame's pixels with a depth and a class that belongs in the cloud."""
    K = rt.K
    out = []
    for f in Dive.open([dive / "dive.mp4"]).frames(truth["scene"]["spec"]["gt_every"]):
        depth = rt.gt(dive, f.index, "depth").astype(np.float32)
        labels = rt.gt(dive, f.index, "labels")
        v, u = np.nonzero((depth > 0) & rt.in_cloud[labels])
        z = depth[v, u]
        P = np.c_[(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
        T = truth["poses"][f.index]
        out.append((P @ T[:3, :3].T + T[:3, 3])[:, :2])
    return np.concatenate(out)


def main(argv=None) -> None:
    args = parser(__doc__).parse_args(argv)
    for dive in args.dives:
        truth = load_truth(dive)
        rt = Runtime(Dive.open([dive / "dive.mp4"]))
        c = truth["scene"]["corridor"]
        bounds = (c["x0"], c["y0"], c["x1"], c["y1"])
        xy = filmed_xy(dive, truth, rt)
        filmed = ortho_grid(np.c_[xy, np.zeros(len(xy))], np.zeros((len(xy), 3), np.uint8),
                            np.ones(len(xy), np.uint8), CELL, 1.0, bounds=bounds)
        pts, _ = truth_path_cloud(dive, truth, rt)
        cloud = ortho_grid(pts.xyz.astype(np.float64), pts.rgb, pts.label, CELL, 1.0, bounds=bounds)
        true = true_cover(truth)

        def show(est):
            cid, e = worst(est, true)
            return f"{e:.2f} {class_name(cid, 14)} ({est.get(cid, 0.0) - true.get(cid, 0.0):+.2f})"

        (s_f, v_f), (s_c, v_c) = seen_truth(filmed, truth), seen_truth(cloud, truth)
        print(dive.name, f"cells filmed {filmed.occupied.mean():.3f}, in the cloud {cloud.occupied.mean():.3f} | "
              f"seen: filmed {show(s_f)}, cloud {show(s_c)} | vote: filmed {show(v_f)}, cloud {show(v_c)}", flush=True)


if __name__ == "__main__":
    main()
