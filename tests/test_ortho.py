"""Levelling, scale, ortho grid and cover through the full path, on a synthetic dive's ground truth:
GT depth, GT poses and GT labels go through the same fusion, levelling, scaling and ortho code as
`reeffield map`; only the networks are replaced by the truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from reeffield import classes as C
from reeffield.camera import Camera
from reeffield.config import FusionConfig, OrthoConfig
from reeffield.errors import InputError
from reeffield.evaluate import gt_frames, load_truth, seen_truth
from reeffield.gravity import from_gravity, from_plane, heading, rotation_between, view_elevation_deg
from reeffield.io.cover_csv import read_cover
from reeffield.cover import cover, group_cover
from reeffield.ortho import enclosed_holes, ortho_grid, ortho_grid_chunked, tie_rank
from reeffield.fusion import Fuser
from reeffield.scale import MarkerDetector, MarkerObservations, scale_from_markers, scale_from_transect
from reeffield.synth import DiveSpec, write_dive
from reeffield.synth.path import PathParams
from reeffield.telemetry import read_telemetry
from reeffield.tsdf import Points

CODEC = "h264"  # PyAV's own libx264: no system ffmpeg needed
UNKNOWN_SCALE = 0.37  # what a network's "model units" might be worth in metres


@pytest.fixture(scope="module")
def dive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ortho") / "d"
    spec = DiveSpec(seed=11, width=480, height=272, duration_s=16.0, gt_every=3, lens="pinhole", fish_per_10m=0.0,
                    codec=CODEC, path=PathParams(pitch_deg=-35.0, altitude_m=2.0))
    write_dive(spec, out)
    return out


def _fuse(dive: Path, relative_scale: float | None):
    """GT frames through the Fuser. relative_scale: express poses relative to the first camera and
    shrink everything by that factor (as a network in model units would), or None for the truth."""
    frames = list(gt_frames(dive, (320, 192)))
    T0_inv = np.linalg.inv(frames[0][3])
    parts = []
    fuser = Fuser(FusionConfig(voxel=0.02 * (relative_scale or 1.0)), parts.append)
    in_cloud = C.CORALSCAPES.lut("in_point_cloud")
    poses, times = [], []
    for rgb, depth, labels, T, t, cam in frames:
        if relative_scale is not None:
            T = T0_inv @ T
            T[:3, 3] *= relative_scale
            depth = depth * relative_scale
        valid = (depth > 0) & in_cloud[labels]
        fuser.add(depth, rgb, labels, np.ones_like(depth), np.zeros_like(depth), cam.K, T, valid)
        poses.append(T)
        times.append(t)
    fuser.close()
    return Points.concat(parts), np.stack(poses), np.array(times), frames


@pytest.fixture(scope="module")
def gt_cloud(dive):
    return _fuse(dive, None)[0]


def _corridor_grid(dive: Path, pts: Points, top_fraction: float):
    c = json.loads((dive / "scene.json").read_text())["corridor"]
    return ortho_grid(pts.xyz, pts.rgb, pts.label, 0.05, top_fraction, bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))


def _max_apart(a: dict, b: dict) -> tuple[float, str]:
    gap, cid = max((abs(a.get(k, 0) - b.get(k, 0)), k) for k in set(a) | set(b))
    return gap, C.CORALSCAPES.by_id(cid).name


# the paper's vote, the old default, the default: measured 1.20, 0.39 and 0.63 pp. The highest 30%
# of a cell's points favour raised classes where a cell straddles a colony's edge (table acropora
# +0.57, the algae-covered substrate around it -1.20), which is why the default votes with all points
@pytest.mark.parametrize("top_fraction", [pytest.param(0.3, marks=pytest.mark.xfail(
    strict=True, reason="1.20 pp: the top 30% favour colony tops over the substrate at their edges")), 0.7, 1.0])
def test_cover_from_ground_truth_matches_within_1pp(dive, gt_cloud, top_fraction):
    grid = _corridor_grid(dive, gt_cloud, top_fraction)
    assert grid.occupied.mean() > 0.9  # the corridor was seen
    # enclosed holes: the lee of colonies a forward-looking camera never sees; reported, and few
    assert enclosed_holes(grid.occupied).sum() < 0.05 * grid.occupied.size
    est = {r.id: r.percent for r in cover(grid, C.CORALSCAPES)}
    truth = {r.id: r.percent for r in read_cover(dive / "gt/cover.csv")[0]}
    assert set(truth) >= {cid for cid, p in est.items() if p > 0.5}
    groups = group_cover(cover(grid, C.CORALSCAPES))
    assert abs(sum(groups.values()) - 100) < 1e-6
    assert _max_apart(est, truth)[0] < 1.0, _max_apart(est, truth)


def test_cover_from_ground_truth_is_what_the_video_saw_by_the_cell_vote(dive, gt_cloud):
    """Where the GT path's cover differs from gt/cover.csv: coverage (seabed never filmed), the 5 cm
    majority vote's own error (a perfect cloud's), and what fusion and the points' vote add."""
    grid = _corridor_grid(dive, gt_cloud, OrthoConfig.top_fraction)
    est = {r.id: r.percent for r in cover(grid, C.CORALSCAPES)}
    truth = {r.id: r.percent for r in read_cover(dive / "gt/cover.csv")[0]}
    seen, vote = seen_truth(grid, load_truth(dive))
    assert _max_apart(seen, truth)[0] < 0.5  # the corridor starts where the first frame holds its width
    assert _max_apart(vote, truth)[0] < 0.7  # measured 0.50: thin patches lost to 5 cm cells
    assert _max_apart(est, vote)[0] < 0.5  # measured 0.32: the code reproduces a perfect cloud's vote



