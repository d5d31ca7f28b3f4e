"""Synthetic dives: determinism and self-consistent ground truth."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from numba import njit

from reeffield import classes as C
from reeffield.camera import Camera
from reeffield.io.trajectory import read_tum
from reeffield.synth import Dive, DiveSpec, write_dive
from reeffield.synth.path import PathParams
from reeffield.synth.world import ground
from reeffield.synth import render as render_module
from reeffield.synth.render import Optics, height_at

CLEAN = Optics(turbidity=0.0, noise=0.0, caustics=0.0, motion_blur=False)
CODEC = "h264"  # PyAV's own libx264: no system ffmpeg needed


def tiny_spec(**kw) -> DiveSpec:
    base = dict(seed=3, width=160, height=96, fps=10.0, duration_s=1.0, gt_every=1, codec=CODEC)
    base.update(kw)
    return DiveSpec(**base)


@pytest.fixture(scope="module")
def dive_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dive") / "d"
    write_dive(tiny_spec(), out)
    return out


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_layout_of_outputs(dive_dir):
    gt = dive_dir / "gt"
    for name in ["intrinsics.json", "trajectory.txt", "gravity.csv", "cover.csv", "markers.json"]:
        assert (gt / name).is_file(), name
    assert (dive_dir / "dive.mp4").stat().st_size > 0
    scene = json.loads((dive_dir / "scene.json").read_text())
    assert scene["seed"] == 3 and scene["reeffield_version"]
    assert scene["frames"] == 10
    assert len(list((gt / "depth").glob("*.tiff"))) == 10
    assert len(list((gt / "labels").glob("*.png"))) == 10
    cap = cv2.VideoCapture(str(dive_dir / "dive.mp4"))
    n = 0
    while cap.grab():
        n += 1
    assert n == 10
    assert not list(dive_dir.parent.glob(".*partial"))


def test_same_seed_same_files(dive_dir, tmp_path):
    again = tmp_path / "again"
    write_dive(tiny_spec(), again)
    assert _digest(again) == _digest(dive_dir)
    other = tmp_path / "other"
    write_dive(tiny_spec(seed=4), other)
    assert _digest(other)["gt/trajectory.txt"] != _digest(dive_dir)["gt/trajectory.txt"]


def test_frames_render_the_same_in_any_order():
    a, b = Dive(tiny_spec()), Dive(tiny_spec())
    for k in (0, 7, 3):
        a.render(k)
    rgb_a, depth_a, lab_a, _ = a.render(5)
    rgb_b, depth_b, lab_b, _ = b.render(5)
    assert np.array_equal(rgb_a, rgb_b) and np.array_equal(depth_a, depth_b) and np.array_equal(lab_a, lab_b)


@njit(cache=True)
def _depth_by_small_steps(rays, R, o, vis, step, lut, tx0, ty0, heights, T, cell):
    """Reference for the ray caster: z-depth of the first seabed crossing found by stepping each
    ray ``step`` metres at a time and bisecting the step where it went below the surface (0 = none).
    rays (H, W, 3) camera-frame with z = 1; R, o camera-to-world."""
    H, W = rays.shape[0], rays.shape[1]
    out = np.zeros((H, W))
    for v in range(H):
        for u in range(W):
            rx, ry = rays[v, u, 0], rays[v, u, 1]
            # R @ (rx, ry, 1) by hand: numba's @ needs scipy's BLAS
            d = (R[0, 0] * rx + R[0, 1] * ry + R[0, 2], R[1, 0] * rx + R[1, 1] * ry + R[1, 2],
                 R[2, 0] * rx + R[2, 1] * ry + R[2, 2])
            dt = step / math.sqrt(rx * rx + ry * ry + 1.0)
            t0 = 0.0
            for n in range(1, int(vis / step) + 1):
                t = n * dt
                if o[2] + t * d[2] <= height_at(o[0] + t * d[0], o[1] + t * d[1], lut, tx0, ty0, heights, T, cell):
                    for _ in range(40):
                        m = 0.5 * (t0 + t)
                        below = o[2] + m * d[2] <= height_at(o[0] + m * d[0], o[1] + m * d[1], lut, tx0, ty0, heights, T, cell)
                        t, t0 = (m, t0) if below else (t, m)
                    out[v, u] = t
                    break
                t0 = t
    return out


@pytest.mark.parametrize("pitch", [-25.0, -6.0])
def test_ray_caster_finds_the_first_surface_a_small_step_march_finds(pitch):
    """The mipmap walk and the per-block cone pre-pass skip space only where nothing is: their
    depth is the first crossing of a plain 3 mm-step march with the same heightfield."""
    dive = Dive(tiny_spec(width=640, height=384, fish_per_10m=0.0, optics=CLEAN,
                          path=PathParams(pitch_deg=pitch, altitude_m=1.5)))
    every = np.s_[1::4, 2::4]  # a sparse grid of pixels: the reference is slow, the blocks are not
    for k in (0, 7):
        _, depth, _, T = dive.render(k)
        depth = depth[every]
        lut, tx0, ty0 = dive._last_view[1]
        p = dive.pool
        ref = _depth_by_small_steps(dive.rays[every].astype(np.float64), T[:3, :3].copy(), T[:3, 3].copy(),
                                    dive.spec.optics.visibility_m, 0.003, lut, tx0, ty0, p.heights,
                                    dive.scene.tile_nodes, dive.scene.cell_m)
        assert (ref > 0).mean() > 0.3
        # farther than the reference (or open water where it found the seabed) = a surface skipped
        skipped = (ref > 0) & ((depth == 0) | (depth > ref + 1e-3))
        assert skipped.sum() == 0
        # nearer: a thin crest the 3 mm steps stepped over, or the reference's own misses at grazing rays
        assert np.mean(np.abs(depth - ref) <= 1e-3) > 0.99


@njit(cache=True)
def _inline_exp_sin(xs):
    out = np.empty((2, xs.shape[0]))
    for i in range(xs.shape[0]):
        out[0, i] = render_module._exp(xs[i])
        out[1, i] = render_module._sin(xs[i])
    return out


def test_the_kernels_exp_and_sin_agree_with_libm():
    xs = np.linspace(-60.0, 40.0, 200_001)
    got = _inline_exp_sin(xs)
    assert np.max(np.abs(got[0] / np.exp(xs) - 1.0)) < 1e-10
    xs = np.linspace(-3000.0, 3000.0, 200_001)
    assert np.max(np.abs(_inline_exp_sin(xs)[1] - np.sin(xs))) < 1e-7


@pytest.mark.parametrize("lens", ["hero10", "pinhole"])
def test_reprojection_with_gt_depth_and_poses(lens):
    """Frame k, lifted with its GT depth and moved with the GT poses, lands where frame k+1 sees
    the same surface: same depth (geometry) and same colour (photometry), where unoccluded."""
    dive = Dive(tiny_spec(width=320, height=192, fish_per_10m=0.0, lens=lens, optics=CLEAN))
    cam = dive.camera
    rays = cam.pixel_rays().astype(np.float64)
    rgb0, d0, l0, T0 = dive.render(4)
    rgb1, d1, l1, T1 = dive.render(5)
    valid = (d0 > 0) & (l0 != C.BACKGROUND) & (d0 < 6.0)
    p0 = rays[valid] * d0[valid, None]
    world = p0 @ T0[:3, :3].T + T0[:3, 3]
    p1 = (world - T1[:3, 3]) @ T1[:3, :3]
    uv = cam.project(p1)
    u = np.round(uv[:, 0]).astype(int)
    v = np.round(uv[:, 1]).astype(int)
    inside = (u >= 1) & (u < cam.width - 1) & (v >= 1) & (v < cam.height - 1) & (p1[:, 2] > 0)
    u, v, z, src_rgb = u[inside], v[inside], p1[inside, 2], rgb0[valid][inside].astype(float)
    dz = np.abs(d1[v, u] - z)
    visible = dz < 0.02 * z + 0.02  # the rest is occluded in frame k+1 (or at a depth edge)
    assert visible.mean() > 0.9
    # geometry: rounding to the nearest pixel moves the sample by < 0.71 px
    assert np.median(dz[visible] / z[visible]) < 0.005
    # photometry: same surface point, same colour (Lambertian, clean water)
    err = np.abs(rgb1[v, u].astype(float) - src_rgb)[visible].mean(axis=1)
    assert np.median(err) < 6.0
    assert np.mean(err < 20) > 0.9
    # labels agree too
    assert np.mean(l1[v, u][visible] == l0[valid][inside][visible]) > 0.95


def test_gt_files_match_the_renderer(dive_dir):
    dive = Dive(tiny_spec())
    rgb, depth, labels, T = dive.render(6)
    gt_depth = cv2.imread(str(dive_dir / "gt/depth/000006.tiff"), cv2.IMREAD_UNCHANGED)
    gt_labels = cv2.imread(str(dive_dir / "gt/labels/000006.png"), cv2.IMREAD_UNCHANGED)
    assert gt_depth.dtype == np.float32 and np.array_equal(gt_depth, depth)
    assert np.array_equal(gt_labels, labels)
    times, poses = read_tum(dive_dir / "gt/trajectory.txt")
    assert np.allclose(times, np.arange(10) / 10.0)
    assert np.allclose(poses[6], T, atol=1e-5)
    cam = Camera.from_dict(json.loads((dive_dir / "gt/intrinsics.json").read_text()))
    assert cam == dive.camera


def test_gravity_matches_poses(dive_dir):
    _, poses = read_tum(dive_dir / "gt/trajectory.txt")
    with open(dive_dir / "gt/gravity.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(poses)
    for row, T in zip(rows, poses):
        g_cam = np.array([float(row["gx"]), float(row["gy"]), float(row["gz"])])
        assert abs(np.linalg.norm(g_cam) - 1) < 1e-6
        assert np.allclose(T[:3, :3] @ g_cam, [0, 0, -1], atol=1e-5)


def test_cover_sums_to_100_and_names_cover_classes(dive_dir):
    with open(dive_dir / "gt/cover.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and abs(sum(float(r["percent"]) for r in rows) - 100) < 0.01
    for r in rows:
        c = C.CORALSCAPES.by_id(int(r["id"]))
        assert c.in_cover and c.name == r["name"] and (c.group or "") == r["group"]
        assert abs(float(r["area_m2"]) - int(r["cells"]) * 0.02 ** 2) < 1e-3


@pytest.mark.parametrize("altitude, pitch", [(1.3, -40.0), (2.0, -25.0), (3.5, -12.0)])
def test_the_corridor_starts_where_the_first_frame_holds_its_whole_width(altitude, pitch):
    """The truth's corridor is what the video films: its two near corners are in the first frame
    (a diver low over the reef sees a footprint narrower than the corridor at the bottom edge), and
    a little nearer than its start a corner is not. The tape still starts at the bottom edge's line."""
    dive = Dive(tiny_spec(duration_s=6.0, path=PathParams(altitude_m=altitude, pitch_deg=pitch)))
    c = dive.corridor
    rect = dive.camera.rectified()
    T = dive.path.pose(0.0)

    def in_first_frame(x):
        corners = np.array([[x, c["y0"], 0.0], [x, c["y1"], 0.0]])
        corners[:, 2] = [ground(x, y, dive.scene.seed, dive.scene.as_array())[0] for y in (c["y0"], c["y1"])]
        pc = (corners - T[:3, 3]) @ T[:3, :3]
        uv = rect.project(pc)
        return (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= rect.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= rect.height - 1)

    assert in_first_frame(c["x0"]).all()
    strip_x0 = dive.layout.tape_x[0]
    assert c["x0"] >= strip_x0 and c["x1"] == dive.layout.tape_x[1]
    if c["x0"] > strip_x0 + 0.01:
        assert not in_first_frame(c["x0"] - 0.02).all()


