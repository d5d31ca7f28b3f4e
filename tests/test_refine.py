"""Photometric pose refinement recovers a perturbed relative pose on rendered frames."""

from __future__ import annotations

import cv2
import numpy as np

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
