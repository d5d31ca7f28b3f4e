"""Of a dive's true algae-covered-substrate pixels, the share the shipped segmentation net reads as
branching alive coral, by depth relative to the frame's median, and the net's probability on those
misreads against that on right branching pixels (docs/decisions.md, "Eighth session", item 3: on
2115 only 1.5% at any depth, with a median probability of 0.52 against 0.94).

    python -m lab.experiments.seg_depth data/synth/val_check/dive2115
"""

from __future__ import annotations

import numpy as np

from reeffield import classes as C
from reeffield.evaluate import load_truth
from reeffield.video import Dive

from ..cover_sources import Runtime
from .common import parser

BANDS = ((0.0, 0.7), (0.7, 1.0), (1.0, 1.5), (1.5, 2.5), (2.5, 99.0))  # depth / the frame's median


def main(argv=None) -> None:
    args = parser(__doc__).parse_args(argv)
    ids = {c.name: c.id for c in C.CORALSCAPES.classes}
    algae, branching = ids["algae covered substrate"], ids["branching alive"]
    for dive in args.dives:
        truth = load_truth(dive)
        rt = Runtime(Dive.open([dive / "dive.mp4"]))
        rel, wrong, p_wrong, p_right = [], [], [], []
        for f in Dive.open([dive / "dive.mp4"]).frames(truth["scene"]["spec"]["gt_every"] * 4):
            depth = rt.gt(dive, f.index, "depth").astype(np.float32)
            gt = rt.gt(dive, f.index, "labels")
            seg = rt.segment(f.rgb)
            m = gt == algae
            rel.append(depth[m] / np.median(depth[depth > 0]))
            wrong.append(seg.labels[m] == branching)
            p_wrong.append(seg.prob[m & (seg.labels == branching)])
            p_right.append(seg.prob[(gt == branching) & (seg.labels == branching)])
        rel, wrong = np.concatenate(rel), np.concatenate(wrong)
        for lo, hi in BANDS:
            k = (rel >= lo) & (rel < hi)
            print(dive.name, f"depth/median {lo}-{hi}: {k.mean():.2f} of the algae pixels, read as branching alive "
                  f"{wrong[k].mean() if k.any() else float('nan'):.3f}")
        print(dive.name, f"median probability of the misread branching {np.median(np.concatenate(p_wrong)):.2f}, "
              f"of right branching {np.median(np.concatenate(p_right)):.2f}", flush=True)


if __name__ == "__main__":
    main()