def test_the_perfect_vote_is_the_grids_vote_of_the_true_nodes(dive):
    """seen_truth's "vote" (a perfect cloud's 5 cm vote) breaks ties as the ortho grid does: a cloud
    of exactly the true corridor nodes, gridded by ortho_grid, gives the same cover to the last cell."""
    from reeffield.synth import Dive
    from reeffield.synth.dive import spec_from_record

    truth = load_truth(dive)
    c = truth["scene"]["corridor"]
    x, y, cls = Dive(spec_from_record(truth["scene"])).corridor_nodes()
    xyz = np.c_[x, y, np.zeros_like(x)]
    grid = ortho_grid(xyz, np.zeros((len(x), 3), np.uint8), cls.astype(np.uint8), 0.05, 1.0,
                      bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
    _, vote = seen_truth(grid, truth)
    est = {r.id: r.percent for r in cover(grid, C.CORALSCAPES)}
    assert set(est) == set(vote)
    assert all(abs(est[k] - vote[k]) < 1e-9 for k in est)


def test_the_truth_split_refuses_a_dive_drawn_with_another_corridor(dive, gt_cloud):
    truth = load_truth(dive)
    grid = _corridor_grid(dive, gt_cloud, 1.0)
    moved = {**truth, "scene": {**truth["scene"], "corridor": {**truth["scene"]["corridor"], "x0": truth["scene"]["corridor"]["x0"] - 0.3}}}
    with pytest.raises(InputError, match="another corridor"):
        seen_truth(grid, moved)


def test_gravity_from_grav_within_2_degrees(dive):
    _, poses, times, frames = _fuse(dive, UNKNOWN_SCALE)
    tel = read_telemetry([dive / "dive.mp4"])
    level = from_gravity(poses, tel.gravity_at(times), times)
    # the true up, seen from the first camera (the relative world frame)
    up_true = np.linalg.inv(frames[0][3])[:3, :3] @ np.array([0.0, 0.0, 1.0])
    up_est = level.R.T @ np.array([0.0, 0.0, 1.0])
    angle = np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1)))
    assert angle < 2.0
    assert level.spread_deg < 1.0  # true poses: per-frame gravity agrees


