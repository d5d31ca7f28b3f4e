"""The ground-truth path's worst class per dive: GT depth, poses and labels through the map's fusion
and ortho code (lab.cover_sources' "truth" and "truth, any class" columns without the networks,
so a setting can be tried on it alone; docs/decisions.md, "Eighth session", item 4).

    python -m lab.experiments.gtpath data/synth/val_camera/* data/synth/val_check/* \
        --set fusion.voxel_per_depth=0.0025

Prints per dive: the worst class with >= 5% true cover, the worst of all classes (issue 5's
1-point check is per class), the voxel and the cloud's size.
"""

from __future__ import annotations

import time

from reeffield import classes as C
from reeffield.evaluate import corridor_cover, load_truth
from reeffield.video import Dive

from ..cover_sources import CELL, Runtime
from .common import class_name, overrides, parser, true_cover, truth_path_cloud, worst


def main(argv=None) -> None:
    args = parser(__doc__, sets=True).parse_args(argv)
    sets = overrides(args)
    for dive in args.dives:
        t0 = time.time()
        truth = load_truth(dive)
        rt = Runtime(Dive.open([dive / "dive.mp4"]), overrides=sets)
        pts, voxel = truth_path_cloud(dive, truth, rt)
        est = corridor_cover(lambda: [(pts.xyz.astype(float), pts.rgb, pts.label)], truth, CELL, C.CORALSCAPES,
                             rt.cfg.ortho.top_fraction)
        true = true_cover(truth)
        (major, e_major), (anyc, e_any) = worst(est, true), worst(est, true, major_only=False)
        print(f"{dive.name} major {e_major:.2f} {class_name(major)} | any {e_any:.2f} {class_name(anyc)} | "
              f"voxel {voxel:.4f} points {len(pts)} {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
