"""Where a map's cover error comes from: the segmentation network or the depth-pose network.

    python -m lab.cover_sources                          # writes lab/results/cover_sources.md
    python -m lab.cover_sources --dives D [D ...] --no-write
    python -m lab.cover_sources --depth-model runs/dp/cand.onnx --no-write   # a candidate network
    python -m lab.cover_sources --dives D [D ...] --tops 0.3,0.5,0.7,1 --no-write  # other ortho votes
    python -m lab.cover_sources --dives D [D ...] --set depth.max_depth_factor=1.0 --no-write  # other settings

Dives: bench.cover_bench's validation, test and check dives, those rendered here (the others are named and
skipped), or --dives.

Per dive, the corridor cover (5 cm ortho grid, the balanced preset's vote fraction, against
gt/cover.csv; worst error over the classes with >= 5% true cover) of four clouds, each fused by the
map's own Fuser and voted by its own ortho code, that differ in where depth, poses and labels come from:

- seen: no cloud — the true cover (gt/cover.csv's nodes) of only those corridor cells the truth cloud
  occupies: what the video saw of the corridor. Its error is coverage alone (seabed never filmed:
  under overhangs, behind colonies);
- vote: no cloud — the same cells, each given the majority class of its true nodes: what a perfect
  cloud's 5 cm majority vote gives; vote minus seen is the vote's own (the cell size's) share;
- truth: GT depth, GT poses and GT labels at every GT frame (the fusion and ortho path alone);
- segmentation: the same GT geometry, labels from the shipped segment network (the runtime's tiling
  and flip averaging);
- geometry: the shipped depth-pose network's depth, poses and uncertainty on the frames `reeffield map
  --preset balanced` fuses, labels from the GT frame nearest each keyframe (the validation dives have
  GT on every 3rd frame: at most one video frame away, reported);
- map: both networks, as `reeffield map --preset balanced` fuses them.

and, to split the geometry's error between depth and poses, three clouds of only those depth frames
that have a GT frame (every 12th video frame at 30 fps, 2.5 a second, where the map fuses 3.75
keyframes a second; GT labels of that frame, no offset). Fewer frames see each cell fewer times, so
compare these three with each other, not with the columns above:

- net geometry at GT frames: the network's depth and poses (the geometry source on fewer frames);
- net depth, GT poses: the network's depth, scaled by the Sim(3), on the true camera poses;
- GT depth, net poses: the true depth on the network's poses moved by the Sim(3).

The network clouds are moved into the truth by the Sim(3) of the camera poses (reeffield.evaluate.align),
as bench.cover_bench does. A column near "map" says that source alone explains the map's error.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from reeffield import classes as C
from reeffield import metrics as M
from reeffield.config import preset, with_overrides
from reeffield.depthpose import DepthPoseEstimator
from reeffield.errors import ReeffieldError
from reeffield.evaluate import align, apply_sim3, corridor_cover, load_truth, seen_truth
from reeffield.io.cover_csv import read_cover
from reeffield.ortho import ortho_grid
from reeffield.models import resolve
from reeffield.fusion import Fuser, far_pixel_rules, fusion_pixels
from reeffield.pipeline import depth_stream, inputs_for
from reeffield.tsdf import Points
from reeffield.video import Dive

from bench.colmap_bench import MAJOR_PERCENT
from bench.common import write_section

from . import RESULTS
from bench.cover_bench import SYNTH, worst_major
SOURCES = ("seen", "vote", "truth", "segmentation", "geometry", "map")
SPLIT = ("net geometry at GT frames", "net depth, GT poses", "GT depth, net poses")
CELL = 0.05  # m, the metric ortho cell


class Runtime:
    """The balanced preset's networks, sessions and frame adapters for one video size."""

    def __init__(self, video: Dive, depth_model: str | None = None, segment_model: str | None = None,
                 overrides: dict | None = None):
        """depth_model, segment_model: a manifest name or .onnx path instead of the shipped network;
        overrides: other settings than the preset's, as dotted names (``{"fusion.voxel_per_depth": 0.004}``)."""
        self.cfg = with_overrides(preset("balanced"), **{"depth.model": depth_model, "segment.model": segment_model,
                                                         **(overrides or {})})
        # the map's own stage 1 (pipeline.inputs_for), so a setting acts here as in the map; two
        # threads a session (the networks run one at a time here, side by side in the map)
        inputs = inputs_for(replace(self.cfg, threads=4), video)
        self.inputs = inputs
        self.dp, self.seg_info = inputs.dp_info, inputs.seg_info
        self.dp_sess = inputs.estimator.session
        self.camera, self.depth_adapter, self.K = inputs.camera, inputs.depth_adapter, inputs.K
        self.segmenter, self.seg_adapter = inputs.segmenter, inputs.seg_adapter
        self.in_cloud = self.seg_info.classes.lut("in_point_cloud")
        camera = self.camera
        # GT maps (distorted, full size) straight into the depth network's rectified image
        self.maps = camera.rectify_maps(self.depth_adapter.camera)

    def segment(self, rgb_full: np.ndarray):
        return self.segmenter(self.seg_adapter(rgb_full), self.dp.input_size)

    def gt(self, dive: Path, k: int, what: str) -> np.ndarray:
        name = f"gt/depth/{k:06d}.tiff" if what == "depth" else f"gt/labels/{k:06d}.png"
        img = cv2.imread(str(dive / name), cv2.IMREAD_UNCHANGED)
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST)