def test_view_elevation_is_the_dives_pitch(dive):
    """Levelled by GRAV, the optical axes point as far below the horizon as the path was filmed
    (pitch -35 degrees, +-3 degrees of wobble): what the oblique-view warning of a map reads."""
    _, poses, times, _ = _fuse(dive, UNKNOWN_SCALE)
    level = from_gravity(poses, read_telemetry([dive / "dive.mp4"]).gravity_at(times), times)
    elevation = view_elevation_deg(poses, level.R)
    assert abs(np.median(elevation) + 35.0) < 2.0
    assert np.all(np.abs(elevation + 35.0) < 6.0)
    # straight down and level, by construction
    down = np.eye(4)[None].repeat(2, 0)
    down[1, :3, :3] = rotation_between(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert np.allclose(view_elevation_deg(down, np.diag([1.0, -1.0, -1.0])), [-90.0, 0.0], atol=1e-9)


def test_dominant_plane_levelling_is_close(dive):
    pts, poses, _, frames = _fuse(dive, UNKNOWN_SCALE)
    level = from_plane(pts.xyz.astype(np.float64), poses[:, :3, 3])
    up_true = np.linalg.inv(frames[0][3])[:3, :3] @ np.array([0.0, 0.0, 1.0])
    angle = np.degrees(np.arccos(np.clip(up_true @ (level.R.T @ np.array([0, 0, 1.0])), -1, 1)))
    assert angle < 6.0  # a reef is not a plane: looser than GRAV


def test_transect_and_marker_scale_within_2_percent(dive):
    pts, poses, _, frames = _fuse(dive, UNKNOWN_SCALE)
    scene = json.loads((dive / "scene.json").read_text())
    s = scale_from_transect(pts.xyz[pts.label == C.TRANSECT_LINE].astype(np.float64),
                            scene["layout"]["transect_length_m"])
    assert abs(s * UNKNOWN_SCALE - 1) < 0.02
    # markers: detected in the full frames, lifted with the (scaled) GT depth
    cam = Camera.from_dict(json.loads((dive / "gt/intrinsics.json").read_text()))
    model_cam = frames[0][5]
    det = MarkerDetector(cam, model_cam)
    obs = MarkerObservations()
    import cv2

    cap = cv2.VideoCapture(str(dive / "dive.mp4"))
    k = 0
    T0_inv = np.linalg.inv(frames[0][3])
    while cap.grab():
        if k % 3 == 0:
            _, bgr = cap.retrieve()
            i = k // 3
            _, depth, _, T, _, _ = frames[i]
            Tr = T0_inv @ T
            Tr[:3, 3] *= UNKNOWN_SCALE
            det(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth * UNKNOWN_SCALE, Tr, obs)
        k += 1
    assert len(obs) >= 10
    sm = scale_from_markers(obs, scene["spec"]["marker_side_m"])
    assert abs(sm * UNKNOWN_SCALE - 1) < 0.02


@pytest.mark.parametrize("side_px", [60, 200])
def test_markers_in_a_4k_frame_are_found_at_1080p_and_refined_at_4k(side_px):
    """The search runs on a frame scaled to DETECT_SIDE; the corners come back in full-frame pixels
    with the full frame's precision (a marker's corners are known to the pixel here)."""
    import cv2

    from reeffield import scale

    frame = np.full((2160, 3840), 200, np.uint8)
    truth = {}
    for k, (x0, y0) in enumerate([(700, 500), (2600, 1400)]):
        img = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), k, side_px)
        pad = side_px // 4
        frame[y0 - pad:y0 + side_px + pad, x0 - pad:x0 + side_px + pad] = 255  # a white border
        frame[y0:y0 + side_px, x0:x0 + side_px] = img
        # the marker's outer corners sit on pixel edges: top-left, top-right, bottom-right, bottom-left
        e = side_px - 0.5
        truth[k] = np.array([[x0 - 0.5, y0 - 0.5], [x0 + e, y0 - 0.5], [x0 + e, y0 + e], [x0 - 0.5, y0 + e]])
    frame = cv2.GaussianBlur(frame, (0, 0), 1.2)  # a lens's blur, so corners are not pixel-sharp steps
    det = MarkerDetector(Camera(3840, 2160, 3000, 3000, 1919.5, 1079.5), Camera(320, 192, 250, 250, 159.5, 95.5))
    assert max(frame.shape) > scale.DETECT_SIDE
    assert det.detect(np.full_like(frame, 200)) == ([], None)  # most frames hold no marker
    corners, ids = det.detect(frame)
    assert ids is not None and sorted(ids.ravel()) == [0, 1]
    for c, i in zip(corners, ids.ravel()):
        # 0.18 px here; the 1080p corners alone, scaled up, are up to 0.5 px off
        assert np.abs(c.reshape(4, 2) - truth[int(i)]).max() < 0.3, (i, c)


def test_heading_lays_the_path_along_x():
    c = np.stack([np.linspace(0, 5, 20), np.linspace(0, 5, 20), np.zeros(20)], 1)
    R = heading(np.eye(3), c)
    d = (c[-1] - c[0]) @ R.T
    assert d[0] > 7 and abs(d[1]) < 1e-9


