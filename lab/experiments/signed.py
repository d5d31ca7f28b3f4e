"""Signed cover error per major class (estimate minus truth, points) of the network geometry with GT
labels and of the map, as lab.cover_sources' "geometry" and "map" columns fuse them
(docs/decisions.md, "Ninth session": 2111 massive alive -6.2 / dead +7.8 with GT labels).

    python -m lab.experiments.signed data/synth/val_camera/dive21* [--depth-model FILE.onnx] [--set K=V]

Prints one line per dive, then each (source, class)'s mean and spread over the dives.
"""

from __future__ import annotations

import numpy as np

from reeffield import classes as C
from reeffield.evaluate import apply_sim3, corridor_cover, load_truth
from reeffield.video import Dive

from ..cover_sources import CELL, Runtime, network_geometry
from .common import class_name, overrides, parser, true_cover


def main(argv=None) -> None:
    args = parser(__doc__, sets=True, depth_model=True).parse_args(argv)
    sets = overrides(args)
    total: dict[tuple[str, str], list[float]] = {}
    for dive in args.dives:
        truth = load_truth(dive)
        rt = Runtime(Dive.open([dive / "dive.mp4"]), args.depth_model, None, sets)
        drop = rt.cfg.fusion.drop_uncertain_points
        true = true_cover(truth)
        line = [dive.name]
        found, sim, _, _ = network_geometry(dive, truth, rt)
        for k, pts in found.items():
            pts = pts.select(pts.uncertainty <= np.quantile(pts.uncertainty, 1.0 - drop))
            xyz = apply_sim3(pts.xyz.astype(np.float64), sim)
            est = corridor_cover(lambda: [(xyz, pts.rgb, pts.label)], truth, CELL, C.CORALSCAPES,
                                 rt.cfg.ortho.top_fraction)
            for cid, p in true.items():
                if p >= 5.0:
                    d = est.get(cid, 0.0) - p
                    total.setdefault((k, class_name(cid, 40)), []).append(d)
                    line.append(f"{k}:{class_name(cid, 14)} {d:+.1f}")
        print(" | ".join(line), flush=True)
    for (k, name), v in sorted(total.items()):
        print(k, name, f"n={len(v)} mean {np.mean(v):+.2f} sd {np.std(v):.2f}")


if __name__ == "__main__":
    main()
