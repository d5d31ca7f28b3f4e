"""What perfect poses or a perfect depth would buy the cover: oracles on the rendered dives.

    python -m lab.depth_oracles                # writes lab/results/depth_oracles.md
    python -m lab.depth_oracles --dives data/synth/val_camera/dive2103 --no-write

Per dive, the worst major-class corridor cover error (as lab.cover_sources measures it: 5 cm
ortho grid, the balanced preset's vote, against gt/cover.csv) of clouds fused by the map's own
Fuser from the balanced preset's keyframes, each with GT labels (the geometry's error alone) and
with the shipped segment network's labels (as the map has them):

- map: the network's depth swept against its neighbours on its own poses and fused on them
  (lab.cover_sources' geometry and map columns);
- swept on true poses: the network's depth swept against neighbours placed by the true poses and
  fused on the true poses: what perfect poses would buy, the depth left as far as the sweep gets it;
- true depth at keyframes: each keyframe's depth and pose those of the GT frame nearest it (at most
  one video frame away, as its GT labels), selected as the map selects pixels (the incidence cut,
  the network frame's uncertainty drop, the far-pixel rules, the final drop of uncertain points):
  what a perfect depth network would buy;
- true depth at keyframes, every pixel: the same with only the far-pixel rules (what the GT path
  of lab.cover_sources fuses, here on the keyframes): the map's pixel selection's own share.

The true poses are brought into the network's units by the scale of the Sim(3) of its trajectory,
so the same sweep and fusion settings apply. Also the mean absolute relative error of the swept
depth against the true depth, on the keyframes that are GT frames, swept on the network's and on
the true poses.

Dives: bench.cover_bench's validation and test dives (those rendered here), or --dives.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from reeffield.depthpose import DepthFrame, DepthPoseEstimator
from reeffield.evaluate import align, load_truth
from reeffield.fusion import Fuser, fusion_pixels
from reeffield.pipeline import depth_stream
from reeffield.tsdf import Points
from reeffield.video import Dive

from bench.common import write_section

from . import RESULTS
from .cover_sources import (Runtime, add_set_option, chosen_dives, gt_fusion_pixels, keyframe_inputs,
                            overrides_from, worst_major_error)

CLOUDS = ("map", "swept on true poses", "true depth at keyframes", "true depth at keyframes, every pixel")
LABELS = ("GT labels", "network labels")


def fuse(frames, rt: Runtime, map_selection: bool = True) -> dict[str, Points]:
    """Clouds of the keyframes among ``frames`` (DepthFrames whose payload is keyframe_inputs' (k, GT
    labels, segmentation)), one with GT labels and one with the network's; pixels selected as the
    map selects them, or (``map_selection`` False) by the far-pixel rules alone."""
    parts = {k: [] for k in LABELS}
    fusers = {k: Fuser(rt.cfg.fusion, parts[k].append) for k in LABELS}
    for df in frames:
        if df.payload is None:
            continue
        _, gt_labels, seg = df.payload
        for name, labels, prob in ((LABELS[0], gt_labels, np.ones_like(df.depth)), (LABELS[1], seg.labels, seg.prob)):
            if map_selection:
                valid, weight = fusion_pixels(df, labels, rt.in_cloud, rt.cfg, rt.K)
            else:
                valid, weight = gt_fusion_pixels(df.depth, labels, rt)
            if valid.any():
                fusers[name].add(df.depth, df.rgb, labels, prob, df.uncertainty, rt.K, df.T_world_cam, valid, weight)
    for fu in fusers.values():
        fu.close()
    return {k: Points.concat(v) for k, v in parts.items()}


def abs_rel(frames: list[DepthFrame], dive: Path, rt: Runtime, scale: float) -> float:
    """Mean absolute relative error (depth x scale against the truth) over the keyframes that are
    GT frames, on pixels of classes that go into the cloud."""
    errors = []
    for df in frames:
        if df.payload is None or df.payload[0] != df.index:
            continue
        gt = rt.gt(dive, df.index, "depth").astype(np.float32)
        mask = (gt > 0) & (df.depth > 0) & rt.in_cloud[df.payload[1]]
        errors.append(np.mean(np.abs(df.depth[mask] * scale - gt[mask]) / gt[mask]))
    return float(np.mean(errors)) if errors else float("nan")


def network_frames(dive: Path, truth, rt: Runtime) -> tuple[list[DepthFrame], tuple, Callable[[int], np.ndarray]]:
    """The depth-pose network's frames at the balanced preset's rate (keyframe_inputs' payloads, not
    yet swept), the Sim(3) of its trajectory into the truth, and the true pose of a GT frame in the
    network's units (its centre divided by the Sim(3)'s scale)."""
    cfg = rt.cfg
    estimator = DepthPoseEstimator(rt.dp, rt.dp_sess, cfg.depth.stride, K=rt.K, refine=cfg.depth.refine)
    frames = list(estimator.run(keyframe_inputs(dive, truth, rt)))
    _, sim, _, _ = align(np.array([f.t for f in frames]), np.stack([f.T_world_cam for f in frames]), truth)

    def true_pose(index: int) -> np.ndarray:
        T = np.array(truth["poses"][index], np.float64)
        T[:3, 3] /= sim[0]
        return T

    return frames, sim, true_pose


def measure(dive: Path, overrides: dict | None = None) -> dict:
    truth = load_truth(dive)
    rt = Runtime(Dive.open([dive / "dive.mp4"]), overrides=overrides)
    cfg = rt.cfg
    frames, sim, true_pose = network_frames(dive, truth, rt)
    s = sim[0]
    onto_truth = (s, np.eye(3), np.zeros(3))  # clouds on the true poses: only the unit differs

    def wanted(df):
        return df.payload is not None

    # copies of the frames, so the sweep (which sets each keyframe's depth anew) leaves ``frames``'
    # network depth as it was
    own = [replace(df) for df in frames]
    on_truth = [replace(df, T_world_cam=true_pose(df.index)) for df in frames]
    true_depth = [replace(df, depth=rt.gt(dive, df.payload[0], "depth").astype(np.float32) / s,
                          T_world_cam=true_pose(df.payload[0])) for df in frames if df.payload is not None]
    clouds = {CLOUDS[0]: (fuse(depth_stream(iter(own), rt.K, cfg, wanted), rt), sim, cfg.fusion.drop_uncertain_points),
              CLOUDS[1]: (fuse(depth_stream(iter(on_truth), rt.K, cfg, wanted), rt), onto_truth,
                          cfg.fusion.drop_uncertain_points),
              CLOUDS[2]: (fuse(true_depth, rt), onto_truth, cfg.fusion.drop_uncertain_points),
              # the true depth has no uncertainty: as the GT path, nothing is dropped at the end
              CLOUDS[3]: (fuse(true_depth, rt, map_selection=False), onto_truth, 0.0)}
    out = {name: {lab: worst_major_error(pts, truth, drop, cfg.ortho.top_fraction, moved)
                  for lab, pts in by_label.items()} for name, (by_label, moved, drop) in clouds.items()}
    spec = truth["scene"]["spec"]
    out["filmed"] = (-float(spec["path"]["pitch_deg"]), float(spec["optics"]["turbidity"]))
    out["absrel"] = {"network": abs_rel(frames, dive, rt, s), "swept": abs_rel(own, dive, rt, s),
                     "swept on true poses": abs_rel(on_truth, dive, rt, s)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="+", type=Path, default=None)
    ap.add_argument("--no-write", action="store_true", help="print only")
    add_set_option(ap, "depth.min_incidence=0")
    args = ap.parse_args()
    overrides = overrides_from(args)
    dives, missing = chosen_dives(args.dives)
    if not dives:
        raise SystemExit("error: no rendered dives here — python -m export.make_dataset --out data/synth "
                         "--camera-val (and --test, --test-oblique)")
    head = [f"{c}, {lab}" for c in CLOUDS for lab in LABELS]
    lines = ["| dive | filmed: degrees down, turbidity | " + " | ".join(head)
             + " | AbsRel: network / swept / swept on true poses |", "|---|" + "---|" * (len(head) + 2)]
    print("\n".join(lines), flush=True)
    for role, dive in dives:
        r = measure(dive, overrides)
        a = r["absrel"]
        cells = " | ".join(f"{r[c][lab][1]:.2f} pp ({r[c][lab][0]})" for c in CLOUDS for lab in LABELS)
        lines.append(f"| {dive.name} ({role}) | {r['filmed'][0]:.1f}, {r['filmed'][1]:.2f} | {cells}"
                     f" | {a['network']:.3f} / {a['swept']:.3f} / {a['swept on true poses']:.3f} |")
        print(lines[-1], flush=True)
    if args.no_write:
        return
    text = ("The worst major-class cover error (classes with >= 5% true cover) of clouds fused by the map's own code "
            "from the balanced preset's keyframes, with GT labels and with the shipped segment network's: map = the "
            "network's swept depth on its own poses; swept on true poses = its depth swept and fused on the true "
            "poses (perfect poses); true depth at keyframes = the depth and pose of the GT frame nearest each "
            "keyframe, with the map's pixel selection (a perfect depth network); ..., every pixel = the same with "
            "the far-pixel rules only (the selection's own share). AbsRel: mean absolute relative error of the "
            "keyframes' depth that are GT frames, as the network gives it, swept on its poses, swept on the true poses; "
            "filmed: the dive's camera pitch below the horizon and water turbidity (scene.json)."
            + (f" Not rendered on this machine, so not measured: {', '.join(missing)}." if missing else "")
            + "\n\n" + "\n".join(lines))
    write_section("depth_oracles", "What perfect poses or a perfect depth would buy the cover",
                  "python -m lab.depth_oracles", text, folder=RESULTS)


if __name__ == "__main__":
    main()
