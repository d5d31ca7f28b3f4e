"""Where the ground-truth path's cover error enters (docs/decisions.md, "Eighth session", item 2).

    python -m lab.experiments.stages data/synth/val_check/dive211[345] data/synth/val_camera/dive2101

Each point of the ground-truth path's cloud (lab.experiments.gtpath) inside the corridor is
matched to the true seabed node under it (the world's 2 cm grid). Per class with >= 5% true cover,
the signed error (points) against gt/cover.csv of:

- P: the share of points carrying that label;
- Pn: the share of points whose node is of that class (the cloud's density over the seabed);
- Vn: a 5 cm cell vote of the node classes under the points (the geometry alone);
- V: the path's own vote (cell majority of the points' labels);
- seen, vote: reeffield.evaluate.seen_truth of the cells the cloud occupies (coverage alone, and a
  perfect cloud's 5 cm vote);

and, per dive, the share of points whose label is not their node's class.
"""

from __future__ import annotations

import numpy as np

from reeffield import classes as C
from reeffield.evaluate import corridor_cover, load_truth, seen_truth
from reeffield.cover import cover_rows
from reeffield.ortho import ortho_grid
from reeffield.synth import Dive as World
from reeffield.synth.dive import spec_from_record
from reeffield.video import Dive

from ..cover_sources import CELL, Runtime
from .common import class_name, parser, true_cover, truth_path_cloud


def label_shares(labels: np.ndarray) -> dict[int, float]:
    """Class id -> percent of the points, over the classes that count for cover."""
    ids, n = np.unique(labels, return_counts=True)
    return {r.id: r.percent for r in cover_rows(dict(zip(ids.tolist(), n.tolist())), 1.0, C.CORALSCAPES)}


def node_classes(xyz: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
    """(class of the corridor node nearest each point in x, y; whether the point has one)."""
    nx, ny, ncls = world.corridor_nodes()
    cell = world.scene.cell_m
    key = np.round(ny / cell).astype(np.int64) * 1_000_000 + np.round(nx / cell).astype(np.int64)
    order = np.argsort(key)
    key, ncls = key[order], ncls[order]
    pk = np.round(xyz[:, 1] / cell).astype(np.int64) * 1_000_000 + np.round(xyz[:, 0] / cell).astype(np.int64)
    idx = np.clip(np.searchsorted(key, pk), 0, len(key) - 1)
    found = key[idx] == pk
    return np.where(found, ncls[idx], 0).astype(np.uint8), found


def main(argv=None) -> None:
    args = parser(__doc__).parse_args(argv)
    for dive in args.dives:
        truth = load_truth(dive)
        rt = Runtime(Dive.open([dive / "dive.mp4"]))
        pts, _ = truth_path_cloud(dive, truth, rt)
        c = truth["scene"]["corridor"]
        xyz = pts.xyz.astype(np.float64)
        inside = (xyz[:, 0] >= c["x0"]) & (xyz[:, 0] < c["x1"]) & (xyz[:, 1] >= c["y0"]) & (xyz[:, 1] < c["y1"])
        xyz, lab, rgb = xyz[inside], pts.label[inside], pts.rgb[inside]
        node, found = node_classes(xyz, World(spec_from_record(truth["scene"])))
        cols = {"P": label_shares(lab), "Pn": label_shares(node[found]),
                "Vn": corridor_cover(lambda: [(xyz[found], rgb[found], node[found])], truth, CELL, C.CORALSCAPES, 1.0),
                "V": corridor_cover(lambda: [(xyz, rgb, lab)], truth, CELL, C.CORALSCAPES, 1.0)}
        grid = ortho_grid(xyz, rgb, lab, CELL, 1.0, bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
        cols["seen"], cols["vote"] = seen_truth(grid, truth)
        true = true_cover(truth)
        print(dive.name, f"points labelled other than their node: {np.mean(lab[found] != node[found]):.3f}")
        for cid in sorted((k for k in true if true[k] >= 5.0), key=lambda k: -true[k]):
            print(f"  {class_name(cid):24s} {true[cid]:5.1f} " +
                  " ".join(f"{n} {v.get(cid, 0.0) - true[cid]:+.2f}" for n, v in cols.items()), flush=True)


if __name__ == "__main__":
    main()
