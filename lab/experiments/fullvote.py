"""The 5 cm majority vote of every true seabed node of the corridor (full coverage: a perfect,
complete cloud) against gt/cover.csv (docs/decisions.md, "Eighth session", item 2: within 0.66
points on all 23 dives, so the cell vote itself fits in issue 5's 1-point budget).

    python -m lab.experiments.fullvote data/synth/val_camera/* data/synth/val_check/*

Prints per dive the worst class of all and its error.
"""

from __future__ import annotations

import numpy as np

from reeffield import classes as C
from reeffield.evaluate import load_truth
from reeffield.cover import cover
from reeffield.ortho import ortho_grid
from reeffield.synth import Dive as World
from reeffield.synth.dive import spec_from_record

from ..cover_sources import CELL
from .common import class_name, parser, true_cover, worst


def main(argv=None) -> None:
    args = parser(__doc__).parse_args(argv)
    for dive in args.dives:
        truth = load_truth(dive)
        c = truth["scene"]["corridor"]
        x, y, cls = World(spec_from_record(truth["scene"])).corridor_nodes()
        grid = ortho_grid(np.c_[x, y, np.zeros_like(x)], np.zeros((len(x), 3), np.uint8), cls, CELL, 1.0,
                          bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
        est = {r.id: r.percent for r in cover(grid, C.CORALSCAPES)}
        cid, e = worst(est, true_cover(truth), major_only=False)
        print(dive.name, f"{e:.2f}", class_name(cid), flush=True)


if __name__ == "__main__":
    main()