def test_cover_of_a_longer_dive_has_the_major_classes():
    dive = Dive(DiveSpec(seed=1, width=64, height=48, duration_s=30.0))
    counts = dive.cover_counts()
    total = sum(n for i, n in counts.items() if C.CORALSCAPES.by_id(i).in_cover)
    share = {i: n / total for i, n in counts.items()}
    coral = sum(share.get(i, 0) for i in (C.MASSIVE_ALIVE, C.BRANCHING_ALIVE, C.TABLE_ALIVE, C.MASSIVE_BLEACHED,
                                          C.BRANCHING_BLEACHED, C.MASSIVE_DEAD, C.BRANCHING_DEAD, C.TABLE_DEAD))
    assert 0.05 < coral < 0.7
    assert counts.get(C.TRANSECT_LINE, 0) > 0  # the tape runs through the corridor


def test_markers_truth_is_consistent(dive_dir):
    m = json.loads((dive_dir / "gt/markers.json").read_text())
    pos = {mk["id"]: np.array(mk["center"]) for mk in m["markers"]}
    assert 3 <= len(pos) <= 10
    for mk in m["markers"]:
        corners = np.array(mk["corners"])
        sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
        assert np.allclose(sides, m["side_m"], atol=1e-9)
        assert np.allclose(corners.mean(axis=0), mk["center"])
    for d in m["distances"]:
        assert abs(np.linalg.norm(pos[d["a"]] - pos[d["b"]]) - d["distance_m"]) < 1e-9