def worst_major_error(points: Points, truth, drop_uncertain: float, top_fraction: float, sim=None,
                      major_only: bool = True) -> tuple[str, float]:
    """(worst major class — any class if not major_only —, its error in points) of a cloud, after
    the map's final drop of the most uncertain points, moved into the truth by ``sim`` (None: already there)."""
    keep = np.ones(len(points), bool)
    if drop_uncertain > 0 and len(points):
        keep = points.uncertainty <= np.quantile(points.uncertainty, 1.0 - drop_uncertain)
    xyz = points.xyz[keep].astype(np.float64)
    if sim is not None:
        xyz = apply_sim3(xyz, sim)
    est = corridor_cover(lambda: [(xyz, points.rgb[keep], points.label[keep])], truth, CELL, C.CORALSCAPES,
                         top_fraction)
    return _worst_against_truth(est, truth, major_only)


def _worst_against_truth(est: dict[int, float], truth, major_only: bool = True) -> tuple[str, float]:
    true = {r.id: r.percent for r in read_cover(truth["dir"] / "gt/cover.csv")[0]}
    name = lambda cid: C.CORALSCAPES.by_id(cid).name  # noqa: E731
    if not major_only:
        err = M.cover_error(est, true)
        worst = max(err, key=err.get)
        return name(worst), err[worst]
    # the shape evaluate_map reports, so cover_bench's rule picks the worst major class
    return worst_major({"cover": {"per_class_pp": {name(c): e for c, e in M.cover_error(est, true).items()},
                                  "truth": {name(c): p for c, p in true.items()}}})


