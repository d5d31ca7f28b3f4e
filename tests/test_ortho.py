"""Levelling, scale, ortho grid and cover through the full path, on a synthetic dive's ground truth:
GT depth, GT poses and GT labels go through the same fusion, levelling, scaling and ortho code as
`reeffield map`; only the networks are replaced by the truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from reeffield import classes as C
from reeffield.camera import Camera
from reeffield.config import FusionConfig
from reeffield.evaluate import gt_frames
from reeffield.gravity import from_gravity, from_plane, heading, rotation_between
from reeffield.io.cover_csv import read_cover
from reeffield.ortho import cover, enclosed_holes, group_cover, ortho_grid
from reeffield.pipeline import Fuser
from reeffield.scale import MarkerDetector, MarkerObservations, scale_from_markers, scale_from_transect
from reeffield.synth import DiveSpec, write_dive
from reeffield.synth.path import PathParams
from reeffield.telemetry import read_telemetry
from reeffield.tsdf import Points

CODEC = "h264" if shutil.which("ffmpeg") else "mp4v"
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


def test_cover_from_ground_truth_matches_within_1pp(dive):
    pts, _, _, _ = _fuse(dive, None)
    scene = json.loads((dive / "scene.json").read_text())
    c = scene["corridor"]
    inside = (pts.xyz[:, 0] >= c["x0"]) & (pts.xyz[:, 0] < c["x1"]) & (pts.xyz[:, 1] >= c["y0"]) & (pts.xyz[:, 1] < c["y1"])
    grid = ortho_grid(pts.xyz[inside], pts.rgb[inside], pts.label[inside], 0.05, bounds=(c["x0"], c["y0"], c["x1"], c["y1"]))
    assert grid.occupied.mean() > 0.9  # the corridor was seen (its first centimetres only once)
    # enclosed holes: the lee of colonies a forward-looking camera never sees; reported, and few
    assert enclosed_holes(grid.occupied).sum() < 0.05 * grid.occupied.size
    est = {r.id: r.percent for r in cover(grid, C.CORALSCAPES)}
    truth = {r.id: r.percent for r in read_cover(dive / "gt/cover.csv")[0]}
    assert set(truth) >= {cid for cid, p in est.items() if p > 0.5}
    for cid in set(est) | set(truth):
        assert abs(est.get(cid, 0) - truth.get(cid, 0)) < 1.0, (C.CORALSCAPES.by_id(cid).name, est.get(cid), truth.get(cid))
    groups = group_cover(cover(grid, C.CORALSCAPES))
    assert abs(sum(groups.values()) - 100) < 1e-6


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