def test_rotation_between_opposite_vectors():
    R = rotation_between(np.array([0, 0, -1.0]), np.array([0, 0, 1.0]))
    assert np.allclose(R @ [0, 0, -1.0], [0, 0, 1]) and abs(np.linalg.det(R) - 1) < 1e-9


def test_triangulated_marker_centre_is_exact_and_ignores_an_outlier_ray():
    from reeffield.scale import triangulate

    target = np.array([1.0, -0.5, 0.2])
    rays = []
    for x in np.linspace(-1, 1, 7):
        c = np.array([x, 0.3 * x, 2.5])
        d = target - c
        rays.append((c, d / np.linalg.norm(d)))
    assert np.allclose(triangulate(rays), target, atol=1e-9)
    bad = (np.array([0.0, 0.0, 2.5]), np.array([0.6, 0.0, -0.8]))
    assert np.linalg.norm(triangulate(rays + [bad]) - target) < 1e-6
    # all rays from one place: depth along them is unknown
    assert triangulate([(np.zeros(3), r[1]) for r in rays[:1]] * 4) is None


def test_marker_centres_prefer_triangulation_over_depth():
    obs = MarkerObservations()
    corners = np.array([[0, 0, 0], [0.15, 0, 0], [0.15, 0.15, 0], [0, 0.15, 0.0]])
    for x in np.linspace(-1, 1, 5):
        c = np.array([x, 0.0, 2.0])
        d = corners - c
        # depth-lifted corners 10% too far along the ray (a biased depth map)
        obs.add(7, c + 1.1 * d, centre=c, directions=d)
    assert np.allclose(obs.centres()[7], corners.mean(0), atol=1e-9)
    only_depth = MarkerObservations()
    only_depth.add(3, corners + 1.0)
    assert np.allclose(only_depth.centres()[3], corners.mean(0) + 1.0)


def _exact_top_fraction(xyz, label, cell, top_fraction=0.3):
    """Reference: sort every cell's points by height, take the top ceil(f * n), vote."""
    x0, y0 = np.floor(xyz[:, :2].min(axis=0) / cell) * cell
    ij = np.floor((xyz[:, :2] - (x0, y0)) / cell).astype(np.int64)
    cells = {}
    for k, key in enumerate(map(tuple, ij)):
        cells.setdefault(key, []).append(k)
    out = {}
    for (i, j), idx in cells.items():
        idx = np.array(idx)
        top = idx[np.argsort(-xyz[idx, 2])][: max(1, int(np.ceil(top_fraction * len(idx))))]
        ids, n = np.unique(label[top], return_counts=True)
        tied = ids[n == n.max()]  # a tie: the tied class of highest rank in this world cell
        ci, cj = int(round(x0 / cell)) + i, int(round(y0 / cell)) + j  # (i, j): x and y cell
        best = max(tied, key=lambda cid: tie_rank(ci, cj, int(cid)))
        out[(j, i)] = (best, xyz[top, 2].mean(), len(idx))
    return out


@pytest.mark.parametrize("top_fraction", [0.3, 1.0])  # the histogram threshold, and every point voting
def test_chunked_grid_matches_exact_top_fraction(top_fraction):
    rng = np.random.default_rng(3)
    n = 20_000
    xyz = np.c_[rng.uniform(0, 1.0, n), rng.uniform(0, 0.5, n), rng.normal(0, 0.1, n)]
    # the upper points are class 7, the lower ones 3: the top 30% vote 7 nearly everywhere
    label = np.where(xyz[:, 2] > 0.0, 7, 3).astype(np.uint8)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    parts = np.array_split(np.arange(n), 7)
    grid = ortho_grid_chunked(lambda: ((xyz[p], rgb[p], label[p]) for p in parts), 0.05, top_fraction)
    ref = _exact_top_fraction(xyz, label, 0.05, top_fraction)
    assert grid.occupied.sum() == len(ref)
    for (r, c), (lab, h, cnt) in ref.items():
        assert grid.count[r, c] == cnt
        assert grid.label[r, c] == lab
        assert abs(grid.height[r, c] - h) < 1e-4  # float32 storage
    # one chunk or seven: the same grid
    whole = ortho_grid(xyz, rgb, label, 0.05, top_fraction)
    assert np.array_equal(whole.label, grid.label) and np.allclose(whole.height, grid.height, equal_nan=True)