def seen_cover_errors(points: Points, truth) -> dict[str, tuple[str, float]]:
    """(worst major class, error) of the truth as far as a cloud (in the truth frame) saw the
    corridor: "seen" and "vote" of reeffield.evaluate.seen_truth."""
    c = truth["scene"]["corridor"]
    grid = ortho_grid(points.xyz.astype(np.float64), points.rgb, points.label, CELL, 1.0,
                      bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
    try:
        seen, vote = seen_truth(grid, truth)
    except ReeffieldError as e:
        raise SystemExit(f"error: {e}") from None
    return {"seen": _worst_against_truth(seen, truth), "vote": _worst_against_truth(vote, truth)}


def gt_fusion_pixels(depth: np.ndarray, labels: np.ndarray, rt: Runtime) -> tuple[np.ndarray, np.ndarray]:
    """(valid, weight) of a true depth map's pixels: a depth, a class that belongs in the cloud, and
    the map's far-pixel rules (the true depth has no uncertainty to rank by)."""
    return far_pixel_rules(depth, (depth > 0) & rt.in_cloud[labels], rt.cfg)


def gt_geometry(dive: Path, truth, rt: Runtime) -> dict[str, Points]:
    """Clouds of GT depth and poses at every GT frame, with GT labels and with the network's."""
    cfg = rt.cfg
    parts = {"truth": [], "segmentation": []}
    fusers = {k: Fuser(cfg.fusion, parts[k].append) for k in parts}
    step = truth["scene"]["spec"]["gt_every"]
    video = Dive.open([dive / "dive.mp4"])
    for f in video.frames(step):
        depth = rt.gt(dive, f.index, "depth").astype(np.float32)
        gt_labels = rt.gt(dive, f.index, "labels")
        rgb = rt.depth_adapter(f.rgb)
        T = truth["poses"][f.index]
        seg = rt.segment(f.rgb)
        for name, labels, prob in (("truth", gt_labels, np.ones_like(depth)), ("segmentation", seg.labels, seg.prob)):
            valid, weight = gt_fusion_pixels(depth, labels, rt)
            fusers[name].add(depth, rgb, labels, prob, np.zeros_like(depth), rt.K, T, valid, weight)
    for fu in fusers.values():
        fu.close()
    return {k: Points.concat(v) for k, v in parts.items()}


def keyframe_inputs(dive: Path, truth, rt: Runtime, offsets: list[int] | None = None, segment: bool = True):
    """The depth-pose estimator's input at the balanced preset's rate: (index, t, model-size RGB,
    payload), the payload of each keyframe (GT frame k nearest it, k's GT labels, the shipped segment
    network's output, None without ``segment``) and None for the other frames; how many video frames
    each k lies from its keyframe is appended to ``offsets``."""
    video = Dive.open([dive / "dive.mp4"])
    step = max(1, int(round(video.fps / rt.cfg.depth.rate_fps)))
    gt_every = truth["scene"]["spec"]["gt_every"]
    last = (len(truth["times"]) - 1) // gt_every * gt_every
    for n, f in enumerate(video.frames(step)):
        payload = None
        if n % rt.cfg.segment.every == 0:
            k = min(int(round(f.index / gt_every)) * gt_every, last)
            if offsets is not None:
                offsets.append(abs(f.index - k))
            payload = (k, rt.gt(dive, k, "labels"), rt.segment(f.rgb) if segment else None)
        yield f.index, f.t, rt.depth_adapter(f.rgb), payload


def network_geometry(dive: Path, truth, rt: Runtime) -> tuple[dict[str, Points], tuple, int, list]:
    """Clouds of the depth-pose network on the balanced preset's frames, with GT labels (nearest GT
    frame) and with the network's; the Sim(3) that moves them into the truth; how many video
    frames at most the GT labels were away from their keyframe; and the depth frames (DepthFrames)
    that have a GT frame."""
    cfg = rt.cfg
    gt_every = truth["scene"]["spec"]["gt_every"]
    estimator = DepthPoseEstimator(rt.dp, rt.dp_sess, cfg.depth.stride, K=rt.K, refine=cfg.depth.refine)

    offsets = [0]
    parts = {"geometry": [], "map": []}
    fusers = {k: Fuser(cfg.fusion, parts[k].append) for k in parts}
    times, poses, at_gt = [], [], []
    # the split below uses the depth frames at GT frames too: the map's sweep refines them alike
    wanted = lambda df: df.payload is not None or df.index % gt_every == 0  # noqa: E731
    for df in depth_stream(estimator.run(keyframe_inputs(dive, truth, rt, offsets)), rt.K, cfg, wanted):
        times.append(df.t)
        poses.append(df.T_world_cam)
        if df.index % gt_every == 0:
            at_gt.append(df)
        if df.payload is None:
            continue
        _, gt_labels, seg = df.payload
        for name, labels, prob in (("geometry", gt_labels, np.ones_like(df.depth)), ("map", seg.labels, seg.prob)):
            valid, weight = fusion_pixels(df, labels, rt.in_cloud, cfg, rt.K)
            if valid.any():
                fusers[name].add(df.depth, df.rgb, labels, prob, df.uncertainty, rt.K, df.T_world_cam, valid, weight)
    for fu in fusers.values():
        fu.close()
    _, sim, _, _ = align(np.array(times), np.stack(poses), truth)
    return {k: Points.concat(v) for k, v in parts.items()}, sim, max(offsets), at_gt


def split_geometry(dive: Path, truth, rt: Runtime, at_gt: list, sim) -> dict[str, Points]:
    """The SPLIT clouds (truth frame) of the depth frames that have a GT frame: the network's depth
    and poses, its depth on the true poses, the true depth on its poses."""
    cfg = rt.cfg
    s, R, t = sim

    def moved(T):  # a network pose in the truth frame: rotated, its centre moved by the similarity
        out = np.eye(4)
        out[:3, :3] = R @ T[:3, :3]
        out[:3, 3] = s * R @ T[:3, 3] + t
        return out

    parts = {k: [] for k in SPLIT}
    fusers = {k: Fuser(cfg.fusion, parts[k].append) for k in SPLIT}
    for df in at_gt:
        labels = rt.gt(dive, df.index, "labels")
        valid, weight = fusion_pixels(df, labels, rt.in_cloud, cfg, rt.K)
        gt_depth = rt.gt(dive, df.index, "depth").astype(np.float32)
        gt_valid, gt_weight = gt_fusion_pixels(gt_depth, labels, rt)
        ones, none = np.ones_like(df.depth), np.zeros_like(df.depth)
        # the true depth has no uncertainty: the final drop of uncertain points keeps all of its cloud
        for name, depth, unc, T, v, w in (
                (SPLIT[0], df.depth * s, df.uncertainty, moved(df.T_world_cam), valid, weight),
                (SPLIT[1], df.depth * s, df.uncertainty, truth["poses"][df.index], valid, weight),
                (SPLIT[2], gt_depth, none, moved(df.T_world_cam), gt_valid, gt_weight)):
            if v.any():
                fusers[name].add(depth.astype(np.float32), df.rgb, labels, ones, unc, rt.K, T, v, w)
    for fu in fusers.values():
        fu.close()
    return {k: Points.concat(v) for k, v in parts.items()}


def measure(dive: Path, depth_model: str | None = None, segment_model: str | None = None,
            tops: tuple[float, ...] = (), overrides: dict | None = None) -> dict:
    """Worst major class per source at the balanced preset's vote fraction; with ``tops``, also
    per source at each of those fractions (``out["tops"][source][top]``)."""
    truth = load_truth(dive)
    rt = Runtime(Dive.open([dive / "dive.mp4"]), depth_model, segment_model, overrides)
    top, drop = rt.cfg.ortho.top_fraction, rt.cfg.fusion.drop_uncertain_points
    out = {"tops": {}}
    clouds = [(name, pts, 0.0, None) for name, pts in gt_geometry(dive, truth, rt).items()]
    for name, err in seen_cover_errors(clouds[0][1], truth).items():
        out[name] = err
        out["tops"][name] = {t: err for t in tops}  # no points vote: the same at every fraction
    out["truth_any"] = worst_major_error(clouds[0][1], truth, 0.0, top, None, major_only=False)
    net, sim, offset, at_gt = network_geometry(dive, truth, rt)
    clouds += [(name, pts, drop, sim) for name, pts in net.items()]
    clouds += [(name, pts, drop, None) for name, pts in split_geometry(dive, truth, rt, at_gt, sim).items()]
    for name, pts, dropped, moved in clouds:
        out[name] = worst_major_error(pts, truth, dropped, top, moved)
        out["tops"][name] = {t: worst_major_error(pts, truth, dropped, t, moved) for t in tops}
    out["offset"] = offset
    return out


def tops_table(rows: list[tuple[str, dict]], tops: tuple[float, ...]) -> str:
    """Worst major class of each source re-voted with each fraction of the cells' highest points."""
    lines = ["| dive | source | " + " | ".join(f"top {t:g}" for t in tops) + " |", "|---|---|" + "---|" * len(tops)]
    for dive, r in rows:
        for s in SOURCES:
            lines.append(f"| {dive} | {s} | " + " | ".join(f"{r['tops'][s][t][1]:.2f} pp" for t in tops) + " |")
    for s in SOURCES:
        lines.append(f"| mean | {s} | " + " | ".join(f"{np.mean([r['tops'][s][t][1] for _, r in rows]):.2f} pp"
                                                   for t in tops) + " |")
    return "\n".join(lines)


def table(rows: list[tuple[str, dict]]) -> str:
    cols = [*SOURCES[:3], "truth_any", *SOURCES[3:], *SPLIT]
    head = [c if c != "truth_any" else "truth, any class" for c in cols]
    lines = ["| dive | " + " | ".join(head) + " | GT labels' distance from the keyframes |",
             "|---|" + "---|" * (len(cols) + 1)]
    for dive, r in rows:
        lines.append(f"| {dive} | " + " | ".join(f"{r[s][1]:.2f} pp ({r[s][0]})" for s in cols) +
                     f" | <= {r['offset']} video frames |")
    return "\n".join(lines)


def chosen_dives(given: list[Path] | None) -> tuple[list[tuple[str, Path]], list[str]]:
    """(role, dive) pairs to measure and the default dives not rendered here: the given dives (each
    must be a rendered dive: one error line if not), else bench.cover_bench's validation and test
    dives that exist (those missing named once)."""
    if given:
        for d in given:
            if not (d / "scene.json").exists():
                raise SystemExit(f"error: {d} is not a rendered dive — give the folder `reeffield synth` wrote")
        return [("given", d) for d in given], []
    missing = [str(d) for _, d in SYNTH if not (d / "scene.json").exists()]
    if missing:
        print(f"skipping dives not rendered here: {', '.join(missing)} (python -m export.make_dataset "
              "--camera-val / --test / --test-oblique)", flush=True)
    return [(role, d) for role, d in SYNTH if (d / "scene.json").exists()], missing


def add_set_option(ap: argparse.ArgumentParser, example: str) -> None:
    """The ``--set KEY=VALUE`` option (repeatable) of the benches that measure other settings."""
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"another setting than the balanced preset's, e.g. {example} (repeatable; printed only)")


