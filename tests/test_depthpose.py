"""Uncertainty in units of the scene depth, and which pixels it keeps out of the map."""

from __future__ import annotations

import numpy as np

from reeffield import classes as C
from reeffield.config import MapConfig, with_overrides
from reeffield.depthpose import DepthFrame, in_scene_units
from reeffield.fusion import far_pixel_weight, fusion_pixels, incidence


def _oblique_depth(H=40, W=30):
    """A seabed seen obliquely: depth grows from 2 (bottom row) to 6 (top row)."""
    return np.repeat(np.linspace(6.0, 2.0, H, dtype=np.float32)[:, None], W, 1)


def test_scene_units_are_relative_error_times_depth_over_the_median():
    depth = _oblique_depth()
    rel = np.full_like(depth, 0.1)
    u = in_scene_units(rel, depth)
    assert u.dtype == np.float32
    assert np.allclose(u, 0.1 * depth / np.median(depth))
    # free of the model's depth scale: the same map in other units gives the same uncertainty
    assert np.allclose(in_scene_units(rel, 10.0 * depth), u)
    # pixels without depth do not move the median
    d0 = depth.copy()
    d0[:5] = 0
    assert np.allclose(in_scene_units(rel, d0)[5:], 0.1 * d0[5:] / np.median(d0[5:]))


def test_equal_relative_error_drops_the_far_part_of_the_frame():
    """A relative ranking would keep a frame's far, oblique rows whenever the network is as sure of
    them as of the close rows; in scene units the farthest 35% stay out of the map."""
    depth = _oblique_depth()
    rel = np.full_like(depth, 0.1)
    rel[-5:] = 0.15  # the closest rows: 1.5 times the relative error, still a smaller metric error
    df = DepthFrame(0, 0.0, np.zeros(depth.shape + (3,), np.uint8), depth, in_scene_units(rel, depth), np.eye(4))
    labels = np.full(depth.shape, C.SAND, np.uint8)
    no_cut = with_overrides(MapConfig(), **{"depth.min_incidence": 0.0})  # the uncertainty rule alone
    valid, _ = fusion_pixels(df, labels, C.CORALSCAPES.lut("in_point_cloud"), no_cut, np.eye(3))
    kept_rows = np.flatnonzero(valid.all(1))
    dropped_rows = np.flatnonzero(~valid.any(1))
    assert abs(valid.mean() - 0.65) < 0.03
    assert dropped_rows.max() < kept_rows.min()  # dropped: the top (far) rows only
    assert valid[-5:].all()  # the close rows stay in, for all their relative error



def test_far_pixels_weigh_by_how_near_they_are():
    """depth.far_weight_power: beyond the median depth m a pixel weighs (m / depth)^p; nearer pixels
    and power 0 weigh 1; every valid pixel is still fused (a weight, not a cut)."""
    depth = np.repeat(np.linspace(8.0, 1.0, 400, dtype=np.float32)[:, None], 500, 1)
    med = float(np.median(depth))
    w = far_pixel_weight(depth, med, 2.0)
    assert w.dtype == np.float32
    assert (w[depth <= med] == 1).all()
    far = depth > med
    assert np.allclose(w[far], (med / depth[far]) ** 2, rtol=1e-5)
    assert (far_pixel_weight(depth, med, 0.0) == 1).all()
    # through fusion_pixels, with the preset's uncertainty rule off: only the depth cut drops pixels
    df = DepthFrame(5, 0.0, np.zeros(depth.shape + (3,), np.uint8), depth, np.zeros_like(depth), np.eye(4))
    cfg = with_overrides(MapConfig(), **{"depth.drop_uncertain": 0.0, "depth.far_weight_power": 2.0,
                                         "depth.min_incidence": 0.0})
    valid, weight = fusion_pixels(df, np.full(depth.shape, C.SAND, np.uint8), C.CORALSCAPES.lut("in_point_cloud"), cfg,
                                  np.eye(3))
    assert np.array_equal(valid, depth < cfg.depth.max_depth_factor * med)
    assert np.array_equal(weight, w)