def test_default_dive_markers_like_the_paper():
    markers = Dive(DiveSpec(width=64, height=48)).markers_truth()
    dist = [d["distance_m"] for d in markers["distances"]]
    assert len(markers["markers"]) == 10 and len(dist) == 12
    assert min(dist) >= 0.7 and max(dist) <= 3.7


def test_rendered_markers_are_detected_where_the_truth_says():
    """OpenCV finds the ArUco markers in a frame, unmirrored, at the projected GT corners."""
    spec = tiny_spec(width=960, height=540, lens="pinhole", optics=CLEAN, fish_per_10m=0.0, duration_s=6.0,
                     path=PathParams(pitch_deg=-50.0, altitude_m=1.5))
    dive = Dive(spec)
    truth = {m["id"]: np.array(m["corners"]) for m in dive.markers_truth()["markers"]}
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    found = {}
    for k in range(0, 60, 12):
        rgb, _, _, T = dive.render(k)
        corners, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        for c, i in zip(corners, [] if ids is None else ids.ravel()):
            assert int(i) in truth, f"detected id {i} that was never laid"
            p = (truth[int(i)] - T[:3, 3]) @ T[:3, :3]
            found[(k, int(i))] = np.abs(dive.camera.project(p) - c[0]).max()
    assert found, "no marker detected"
    assert max(found.values()) < 1.5


