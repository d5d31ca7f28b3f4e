"""Is a map's geometry error a registration offset? (docs/decisions.md, "Ninth session": no — the
misses move by <= 8 cm across the seabed and do not get better.)

    python -m lab.experiments.icp_reg data/synth/val_camera/dive2111 [--maps runs/maps]

Each dive is mapped with the shipped models (balanced preset, as bench.cover_bench; kept under
--maps and reused), moved into the truth by the Sim(3) of its trajectory as `reeffield eval` does,
then shifted by the translation that best fits the cloud onto the true seabed heightfield
(trimmed Gauss-Newton on the 80% nearest points, labels not used). Prints the worst major class
(every point of a cell voting) and the cloud's median distance to the seabed before and after, the
shift, and the worst class with the height shift alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reeffield import classes as C
from reeffield.evaluate import align, apply_sim3, corridor_cover, load_truth, surface_distance
from reeffield.io.ply import ply_points
from reeffield.io.trajectory import read_tum
from reeffield.synth import Dive as World
from reeffield.synth.dive import spec_from_record

from bench.cover_bench import map_dive
from ..cover_sources import CELL
from .common import class_name, parser, true_cover, worst


def fit_shift(xyz: np.ndarray, world: World, iters: int = 12, keep: float = 0.8, sample: int = 100_000) -> np.ndarray:
    """(dx, dy, dz) metres minimising the trimmed squared height residual of the points (truth frame)
    against the world's heightfield; each step at most 10 cm a component."""
    rng = np.random.default_rng(0)
    s = xyz[rng.choice(len(xyz), min(len(xyz), sample), replace=False)]
    d = np.zeros(3)
    e = 0.01  # m, the central difference of the heightfield's slope
    for _ in range(iters):
        x, y = s[:, 0] + d[0], s[:, 1] + d[1]
        hx = (world.heights(x + e, y) - world.heights(x - e, y)) / (2 * e)
        hy = (world.heights(x, y + e) - world.heights(x, y - e)) / (2 * e)
        r = s[:, 2] + d[2] - world.heights(x, y)
        m = np.abs(r) <= np.quantile(np.abs(r), keep)
        J = np.stack([-hx, -hy, np.ones_like(hx)], 1)[m]
        d += np.clip(np.linalg.lstsq(J, -r[m], rcond=None)[0], -0.1, 0.1)
    return d


def main(argv=None) -> None:
    ap = parser(__doc__)
    ap.add_argument("--maps", type=Path, default=Path("runs/maps"), help="where the maps are kept")
    args = ap.parse_args(argv)
    for dive in args.dives:
        out = args.maps / dive.name / "reef.ply"
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            map_dive(dive, out, Path.cwd(), "balanced")
        truth = load_truth(dive)
        _, sim, _, _ = align(*read_tum(out.with_suffix(".trajectory.txt")), truth)
        chunks = list(ply_points(out, lambda p: apply_sim3(p, sim))())
        xyz, rgb, lab = (np.concatenate([c[i] for c in chunks]) for i in range(3))
        true = true_cover(truth)

        def show(points):
            cid, e = worst(corridor_cover(lambda: [(points, rgb, lab)], truth, CELL, C.CORALSCAPES, 1.0), true)
            return f"{e:.2f} ({class_name(cid, 16)})"

        d = fit_shift(xyz, World(spec_from_record(truth["scene"])))
        dz = np.array([0.0, 0.0, d[2]])
        print(dive.name, "before", show(xyz), f"{100 * surface_distance(xyz, truth)['median_m']:.1f} cm",
              "| shift", np.round(100 * d, 1), "cm | after", show(xyz + d),
              f"{100 * surface_distance(xyz + d, truth)['median_m']:.1f} cm", "| height alone", show(xyz + dz), flush=True)


if __name__ == "__main__":
    main()
