"""Does the depth network stretch or compress each dive's depth range, and would undoing it help?

    python -m lab.range_stretch --dives data/synth/val_camera/dive2108 data/synth/val_camera/dive2100

Per dive, three numbers for a range exponent B (log d' = B log d + (1 - B) log median(d), per frame):
- from the truth: the median over GT frames of the fit log(true depth) = a + B log(network depth);
- from the image motion alone: of the candidate B in ``GRID``, the one whose bent depth, with the
  pose to the depth frame ``GAP`` later refined photometrically (reeffield.refine), leaves the
  least photometric error, summed over every third depth frame (each frame's errors relative to
  its best);
- the worst major-class cover error of the map column of lab.cover_sources (the balanced
  preset's keyframes, swept, fused and voted by the map's code, network labels) at B = 1 and at the
  B from the image motion.
Not part of bench.run: an experiment behind docs/decisions.md ("Sixth session"), printed only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from reeffield.depthpose import DepthPoseEstimator
from reeffield.evaluate import load_truth
from reeffield.refine import gray, photometric_error, refine_pose
from reeffield.video import Dive

from .cover_sources import Runtime, keyframe_inputs, network_geometry, worst_major_error

GRID = (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.35)
GAP = 4  # depth frames between the two frames of a pair (0.53 s at the balanced preset's 7.5 fps)


def bend(depth: np.ndarray, B: float) -> np.ndarray:
    """Depth (..., H, W) with each frame's log range scaled by B about its median."""
    ld = np.log(depth)
    m = np.median(ld, axis=(-2, -1), keepdims=True)
    return np.exp(B * ld + (1.0 - B) * m).astype(depth.dtype)


class BentSession:
    """An onnxruntime session whose ``depth`` output comes out bent by B."""

    def __init__(self, session, B: float):
        self.session, self.B = session, B

    def run(self, names, feeds):
        out = self.session.run(names, feeds)
        return [bend(o, self.B) if n == "depth" else o for n, o in zip(names, out)]

    def __getattr__(self, name):
        return getattr(self.session, name)


def stretch_from_motion(frames: list, K: np.ndarray) -> float:
    """The B of GRID whose bent depth explains the image motion best (see the module's doc)."""
    total = np.zeros(len(GRID))
    for i in range(0, len(frames) - GAP, 3):
        (d, g0, T0), (_, g1, T1) = frames[i], frames[i + GAP]
        T01 = np.linalg.inv(T0) @ T1
        errs = []
        for B in GRID:
            db = bend(d, B)
            T = refine_pose(g0, g1, db, K, T01, iters=8, levels=3, max_points=6000)
            errs.append(photometric_error(g0, g1, db, K, np.linalg.inv(T)))
        errs = np.asarray(errs)
        if np.all(np.isfinite(errs)):
            total += errs / errs.min()
    return GRID[int(np.argmin(total))]


def measure(dive: Path) -> dict:
    truth = load_truth(dive)
    rt = Runtime(Dive.open([dive / "dive.mp4"]))
    cfg = rt.cfg
    gt_every = truth["scene"]["spec"]["gt_every"]
    estimator = DepthPoseEstimator(rt.dp, rt.dp_sess, cfg.depth.stride, K=rt.K, refine=cfg.depth.refine)
    frames, fits = [], []
    for df in estimator.run(keyframe_inputs(dive, truth, rt, segment=False)):  # no labels needed here
        frames.append((df.depth, gray(df.rgb), df.T_world_cam))
        if df.index % gt_every == 0:
            g = rt.gt(dive, df.index, "depth").astype(np.float64)
            m = (g > 0.1) & (g < 15.0)
            fits.append(np.polyfit(np.log(df.depth[m]), np.log(g[m]), 1)[0])
    out = {"B_truth": float(np.median(fits)), "B_motion": stretch_from_motion(frames, rt.K)}
    session = rt.dp_sess
    for key, B in (("cover_B1", 1.0), ("cover_B_motion", out["B_motion"])):
        rt.dp_sess = BentSession(session, B) if B != 1.0 else session
        clouds, sim, _, _ = network_geometry(dive, truth, rt)
        out[key] = worst_major_error(clouds["map"], truth, cfg.fusion.drop_uncertain_points, cfg.ortho.top_fraction,
                                     sim)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="+", type=Path, required=True)
    args = ap.parse_args()
    for dive in args.dives:
        r = measure(dive)
        print(f"{dive.name}: B from the truth {r['B_truth']:.2f}, from the image motion {r['B_motion']:.2f}; "
              f"worst major class at B = 1 {r['cover_B1'][1]:.2f} pp ({r['cover_B1'][0]}), at the motion's B "
              f"{r['cover_B_motion'][1]:.2f} pp ({r['cover_B_motion'][0]})", flush=True)


if __name__ == "__main__":
    main()