def overrides_from(args: argparse.Namespace) -> dict:
    """The parsed ``--set`` overrides; one error line if they would go into a results file."""
    overrides = parse_overrides(args.set)
    if overrides and not args.no_write:
        raise SystemExit("error: the results file describes the preset — add --no-write to measure with --set")
    return overrides


def parse_overrides(items: list[str]) -> dict:
    """``["fusion.voxel_per_depth=0.0035", ...]`` -> dotted overrides of the balanced preset, each
    value of its field's type; one error line for a malformed item or an unknown setting."""
    cfg = preset("balanced")
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, _, name = key.partition(".")
        if not sep or not hasattr(getattr(cfg, section, None), name or "\0"):
            raise SystemExit(f"error: --set {item!r}: give SECTION.NAME=VALUE of a map setting, "
                             "e.g. fusion.voxel_per_depth=0.0035")
        kind = type(getattr(getattr(cfg, section), name))
        try:
            if kind is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                out[key] = value.lower() in ("true", "1")
                continue
            out[key] = kind(value) if kind in (int, float, str) else float(value)
        except ValueError:
            raise SystemExit(f"error: --set {item!r}: {value!r} is not a {kind.__name__}") from None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="+", type=Path, default=None)
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--depth-model", default=None, help="a depth-pose network (.onnx) instead of the shipped one")
    ap.add_argument("--segment-model", default=None, help="a segmentation network (.onnx) instead of the shipped one")
    ap.add_argument("--tops", default="", help="also re-vote every cloud with these fractions of each cell's highest "
                                               "points, e.g. 0.3,0.5,0.7,1 (printed only)")
    add_set_option(ap, "depth.max_depth_factor=1.0 or fusion.voxel_per_depth=0.0035")
    args = ap.parse_args()
    overrides = overrides_from(args)
    try:
        tops = tuple(float(t) for t in args.tops.split(",") if t.strip())
    except ValueError:
        raise SystemExit(f"error: --tops {args.tops!r} is not a comma-separated list of fractions, e.g. 0.3,0.7,1") from None
    if any(not 0 < t <= 1 for t in tops):
        raise SystemExit(f"error: --tops {args.tops!r}: each fraction must be in (0, 1]")
    if tops and not args.no_write:
        raise SystemExit("error: the results file holds the preset's own vote — add --no-write to re-vote with --tops")
    if (args.depth_model or args.segment_model) and not args.no_write:
        raise SystemExit("error: the results file describes the shipped networks — add --no-write to measure a candidate")
    for path, kind in ((args.depth_model, "depthpose"), (args.segment_model, "segment")):
        try:  # a missing, broken or wrong-kind network fails here in one line, not after the first dive's GT pass
            resolve(path or kind, kind)
        except ReeffieldError as e:
            raise SystemExit(f"error: {e}") from None
    dives, missing = chosen_dives(args.dives)
    rows = []
    for role, dive in dives:
        rows.append((f"{dive.name} ({role})", measure(dive, args.depth_model, args.segment_model, tops, overrides)))
        print(table(rows[-1:]), flush=True)
    body = table(rows)
    if tops:
        print(tops_table(rows, tops))
    if args.no_write:
        return
    text = (f"The worst major-class cover error (classes with >= {MAJOR_PERCENT:g}% true cover; issue goal 5 "
            "points) of four clouds fused and voted by the map's own code, after seen = the true cover of only the "
            "corridor cells the truth cloud occupies (coverage alone, no cloud) and vote = those cells each given the "
            "majority class of its true nodes (a perfect cloud's 5 cm vote): truth = GT depth, poses and labels; "
            "segmentation = GT depth and poses, the shipped segment network's labels; geometry = the shipped "
            "depth-pose network's depth and poses on the balanced preset's frames, GT labels of the GT frame "
            "nearest each keyframe (last column); map = both networks. Where a column is close to the map's, that "
            "source alone explains the map's error. \"truth, any class\": the GT path's worst class of all "
            "(the issue's 1-point check is per class). The last three split the geometry's error, on only the "
            "depth frames that have a GT frame (2.5 a second, where the map fuses 3.75 keyframes: compare them with "
            "each other): the network's depth and poses there, its depth on the true poses, the true depth on its "
            "poses; where \"GT depth, net poses\" is small, the network's depth is the error."
            + (f" Not rendered on this machine, so not measured: {', '.join(missing)}." if missing else "")
            + "\n\n" + body)
    write_section("cover_sources", "Where the cover error comes from: segmentation or geometry",
                  "python -m lab.cover_sources", text, folder=RESULTS)


if __name__ == "__main__":
    main()