def test_a_tied_vote_favours_no_class():
    """A 5 cm cell holds 4-9 points of a fused cloud, so ties are common; given to the lower class
    id, they moved 0.5-1.5 points of cover to the low ids on the synthetic dives."""
    cell, nx, ny = 0.05, 60, 40
    jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
    centre = np.c_[(jj.ravel() + 0.5) * cell, (ii.ravel() + 0.5) * cell, np.zeros(nx * ny)]
    xyz = np.concatenate([centre, centre + (0.01, 0.01, 0.0), centre - (0.01, 0.01, 0.0)])
    for classes in ((3, 9), (3, 9, 20)):  # every cell: one point of each class
        label = np.repeat(np.array(classes, np.uint8), nx * ny)[: len(classes) * nx * ny]
        pts = xyz[: len(label)]
        grid = ortho_grid(pts, np.zeros((len(pts), 3), np.uint8), label, cell, 1.0, bounds=(0, 0, nx * cell, ny * cell))
        share = np.array([np.mean(grid.label == c) for c in classes])
        # within 4 points of 1/k (2400 fair coins stray that far once in 10^4; the ranks are fixed)
        assert np.all(np.abs(share - 1 / len(classes)) < 0.04), share
        # a crop by whole cells breaks each tie the same way (the rank follows the world's cells)
        crop = ortho_grid(pts, np.zeros((len(pts), 3), np.uint8), label, cell, 1.0,
                          bounds=(10 * cell, 5 * cell, nx * cell, ny * cell))
        assert np.array_equal(crop.label, grid.label[5:, 10:])
    # one more vote is a majority, whatever the ranks
    label = np.repeat(np.array([20, 3, 3], np.uint8), nx * ny)
    grid = ortho_grid(xyz, np.zeros((len(xyz), 3), np.uint8), label, cell, 1.0, bounds=(0, 0, nx * cell, ny * cell))
    assert np.all(grid.label == 3)


def test_chunked_grid_of_a_flat_cell_and_bounds():
    # every point at the same height: all of them tie, exactly the quota votes
    xyz = np.array([[0.01, 0.01, 1.0]] * 10 + [[0.5, 0.5, 2.0]])
    label = np.array([4] * 3 + [9] * 7 + [4], np.uint8)
    rgb = np.zeros((11, 3), np.uint8)
    g = ortho_grid(xyz, rgb, label, 0.1, top_fraction=1.0, bounds=(0.0, 0.0, 0.2, 0.2))
    assert g.shape == (2, 2) and g.count.sum() == 10  # the far point is outside the bounds
    assert g.label[0, 0] == 9 and g.height[0, 0] == 1.0
    from reeffield.errors import InputError

    with pytest.raises(InputError, match="no points"):  # a user's cloud can be empty: one error line
        ortho_grid_chunked(lambda: [], 0.1)


def test_bounds_that_end_inside_a_cell_leave_out_the_points_beyond():
    # a corridor 0.23 x 0.17 m on 0.1 m cells: its last column holds 3 cm of corridor and 7 cm
    # beyond, its last row 7 cm and 3 cm beyond
    xyz = np.array([[0.05, 0.05, 0.0], [0.21, 0.05, 0.0], [0.22, 0.05, 0.0], [0.25, 0.05, 0.0], [0.28, 0.05, 0.0],
                    [0.05, 0.15, 0.0], [0.05, 0.18, 0.0]])
    label = np.array([4, 4, 9, 9, 9, 4, 9], np.uint8)
    g = ortho_grid(xyz, np.zeros((len(xyz), 3), np.uint8), label, 0.1, top_fraction=1.0, bounds=(0.0, 0.0, 0.23, 0.17))
    assert g.shape == (2, 3)
    # the last column is voted by its two points before x = 0.23 alone (one each: a tie either
    # way, so the count says it), the last row's first cell by its point before y = 0.17
    assert g.count[0, 2] == 2 and g.count[1, 0] == 1 and g.count.sum() == 4
    assert g.label[1, 0] == 4


def test_paper_preset_votes_with_the_papers_highest_30_percent():
    from reeffield.config import MapConfig, preset

    assert preset("paper").ortho.top_fraction == 0.3
    assert MapConfig().ortho.top_fraction == preset("balanced").ortho.top_fraction == 1.0