def test_marker_plates_show_their_modules_where_the_layout_puts_them():
    """Every pixel well inside a module of a plate has that module's colour, for plates close enough
    to share cells of the kernel's marker grid (a reference in numpy from GT depth and pose)."""

    class CloseMarkers(Dive):
        def _layout(self):
            return replace(super()._layout(), markers=np.array([[1, 1.6, 0.0, 0.3], [2, 1.85, 0.06, 1.0],
                                                                [3, 2.3, -0.25, 0.0]]))

    dive = CloseMarkers(tiny_spec(width=320, height=180, lens="pinhole", optics=CLEAN, fish_per_10m=0.0,
                                  path=PathParams(pitch_deg=-50.0, altitude_m=1.5)))
    rgb, depth, _, T = dive.render(0)
    gray = rgb.reshape(-1, 3).mean(axis=1)
    p = (dive.rays * depth[..., None]).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    module = dive.layout.marker_side_m / 6.0  # a plate is 8 modules: the 6x6 marker and a white border
    for k, (_, mx, my, yaw) in enumerate(dive.layout.marker_array()):
        dx, dy = p[:, 0] - mx, p[:, 1] - my
        u = dx * np.cos(yaw) + dy * np.sin(yaw)
        v = -dx * np.sin(yaw) + dy * np.cos(yaw)
        fu, fv = (u + 4 * module) / module, (4 * module - v) / module  # 0..8 across the plate
        away = lambda f: (f > 0) & (f < 8) & (np.minimum(f % 1, 1 - f % 1) > 0.2)  # noqa: E731
        clear = (depth.ravel() > 0) & away(fu) & away(fv)
        col, row = np.floor(fu).astype(int) - 1, np.floor(fv).astype(int) - 1
        inner = clear & (col >= 0) & (col < 6) & (row >= 0) & (row < 6)
        black = np.zeros(len(p), bool)
        black[inner] = dive.marker_bits[k][row[inner], col[inner]] == 0
        white = clear & ~black
        assert black.sum() > 20 and white.sum() > 20, f"marker {k} is not in view"
        assert gray[black].max() < 120 and gray[white].min() > 200, f"marker {k}"


def test_pool_memory_is_bounded_over_a_long_dive():
    dive = Dive(DiveSpec(width=48, height=32, fps=1.0, duration_s=1800.0, markers=0))
    assert dive.path.x(1800.0) > 400
    for k in (0, 600, 1200, 1799):
        _, depth, _, _ = dive.render(k)
        assert (depth > 0).mean() > 0.5
    assert len(dive.pool._slots) <= dive.pool.capacity
    assert dive.pool.heights.shape[0] == dive.pool.capacity


@pytest.mark.parametrize("kw, message", [
    (dict(length_m=-5.0), "length must be positive"),
    (dict(duration_s=0.0), "duration must be positive"),
    (dict(width=161), "odd side"),
    (dict(lens="fisheye"), "unknown lens"),
    (dict(path=PathParams(pitch_deg=45.0)), "pitch"),
])
def test_bad_options_are_one_clear_error(kw, message):
    from reeffield.errors import InputError

    with pytest.raises(InputError, match=message):
        Dive(tiny_spec(**kw))


def test_length_sets_the_duration():
    dive = Dive(tiny_spec(length_m=3.0))
    assert abs(dive.path.x(dive.duration_s) - 3.0) < 1e-3
