"""Metrics on cases with known answers."""

from __future__ import annotations

import numpy as np

from reeffield import metrics as M


def _traj(n=50, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0, 10, n)
    T[:, 1, 3] = 0.3 * np.sin(np.linspace(0, 3, n))
    T[:, 2, 3] = 2 + 0.1 * rng.standard_normal(n)
    for i in range(n):
        a = 0.05 * np.sin(i / 5)
        T[i, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    return T


def _sim3(T, s, R, t):
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_identical_trajectories_have_zero_error():
    T = _traj()
    e = M.trajectory_error(T, T)
    assert e.ate_rmse < 1e-9 and e.rpe_trans < 1e-9 and e.rpe_rot_deg < 1e-6 and abs(e.scale - 1) < 1e-9


def test_scaled_rotated_shifted_trajectory_is_zero_after_sim3():
    T = _traj()
    a = 0.7
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    est = _sim3(T, 0.37, R, np.array([5.0, -2.0, 1.0]))
    e = M.trajectory_error(T, est)
    assert e.ate_rmse < 1e-9 and e.rpe_trans < 1e-7 and e.rpe_rot_deg < 1e-5
    assert abs(e.scale - 1 / 0.37) < 1e-9


def test_known_ate():
    T = _traj()
    est = T.copy()
    est[::2, 1, 3] += 0.1  # half the frames 10 cm off sideways
    est[1::2, 1, 3] -= 0.1
    e = M.trajectory_error(T, est, with_scale=False)
    assert abs(e.ate_rmse - 0.1) < 0.01
    assert abs(e.ate_percent - 100 * e.ate_rmse / M.path_length(T[:, :3, 3])) < 1e-9


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.standard_normal((100, 3))
    a = 1.1
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    dst = 2.5 * src @ R.T + [1, 2, 3]
    s, R2, t = M.umeyama(src, dst)
    assert abs(s - 2.5) < 1e-9 and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])


def _transect(n=60, pitch_deg=-11.0):
    """A straight 10 m transect 3 m up, the camera looking along +x and ``pitch_deg`` below the
    horizon (camera frame: x right, y down, z forward)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0, 10, n)
    T[:, 2, 3] = 3.0
    p = np.radians(-pitch_deg)
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    right = np.array([0.0, -1.0, 0.0])
    T[:, :3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
    return T


def _rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_view_alignment_fixes_the_roll_about_a_straight_path():
    gt = _transect()
    est = _sim3(gt, 0.5, np.eye(3), np.zeros(3))  # the map: same poses, half the scale
    # centres a few millimetres off the line (as any estimate's are) decide the roll about it
    rng = np.random.default_rng(3)
    est[:, 1:3, 3] += 0.005 * rng.standard_normal((len(est), 2))
    roll = M.rotation_angle_deg
    _, R_pos, _ = M.umeyama(est[:, :3, 3], gt[:, :3, 3])
    s, R_view, _ = M.umeyama_views(est, gt, distance=8.0)
    assert roll(R_pos) > 5.0  # centres alone: an arbitrary roll about the x axis
    assert roll(R_view) < 0.2 and abs(s - 2.0) < 0.01
    # and a map rolled by a known 7 degrees about the path is rolled back
    R_true = _rot_x(7.0)
    s, R_view, _ = M.umeyama_views(_sim3(est, 1.0, R_true, np.zeros(3)), gt, distance=8.0)
    assert roll(R_view @ R_true) < 0.2
    assert abs(roll(R_true) - 7.0) < 1e-9


def test_depth_metrics():
    gt = np.full((10, 10), 2.0)
    gt[0, 0] = 0  # no GT there
    e = M.depth_error(gt, 3.0 * np.ones((10, 10)))
    assert e.absrel < 1e-12 and e.delta1 == 1.0 and abs(e.scale - 2 / 3) < 1e-12
    e = M.depth_error(gt, 2.2 * np.ones((10, 10)), median_scale=False)
    assert abs(e.absrel - 0.1) < 1e-12 and abs(e.rmse - 0.2) < 1e-12


def test_known_confusion_matrix():
    gt = np.array([0, 0, 0, 0, 1, 1, 2, 2, 255])
    pred = np.array([0, 0, 0, 1, 1, 0, 2, 2, 1])
    conf = M.confusion(gt, pred, 4)
    assert conf[:3, :3].tolist() == [[3, 1, 0], [1, 1, 0], [0, 0, 2]]
    s = M.segmentation_scores(conf)
    assert abs(s.pixel_accuracy - 6 / 8) < 1e-12
    assert abs(s.mean_class_accuracy - (0.75 + 0.5 + 1.0) / 3) < 1e-12
    assert np.isnan(s.per_class[3])


def test_marker_mare_is_scale_invariant_and_exact():
    pos = {i: np.array([i * 1.0, (i % 2) * 0.5, 0.0]) for i in range(5)}
    pairs = [(a, b, float(np.linalg.norm(pos[a] - pos[b]))) for a in range(5) for b in range(a + 1, 5)]
    est = {i: 0.3 * p for i, p in pos.items()}
    assert M.marker_mare(est, pairs)["mare_percent"] < 1e-9
    est[4] = est[4] + np.array([0.3 * 0.2, 0.0, 0.0])  # one marker 20 cm off along x (true units)
    r = M.marker_mare(est, pairs)
    assert r["mare_percent"] > 1.0 and r["pairs"] == len(pairs)


def test_association_by_time():
    ig, ie = M.associate(np.array([0.0, 0.1, 0.2, 0.3]), np.array([0.099, 0.31, 0.5]))
    assert ig.tolist() == [1, 3] and ie.tolist() == [0, 1]


def test_cover_error():
    assert M.cover_error({5: 60.0, 17: 40.0}, {5: 55.0, 17: 40.0, 10: 5.0}) == {5: 5.0, 10: 5.0, 17: 0.0}


def test_confusion_png_draws_every_class_that_has_truth(tmp_path):
    import cv2

    from reeffield.evaluate import confusion_png

    conf = np.array([[8, 2, 0], [1, 9, 0], [0, 0, 0]])  # the third class has no truth pixels: left out
    confusion_png(conf, ["sand", "rock", "fish"], tmp_path / "c.png")
    img = cv2.imread(str(tmp_path / "c.png"))
    assert img.shape == (230 + 2 * 34 + 10, 230 + 2 * 34 + 10, 3)
    # the 80% cell is darker than the 20% cell beside it
    assert img[230 + 30, 230 + 30].sum() < img[230 + 30, 230 + 34 + 30].sum()
