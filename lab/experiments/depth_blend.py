"""How good a depth network has to be: the cover with the network's depth error shrunk by a factor
(docs/decisions.md, "Eleventh session").

    python -m lab.experiments.depth_blend data/synth/val_camera/dive210[0-5] --alphas 1 0.5 0.25 0

Each keyframe of the balanced preset (the depth-pose network's depth, swept against its neighbours
on its own poses, as the map makes it) is given the depth of the GT frame nearest it (at most one
video frame away, the frame its GT labels come from) times the network's error to the power alpha:

    depth_alpha = true * (network * s / true) ** alpha      (s: the Sim(3) scale of its trajectory)

so alpha 1 is the network's own depth (its per-pixel error, kept where it has one), 0 the truth, and
0.5 a network whose log-depth error is half as large everywhere (the same errors, shrunk). Every cloud
is fused on the true poses (in the network's units), so only the depth differs. Per alpha and pixel
selection, the worst major-class corridor cover error (classes with >= 5% true cover, as
lab.cover_sources measures it) with the shipped segment network's labels (as the map has them) and
with GT labels, and the blended depth's mean absolute relative error on the keyframes.

Selections: "map" = the map's own (the incidence cut on the blended depth, the network frame's
uncertainty drop, the far-pixel rules, the final drop of uncertain points); "no cut" = the same with
``depth.min_incidence=0`` (the tenth session's choice for its better depth); "far rules" = only the
far-pixel rules, as the ground-truth path fuses.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from reeffield.config import with_overrides
from reeffield.evaluate import load_truth
from reeffield.pipeline import depth_stream
from reeffield.video import Dive

from ..cover_sources import Runtime, worst_major_error
from ..depth_oracles import LABELS, fuse, network_frames
from .common import overrides, parser

SELECTIONS = ("map", "no cut", "far rules")


def blended(true: np.ndarray, network: np.ndarray, alpha: float) -> np.ndarray:
    """true * (network / true) ** alpha where both have a depth (true elsewhere); (H, W) f4, the
    units of ``true``. alpha 0 gives ``true``, 1 gives ``network`` wherever both are positive."""
    both = (true > 0) & (network > 0)
    ratio = np.where(both, network / np.where(both, true, 1.0), 1.0)
    return np.where(both, true * ratio ** alpha, true).astype(np.float32)


def measure(dive, alphas: list[float], sets: dict, depth_model: str | None = None) -> dict:
    truth = load_truth(dive)
    rt = Runtime(Dive.open([dive / "dive.mp4"]), depth_model, overrides=sets)
    no_cut = copy.copy(rt)  # the same networks, the incidence cut off
    no_cut.cfg = with_overrides(rt.cfg, **{"depth.min_incidence": 0.0})
    cfg = rt.cfg
    frames, sim, true_pose = network_frames(dive, truth, rt)
    s = sim[0]
    onto_truth = (s, np.eye(3), np.zeros(3))  # clouds on the true poses in network units
    swept = [df for df in depth_stream(iter(frames), rt.K, cfg, lambda df: df.payload is not None)
             if df.payload is not None]
    gt_depth = {df.index: rt.gt(dive, df.payload[0], "depth").astype(np.float32) / s for df in swept}
    out = {}
    for alpha in alphas:
        kf = [replace(df, depth=blended(gt_depth[df.index], df.depth, alpha), T_world_cam=true_pose(df.payload[0]))
              for df in swept]
        errs = []
        for df in kf:
            t = gt_depth[df.index]
            m = (t > 0) & (df.depth > 0) & rt.in_cloud[df.payload[1]]
            errs.append(np.mean(np.abs(df.depth[m] - t[m]) / t[m]))
        row = {"absrel": float(np.mean(errs))}
        for name, runtime, selection, drop in (
                (SELECTIONS[0], rt, True, cfg.fusion.drop_uncertain_points),
                (SELECTIONS[1], no_cut, True, cfg.fusion.drop_uncertain_points),
                (SELECTIONS[2], rt, False, 0.0)):
            clouds = fuse(kf, runtime, map_selection=selection)
            row[name] = {lab: worst_major_error(clouds[lab], truth, drop, cfg.ortho.top_fraction, onto_truth)
                         for lab in LABELS}
        out[alpha] = row
    return out


def main(argv=None) -> None:
    ap = parser(__doc__, sets=True, depth_model=True)
    ap.add_argument("--alphas", nargs="+", type=float, default=[1.0, 0.5, 0.25, 0.0],
                    help="shares of the network's log-depth error to keep (1: as it is, 0: none)")
    args = ap.parse_args(argv)
    sets = overrides(args)
    head = " | ".join(f"{sel}, {lab.split()[0]}" for sel in SELECTIONS for lab in reversed(LABELS))
    print(f"| dive | alpha | AbsRel | {head} |", flush=True)
    for dive in args.dives:
        for alpha, row in measure(dive, args.alphas, sets, args.depth_model).items():
            cells = " | ".join(f"{row[sel][lab][1]:.2f}" for sel in SELECTIONS for lab in reversed(LABELS))
            print(f"| {dive.name} | {alpha:g} | {row['absrel']:.3f} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