def _plane_depth(K, H, W, normal, dist):
    """Depth (H, W) of the plane n . X = dist seen by camera K (rays (u - cx) / fx, (v - cy) / fy, 1)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    return (dist / (ray @ normal)).astype(np.float32), ray


def test_incidence_is_the_cosine_between_ray_and_surface():
    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    H, W = 60, 80
    facing, _ = _plane_depth(K, H, W, np.array([0, 0, 1.0]), 3.0)
    c = incidence(facing, K)
    assert c.dtype == np.float32 and c.shape == (H, W)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    on_axis = 1 / np.sqrt(1 + ((u - 39.5) / 100) ** 2 + ((v - 29.5) / 100) ** 2)
    assert np.allclose(c[1:-1, 1:-1], on_axis[1:-1, 1:-1], atol=1e-4)
    # a seabed tilted 70 degrees away from the camera: cos = |n . ray| / |ray| everywhere
    n = np.array([0, np.sin(np.radians(70)), np.cos(np.radians(70))])
    tilted, ray = _plane_depth(K, H, W, n, 3.0)
    expect = np.abs(ray @ n) / np.linalg.norm(ray, axis=-1)
    assert np.allclose(incidence(tilted, K)[1:-1, 1:-1], expect[1:-1, 1:-1], atol=1e-3)
    # a colony's edge smeared along the ray: the pixels of the step meet it at a grazing angle
    step = facing.copy()
    step[:, 40:] *= 1.5
    assert (incidence(step, K)[1:-1, 39:41] < 0.2).all()
    # the border and pixels beside a hole keep cos 1 (they are not judged)
    step[20, 20] = 0
    c = incidence(step, K)
    assert (c[0] == 1).all() and (c[:, -1] == 1).all() and c[20, 21] == 1


def test_pixels_seen_too_obliquely_are_not_fused():
    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    n = np.array([0, np.sin(np.radians(60)), np.cos(np.radians(60))])
    depth, _ = _plane_depth(K, 60, 80, n, 3.0)
    df = DepthFrame(0, 0.0, np.zeros(depth.shape + (3,), np.uint8), depth, np.zeros_like(depth), np.eye(4))
    sand = np.full(depth.shape, C.SAND, np.uint8)
    lut = C.CORALSCAPES.lut("in_point_cloud")
    cfg = with_overrides(MapConfig(), **{"depth.drop_uncertain": 0.0, "depth.max_depth_factor": 100.0,
                                         "depth.min_incidence": 0.45})
    valid, _ = fusion_pixels(df, sand, lut, cfg, K)
    c = incidence(depth, K)
    assert 0.1 < valid.mean() < 0.9
    assert np.array_equal(valid, c >= 0.45)
    off = with_overrides(cfg, **{"depth.min_incidence": 0.0})
    assert fusion_pixels(df, sand, lut, off, K)[0].all()


class ObliqueSeabed:
    """Stand-in depthpose session: every frame sees the oblique seabed, the camera steps 0.1 along
    x, and the network claims the same relative error (0.1) for every pixel."""

    def run(self, names, feeds):
        B, N, H, W, _ = feeds["frames"].shape
        depth = np.broadcast_to(_oblique_depth(H, W), (B, N, H, W)).copy()
        pose = np.broadcast_to(np.eye(4, dtype=np.float32), (B, N - 1, 4, 4)).copy()
        pose[..., 0, 3] = 0.1
        out = {"depth": depth, "pose": pose, "uncertainty": np.full_like(depth, 0.1)}
        return [out[n] for n in names]


def test_estimator_emits_uncertainty_in_scene_units():
    from pathlib import Path

    from reeffield.depthpose import DepthPoseEstimator
    from reeffield.models import ModelInfo

    H, W = 40, 30
    meta = {"reeffield.kind": "depthpose", "reeffield.window": 3, "reeffield.input_size": [W, H],
            "reeffield.depth_units": "relative"}
    info = ModelInfo(Path("stand-in.onnx"), "depthpose", meta, {}, {"depth": 0, "pose": 0, "uncertainty": 0}, "")
    K = np.array([[30.0, 0, 15], [0, 30.0, 20], [0, 0, 1]])
    est = DepthPoseEstimator(info, ObliqueSeabed(), K=K)
    frames = [(i, i / 10, np.zeros((H, W, 3), np.uint8), None) for i in range(5)]
    out = list(est.run(frames))
    assert len(out) == 5
    depth = _oblique_depth(H, W)
    for df in out:
        # the repeated estimates agree (no spread): what is left is the network's 0.1, in scene units
        assert np.allclose(df.uncertainty, 0.1 * depth / np.median(depth), atol=1e-6)
