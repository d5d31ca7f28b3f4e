"""What the experiments share: the dives argument, the ground-truth path's cloud, the worst class."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from reeffield import classes as C
from reeffield import metrics as M
from reeffield.io.cover_csv import read_cover
from reeffield.fusion import Fuser
from reeffield.tsdf import Points
from reeffield.video import Dive

from ..cover_sources import Runtime, gt_fusion_pixels, parse_overrides


def parser(doc: str, sets: bool = False, depth_model: bool = False) -> argparse.ArgumentParser:
    """Positional rendered dives; optionally ``--set KEY=VALUE`` (repeatable) and ``--depth-model``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dives", nargs="+", type=Path, help="folders `reeffield synth` wrote")
    if sets:
        ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="another setting than the balanced preset's, e.g. fusion.voxel_per_depth=0.0025")
    if depth_model:
        ap.add_argument("--depth-model", default=None, help="a depth-pose network (.onnx) instead of the shipped one")
    return ap


def overrides(args: argparse.Namespace) -> dict:
    return parse_overrides(getattr(args, "set", []))


def true_cover(truth) -> dict[int, float]:
    """gt/cover.csv: class id -> percent."""
    return {r.id: r.percent for r in read_cover(truth["dir"] / "gt/cover.csv")[0]}


def class_name(cid: int, width: int = 24) -> str:
    return C.CORALSCAPES.by_id(cid).name[:width]


def worst(est: dict[int, float], true: dict[int, float], major_only: bool = True) -> tuple[int, float]:
    """(class id, error in points) of the worst class: of those with >= 5% true cover, or of all."""
    err = M.cover_error(est, true)
    if major_only:
        err = {c: e for c, e in err.items() if true.get(c, 0.0) >= 5.0}
    cid = max(err, key=err.get)
    return cid, err[cid]


def truth_path_cloud(dive: Path, truth, rt: Runtime) -> tuple[Points, float]:
    """The ground-truth path's cloud (GT depth, poses and labels at every GT frame through the map's
    Fuser and far-pixel rules; truth frame) after the map's final drop of its most uncertain points,
    and the voxel size it was fused at."""
    parts: list[Points] = []
    fuser = Fuser(rt.cfg.fusion, parts.append)
    for f in Dive.open([dive / "dive.mp4"]).frames(truth["scene"]["spec"]["gt_every"]):
        depth = rt.gt(dive, f.index, "depth").astype(np.float32)
        labels = rt.gt(dive, f.index, "labels")
        valid, weight = gt_fusion_pixels(depth, labels, rt)
        fuser.add(depth, rt.depth_adapter(f.rgb), labels, np.ones_like(depth), np.zeros_like(depth), rt.K,
                  truth["poses"][f.index], valid, weight)
    fuser.close()
    pts = Points.concat(parts)
    keep = pts.uncertainty <= np.quantile(pts.uncertainty, 1.0 - rt.cfg.fusion.drop_uncertain_points)
    return pts.select(keep), fuser.volume.voxel
