"""Photometric pose refinement recovers a perturbed relative pose on rendered frames."""

from __future__ import annotations

import cv2
import numpy as np

from reeffield import refine
from reeffield.refine import _exp_se3, photometric_error, refine_pose
from reeffield.synth import Dive, DiveSpec
from reeffield.synth.render import Optics


def _pair():
    dive = Dive(DiveSpec(seed=8, width=320, height=192, lens="pinhole", fish_per_10m=0.0,
                         optics=Optics(noise=0.0, motion_blur=False)))
    rgb0, d0, _, T0 = dive.render(30)
    rgb1, _, _, T1 = dive.render(34)
    g = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255  # noqa: E731
    d0 = np.where(d0 < 8, d0, 0).astype(np.float32)
    return g(rgb0), g(rgb1), d0, dive.camera.K, np.linalg.inv(T0) @ T1


def test_refinement_recovers_the_true_relative_pose():
    g0, g1, d0, K, T_true = _pair()
    rng = np.random.default_rng(0)
    for _ in range(3):
        noise = _exp_se3(np.concatenate([rng.normal(0, 0.02, 3), rng.normal(0, 0.01, 3)]))
        T_init = T_true @ noise
        T = refine_pose(g0, g1, d0, K, T_init)
        err_init = np.linalg.norm(T_init[:3, 3] - T_true[:3, 3])
        err = np.linalg.norm(T[:3, 3] - T_true[:3, 3])
        rot = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2, -1, 1)))
        assert err < 0.25 * err_init and rot < 0.2
        assert photometric_error(g0, g1, d0, K, np.linalg.inv(T)) <= photometric_error(g0, g1, d0, K, np.linalg.inv(T_init))


def test_refinement_keeps_a_good_pose():
    g0, g1, d0, K, T_true = _pair()
    T = refine_pose(g0, g1, d0, K, T_true)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.005


def test_a_refinement_that_turns_the_view_away_is_refused(monkeypatch):
    """The photometric error is a mean over the points that stay in view: a pose that turns most of
    them out of the image must not win on the few left (seen on a validation dive at 15 fps, where a
    0.1 degree step of the network came back as a 59 degree turn and broke the trajectory)."""
    H, W = 96, 160
    K = np.array([[130.0, 0, 79.5], [0, 130.0, 47.5], [0, 0, 1]])
    depth = np.full((H, W), 2.0, np.float32)
    turned = _exp_se3(np.array([0, 0, 0, 0, np.radians(50.0), 0]))  # aligns frame k into k+1: a 50 degree yaw
    # frame k+1 shows frame k's intensity (0.5) exactly where the turned pose puts the few points it
    # keeps in view, and 0.8 elsewhere: the turned pose matches perfectly, the true (still) pose does not
    v, u = np.mgrid[0:H, 0:W]
    P = np.stack([(u - K[0, 2]) / K[0, 0] * 2.0, (v - K[1, 2]) / K[1, 1] * 2.0, np.full((H, W), 2.0)], -1).reshape(-1, 3)
    q = P @ turned[:3, :3].T + turned[:3, 3]
    pu, pv = K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2], K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]
    inside = (q[:, 2] > 0) & (pu > 0) & (pu < W - 1) & (pv > 0) & (pv < H - 1)
    assert 30 < inside.sum() < 0.5 * H * W  # most points leave the view
    g0 = np.full((H, W), 0.5, np.float32)
    g1 = np.full((H, W), 0.8, np.float32)
    g1[:, max(0, int(np.floor(pu[inside].min())) - 1):] = 0.5  # the strip the turned pose keeps in view
    still = np.eye(4)
    assert photometric_error(g0, g1, depth, K, turned) < photometric_error(g0, g1, depth, K, still)
    monkeypatch.setattr(refine, "_align_level", lambda *a: turned)  # as if Gauss-Newton ran off there
    assert np.allclose(refine_pose(g0, g1, depth, K, still), still)
