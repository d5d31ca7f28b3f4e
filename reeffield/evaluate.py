"""``reeffield eval``: a map (and optionally the models) against a dive's ground truth.

Everything that compares a map to the truth first aligns the map's trajectory to the true one by
Sim(3) (frames matched by time), then moves the cloud with the same similarity — so the cloud is
judged in the truth's metric, gravity-aligned frame. ATE is the usual Umeyama fit of the camera
centres; the cloud's similarity also fits the viewing directions (metrics.umeyama_views), because
centres along a nearly straight transect leave the roll about the path free, and a few degrees
there put a cloud seen from 8 m a metre off and crop the wrong corridor for cover.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from . import metrics as M
from .camera import Camera, FrameAdapter
from .classes import CORALSCAPES, ClassTable
from .config import OrthoConfig
from .cover import cover, cover_rows
from .errors import InputError
from .io.cover_csv import read_cover
from .io.ply import ply_points, read_header
from .io.trajectory import read_tum
from .ortho import OrthoGrid, ortho_grid_chunked, tie_ranks, world_cells


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(f"{what} not found: {path}", "give the folder written by reeffield synth (with gt/)")
    return path


def load_truth(dive: Path) -> dict:
    dive = Path(dive)
    scene = json.loads(_require(dive / "scene.json", "scene.json").read_text())
    t, poses = read_tum(_require(dive / "gt/trajectory.txt", "ground-truth trajectory"))
    return {"scene": scene, "times": t, "poses": poses, "dir": dive,
            "camera": Camera.from_dict(json.loads((dive / "gt/intrinsics.json").read_text()))}


def viewing_distance(truth, frames: np.ndarray, samples: int = 24) -> float:
    """Median true depth (metres) over up to ``samples`` of the given frames that have a GT depth
    map (open water excluded)."""
    folder = Path(truth["dir"]) / "gt" / "depth"
    have = [k for k in np.unique(frames) if (folder / f"{k:06d}.tiff").exists()]
    if not have:
        raise InputError(f"no ground-truth depth maps in {folder} for the map's frames",
                         "evaluate against the dive folder reeffield synth wrote")
    pick = [have[i] for i in np.linspace(0, len(have) - 1, min(samples, len(have))).round().astype(int)]
    meds = []
    for k in pick:
        d = cv2.imread(str(folder / f"{k:06d}.tiff"), cv2.IMREAD_UNCHANGED)
        d = d[d > 0]
        if d.size:
            meds.append(float(np.median(d)))
    if not meds:
        raise InputError(f"the ground-truth depth maps in {folder} see only open water", "check the dive")
    return float(np.median(meds))


def align(est_times, est_poses, truth) -> tuple[M.TrajectoryError, tuple, tuple, float]:
    """(ATE of the camera centres, the similarity of the whole poses that moves the map into the
    truth, the similarity of the centres alone (what the ATE uses; it leaves the roll about a
    straight path arbitrary), the viewing distance in metres that weighted the orientations)."""
    ig, ie = M.associate(truth["times"], est_times, max_dt=0.5 / max(truth["scene"]["spec"]["fps"], 1))
    if len(ig) < 3:
        raise InputError("fewer than 3 frames of the map match the truth in time",
                         "was the map made from this dive's video?")
    est, gt = est_poses[ie], truth["poses"][ig]
    err = M.trajectory_error(gt, est)
    distance = viewing_distance(truth, ig)
    return err, M.umeyama_views(est, gt, distance), M.umeyama(est[:, :3, 3], gt[:, :3, 3]), distance


def apply_sim3(xyz: np.ndarray, sim) -> np.ndarray:
    s, R, t = sim
    return s * xyz @ R.T + t


def surface_distance(xyz: np.ndarray, truth, sample: int = 200_000) -> dict:
    """Vertical distance of points (truth frame) to the true seabed (an upper bound on the distance
    to the surface), over a sample of the points."""
    from .synth import Dive
    from .synth.dive import spec_from_record

    dive = Dive(spec_from_record(truth["scene"]))
    rng = np.random.default_rng(0)
    pts = xyz if len(xyz) <= sample else xyz[rng.choice(len(xyz), sample, replace=False)]
    h = dive.heights(pts[:, 0], pts[:, 1])
    d = np.abs(pts[:, 2] - h)
    return {"median_m": float(np.median(d)), "p90_m": float(np.quantile(d, 0.9)), "points": int(len(pts))}


def corridor_cover(chunks, truth, cell: float, table: ClassTable,
                   top_fraction: float = OrthoConfig.top_fraction) -> dict[int, float]:
    """Cover of the surveyed corridor from a cloud in the truth frame, given as point chunks
    (see :func:`reeffield.ortho.ortho_grid_chunked`)."""
    c = truth["scene"]["corridor"]
    grid = ortho_grid_chunked(chunks, cell, top_fraction, bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
    if not grid.occupied.any():
        return {}
    return {r.id: r.percent for r in cover(grid, table)}


def seen_truth(grid: OrthoGrid, truth, table: ClassTable = CORALSCAPES) -> tuple[dict[int, float], dict[int, float]]:
    """The true cover as far as a cloud saw the corridor, for an ortho grid of the corridor (in the
    truth frame, origin at the corridor's corner): over only the grid's occupied cells,
    (seen) the classes of the seabed nodes gt/cover.csv counts, and (vote) those cells each given the
    majority class of its nodes — what a perfect cloud's majority vote gives at this cell size.
    seen minus gt/cover.csv is coverage alone; vote minus seen is the cell vote's own share."""
    from .synth import Dive
    from .synth.dive import spec_from_record

    c = truth["scene"]["corridor"]
    world = Dive(spec_from_record(truth["scene"]))
    if any(abs(world.corridor[k] - c[k]) > 1e-9 for k in ("x0", "x1", "y0", "y1")):
        raise InputError(f"{truth['dir']} was rendered with another corridor than this reeffield draws",
                         "render it again: its command is in its scene.json")
    x, y, cls = world.corridor_nodes()
    H, W = grid.shape
    j = np.clip(np.floor((x - grid.origin[0]) / grid.cell).astype(np.int64), 0, W - 1)
    i = np.clip(np.floor((y - grid.origin[1]) / grid.cell).astype(np.int64), 0, H - 1)
    seen = grid.occupied[i, j]
    # nodes per (cell, class), then per cell the class with the most, a tie broken as the ortho grid
    # breaks it: memory follows the nodes, not cells x classes
    keys, n = np.unique((i * W + j)[seen] * 256 + cls[seen], return_counts=True)
    cell_of, class_of = keys // 256, keys % 256
    rank = tie_ranks(*world_cells(grid.origin, grid.cell, W, cell_of), class_of)
    order = np.lexsort((~rank, -n, cell_of))  # ~: the highest rank first
    first = np.r_[True, cell_of[order][1:] != cell_of[order][:-1]]
    majority = class_of[order][first]

    def percent(labels: np.ndarray) -> dict[int, float]:
        ids, n = np.unique(labels, return_counts=True)
        return {r.id: r.percent for r in cover_rows(dict(zip(ids.tolist(), n.tolist())), 1.0, table)}

    return percent(cls[seen]), percent(majority)


def evaluate_map(ply: Path, dive: Path, cell: float = 0.05, top_fraction: float | None = None,
                 views: bool = True) -> dict:
    """Trajectory, cloud-to-seabed distance, corridor cover and markers of a map against a dive.
    top_fraction: the ortho vote's share of each cell's highest points (None: what the map's
    run.json used, else the default); views: move the cloud by the Sim(3) of the whole poses, else
    by that of the camera centres alone (see :func:`align`)."""
    ply = Path(ply)
    truth = load_truth(dive)
    stem = ply.with_suffix("")
    t, poses = read_tum(_require(Path(f"{stem}.trajectory.txt"), "map trajectory"))
    err, whole, centres, distance = align(t, poses, truth)
    sim = whole if views else centres
    out = {"trajectory": asdict(err),
           "alignment": {"viewing_distance_m": distance, "scale": sim[0],
                         # how far the old fit (camera centres only) turns the cloud from the whole poses' fit
                         "centres_alone_differ_deg": M.rotation_angle_deg(whole[1] @ centres[1].T)}}
    _, n, info = read_header(ply)
    to_truth = ply_points(ply, lambda xyz: apply_sim3(xyz, sim))
    # a strided sample of the cloud for the seabed distance (the cloud itself may not fit in memory)
    stride = max(1, n // 200_000)
    sample = np.concatenate([xyz[::stride] for xyz, _, _ in to_truth()] or [np.zeros((0, 3))])
    out["cloud"] = {"points": int(n), **surface_distance(sample, truth)}
    table = ClassTable.from_metadata(info["classes"]) if info["classes"] else CORALSCAPES
    if top_fraction is None:
        run = Path(f"{stem}.run.json")
        cfg = json.loads(run.read_text()).get("config", {}) if run.exists() else {}
        top_fraction = cfg.get("ortho", {}).get("top_fraction", OrthoConfig.top_fraction)
    est_cover = corridor_cover(to_truth, truth, cell, table, top_fraction)
    gt_rows, _ = read_cover(truth["dir"] / "gt/cover.csv")
    true_cover = {r.id: r.percent for r in gt_rows}
    errs = M.cover_error(est_cover, true_cover)
    out["cover"] = {"per_class_pp": {CORALSCAPES.by_id(c).name: e for c, e in errs.items()},
                    "max_pp": max(errs.values()) if errs else float("nan"),
                    "estimate": {CORALSCAPES.by_id(c).name: p for c, p in est_cover.items()},
                    "truth": {CORALSCAPES.by_id(c).name: p for c, p in true_cover.items()}}
    mk = Path(f"{stem}.markers.json")
    gt_mk = truth["dir"] / "gt/markers.json"
    if mk.exists() and gt_mk.exists():
        est = {int(k): np.asarray(p) for k, p in json.loads(mk.read_text())["markers"].items()}
        g = json.loads(gt_mk.read_text())
        pairs = [(d["a"], d["b"], d["distance_m"]) for d in g["distances"]]
        out["markers"] = M.marker_mare(est, pairs)
    return out


def gt_frames(dive: Path, size: tuple[int, int], every: int = 1):
    """(rgb, depth, labels, T_world_cam, t) at the GT frames of a synthetic dive, rectified and
    resized to ``size`` like the runtime does (RGB anti-aliased, GT maps nearest)."""
    truth = load_truth(dive)
    cam = truth["camera"]
    adapter = FrameAdapter(cam, size)
    target = adapter.camera
    mx, my = cam.rectify_maps(target)
    cap = cv2.VideoCapture(str(Path(dive) / "dive.mp4"))
    k = 0
    gt_every = truth["scene"]["spec"]["gt_every"]
    n_gt = 0
    while True:
        ok = cap.grab()
        if not ok:
            break
        if k % gt_every == 0:
            if n_gt % every == 0:
                _, bgr = cap.retrieve()
                rgb = adapter(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                d = cv2.imread(str(Path(dive) / f"gt/depth/{k:06d}.tiff"), cv2.IMREAD_UNCHANGED)
                lab = cv2.imread(str(Path(dive) / f"gt/labels/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                d = cv2.remap(d, mx, my, cv2.INTER_NEAREST)
                lab = cv2.remap(lab, mx, my, cv2.INTER_NEAREST)
                yield rgb, d, lab, truth["poses"][k], truth["times"][k], target
            n_gt += 1
        k += 1
    cap.release()


def evaluate_segmentation(model: str, dives: list[Path], every: int = 3, device: str = "cpu",
                          flip: bool = False, zoom: float | None = None, int8: bool = True) -> dict:
    """Pixel accuracy, mean class accuracy, per-class accuracy and the confusion matrix of a
    segment model on GT frames, over the model's classes (truth pixels of other classes ignored);
    ``flip`` averages each frame with its mirror image, as the default preset does; ``zoom`` cuts
    tiles of 1/zoom of the frame (``segment.zoom``; None: the model's own patch, one tile); ``int8``:
    the model's int8 copy on the CPU where it ships one, as a map runs it (``segment.int8``)."""
    from .models import create_session, resolve

    info = resolve(model, "segment")
    sess = create_session(info, device, int8=int8)
    ids = info.classes.ids
    lut = np.full(256, 255, np.uint8)
    lut[ids] = np.arange(len(ids))
    lut[0] = 255
    conf = np.zeros((len(ids), len(ids)), np.int64)
    for seg, canvas, lab, target in gt_segmenter_frames(info, sess, dives, every, flip, zoom):
        s = seg(canvas, (target.width, target.height))
        conf += M.confusion(lut[lab], lut[s.labels], len(ids))
    scores = M.segmentation_scores(conf)
    names = [c.name for c in info.classes]
    return {"pixel_accuracy": scores.pixel_accuracy, "mean_class_accuracy": scores.mean_class_accuracy,
            "per_class": {n: (None if np.isnan(a) else float(a)) for n, a in zip(names, scores.per_class)},
            "pixels": {n: int(p) for n, p in zip(names, scores.pixels)}, "confusion": conf.tolist(), "classes": names}


def gt_segmenter_frames(info, sess, dives: list[Path], every: int = 3, flip: bool = False, zoom: float | None = None):
    """(segmenter, canvas, labels, target camera) at every ``every``-th GT frame of the dives, the
    canvas at the size the segmenter takes and the GT class ids (H, W) at the target camera's size:
    what evaluate_segmentation scores, for anything that scores the same frames the same way."""
    from .segment import Segmenter, zoom_patch

    seg = None
    for dive in dives:
        truth_cam = load_truth(dive)["camera"]
        for rgb_full, _, lab, _, _, target in gt_frames(dive, (truth_cam.width, truth_cam.height), every):
            tile = zoom_patch((target.width, target.height), zoom)
            if seg is None or seg.canvas_size != _canvas(info, target, tile):
                seg = Segmenter(info, sess, (target.width, target.height), tile, flip=flip)
            yield seg, cv2.resize(rgb_full, seg.canvas_size, interpolation=cv2.INTER_AREA), lab, target


def _canvas(info, target, patch=None):
    from .segment import Segmenter

    return Segmenter(info, None, (target.width, target.height), patch).canvas_size


def evaluate_depthpose(model: str, dives: list[Path], device: str = "cpu", refine: bool = False) -> dict:
    """Depth AbsRel/RMSE/δ1 (median-scaled per frame, as for relative depth) and the trajectory of
    the model's own chained poses (ATE % after Sim(3)) on GT frames."""
    from .depthpose import DepthPoseEstimator
    from .models import create_session, resolve

    info = resolve(model, "depthpose")
    sess = create_session(info, device)
    per_dive, absrel, rmse, delta = [], [], [], []
    for dive in dives:
        frames = list(gt_frames(dive, info.input_size))
        est = DepthPoseEstimator(info, sess, K=frames[0][5].K, refine=refine)
        gt_by_index = {i: f for i, f in enumerate(frames)}
        out = list(est.run((i, f[4], f[0], None) for i, f in enumerate(frames)))
        for df in out:
            e = M.depth_error(gt_by_index[df.index][1], df.depth, median_scale=True)
            absrel.append(e.absrel)
            rmse.append(e.rmse)
            delta.append(e.delta1)
        gt_poses = np.stack([gt_by_index[df.index][3] for df in out])
        traj = M.trajectory_error(gt_poses, np.stack([df.T_world_cam for df in out]))
        per_dive.append({"dive": Path(dive).name, "ate_percent": traj.ate_percent, "ate_m": traj.ate_rmse,
                         "path_m": traj.path_length, "scale": traj.scale})
    return {"absrel": float(np.mean(absrel)), "rmse_m": float(np.mean(rmse)), "delta1": float(np.mean(delta)),
            "ate_percent_mean": float(np.mean([d["ate_percent"] for d in per_dive])), "dives": per_dive}


def confusion_png(conf: np.ndarray, names: list[str], path: Path) -> None:
    """Row-normalised confusion matrix as a picture (the paper's Table 2 in colour)."""
    conf = np.asarray(conf, np.float64)
    keep = conf.sum(1) > 0
    conf, names = conf[keep][:, keep], [n for n, k in zip(names, keep) if k]
    norm = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    n = len(names)
    cell, left, top = 34, 230, 230
    img = np.full((top + n * cell + 10, left + n * cell + 10, 3), 255, np.uint8)
    for i in range(n):
        for j in range(n):
            v = norm[i, j]
            # white -> dark blue, so that a dark cell always means "much of this row"
            color = tuple(int(round(255 + v * (c - 255))) for c in (8, 48, 107))
            cv2.rectangle(img, (left + j * cell, top + i * cell), (left + (j + 1) * cell - 1, top + (i + 1) * cell - 1),
                          color, -1)
            cv2.putText(img, f"{100 * v:.0f}", (left + j * cell + 5, top + i * cell + 22), cv2.FONT_HERSHEY_SIMPLEX,
                        0.38, (255, 255, 255) if v > 0.5 else (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, names[i][:30], (5, top + i * cell + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    col = np.full((n * cell, left, 3), 255, np.uint8)  # one label per row, turned upright below
    for j in range(n):
        cv2.putText(col, names[j][:30], (5, j * cell + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    col = cv2.rotate(col, cv2.ROTATE_90_COUNTERCLOCKWISE)
    img[:left, left:left + n * cell] = col[:left, : n * cell]
    cv2.putText(img, "truth (rows) x prediction (columns), % of each row", (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
