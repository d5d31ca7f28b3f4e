"""The numba TSDF against a pure-numpy reference of the same maths, and its surface extraction."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reeffield.tsdf import B, TsdfVolume


def plane_frame(H=48, W=64, f=50.0, depth=2.0, tilt=0.0):
    """A camera looking at a plane: z = depth + tilt * x_cam (camera frame)."""
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    xn = (u - K[0, 2]) / f
    d = depth / (1 - tilt * xn)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = (u * 4) % 256
    rgb[..., 1] = 100
    rgb[..., 2] = (v * 5) % 256
    return d.astype(np.float32), rgb, K


def reference_blocks(depth, K, T, voxel, trunc):
    """Blocks from 2 trunc in front of to trunc behind the surface each pixel sees (the same rule,
    in numpy)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    out = set()
    for dz in (-2 * trunc, -trunc, 0.0, trunc):
        z = depth.astype(np.float64) + dz  # in float64, as the implementation (float32 rounds 2 - 0.2 below 1.8)
        ok = (depth > 0) & (z > 0)
        pts = (rays[ok] * z[ok, None]) @ T[:3, :3].T + T[:3, 3]
        out |= set(map(tuple, np.floor(pts / (voxel * B)).astype(int).tolist()))
    return out


def reference_tsdf(vol: TsdfVolume, frames):
    """Dense numpy TSDF over the same voxels, same allocation and update rules; frames are
    (depth, K, T) or (depth, K, T, pixel weights), weights in 1/255ths as the volume stores them."""
    blocks = {}
    idx = np.arange(B ** 3)
    local = np.stack([idx % B, (idx // B) % B, idx // (B * B)], 1)
    for depth, K, T, *pixel_weight in frames:
        pw = np.maximum(1, np.round(pixel_weight[0] * 255)) / 255 if pixel_weight else np.ones(depth.shape)
        touched = reference_blocks(depth, K, T, vol.voxel, vol.trunc)
        for b in touched:
            blocks.setdefault(b, [np.ones(B ** 3), np.zeros(B ** 3)])
        R, t = T[:3, :3], T[:3, 3]
        for b in touched:
            tsdf, weight = blocks[b]
            centres = (np.array(b)[None] * B + local + 0.5) * vol.voxel
            cam = (centres - t) @ R
            z = cam[:, 2]
            u = np.floor(K[0, 0] * cam[:, 0] / z + K[0, 2] + 0.5).astype(int)
            v = np.floor(K[1, 1] * cam[:, 1] / z + K[1, 2] + 0.5).astype(int)
            ok = (z > 1e-6) & (u >= 0) & (v >= 0) & (u < depth.shape[1]) & (v < depth.shape[0])
            d = np.zeros_like(z)
            d[ok] = depth[v[ok], u[ok]]
            w = np.zeros_like(z)
            w[ok] = pw[v[ok], u[ok]]
            sdf = d - z
            upd = ok & (d > 0) & (sdf >= -vol.trunc)
            f = np.minimum(1.0, sdf / vol.trunc)
            w_new = weight + w
            blocks[b] = [np.where(upd, (tsdf * weight + f * w) / np.maximum(w_new, 1e-9), tsdf),
                         np.where(upd, np.minimum(w_new, vol.max_weight), weight)]
    return blocks


@pytest.mark.parametrize("tilt, weighted", [(0.0, False), (0.3, False), (0.3, True)])
def test_matches_numpy_reference(tilt, weighted):
    """Weighted: every frame brings its own pixel weights (a ramp over the image, one frame at 0.2)."""
    vol = TsdfVolume(voxel=0.05)
    frames = []
    for k in range(3):
        depth, rgb, K = plane_frame(tilt=tilt)
        T = np.eye(4)
        T[:3, 3] = (0.05 * k, 0.02 * k, 0.0)
        lab = np.full(depth.shape, 5, np.uint8)
        w = None
        if weighted:
            w = np.broadcast_to(np.linspace(0.05, 1.0, depth.shape[1], dtype=np.float32), depth.shape)
            w = np.full_like(w, 0.2) if k == 1 else w
        vol.integrate(depth, rgb, lab, np.full(depth.shape, 0.9, np.float32), np.zeros_like(depth), K, T, weight=w)
        frames.append((depth, K, T) if w is None else (depth, K, T, w))
    ref = reference_tsdf(vol, frames)
    slots = vol.live_slots()
    assert len(slots) == len(ref) > 10
    mismatched = total = 0
    for s in slots:
        tsdf, weight = ref[tuple(vol.block_xyz[s])]
        got_tsdf, got_weight = vol.voxels(s)
        # int16 storage rounds at every update; a voxel whose centre projects exactly onto a pixel
        # boundary may pick the neighbour pixel (float rounding), so allow a rare mismatch
        same = (np.abs(got_weight - weight) < 1e-6) & (np.abs(got_tsdf - tsdf) < 2e-4)
        mismatched += int((~same).sum())
        total += same.size
    assert mismatched <= 1e-2 * total


def test_plane_is_extracted_where_it_is():
    depth, rgb, K = plane_frame(H=96, W=128, f=100.0, depth=2.0)
    vol = TsdfVolume(voxel=0.02)
    for k in range(4):
        T = np.eye(4)
        T[0, 3] = 0.03 * k
        vol.integrate(depth, rgb, np.full(depth.shape, 17, np.uint8), np.full(depth.shape, 0.8, np.float32),
                      np.full(depth.shape, 0.1, np.float32), K, T)
    pts = vol.extract()
    assert len(pts) > 1000
    assert np.abs(pts.xyz[:, 2] - 2.0).max() < 0.2 * vol.voxel
    # the extent seen by the first camera (x in camera coordinates at depth 2)
    half_w = 2.0 * (128 - 1) / 2 / 100.0
    assert pts.xyz[:, 0].min() > -half_w - 2 * vol.voxel
    assert pts.xyz[:, 0].max() < half_w + 0.09 + 2 * vol.voxel
    assert set(np.unique(pts.label)) == {17}
    assert np.allclose(pts.confidence, 0.8, atol=1 / 255)


def test_votes_follow_the_majority():
    depth, rgb, K = plane_frame()
    vol = TsdfVolume(voxel=0.05)
    ones = np.ones(depth.shape, np.float32)
    for lab in (9, 5, 5, 9, 5):
        vol.integrate(depth, rgb, np.full(depth.shape, lab, np.uint8), ones, 0 * ones, K, np.eye(4))
    pts = vol.extract()
    assert (pts.label == 5).mean() > 0.99


def test_a_light_pixel_yields_to_heavy_ones_but_still_makes_surface():
    """Pixel weights: votes and colour follow the weight, not the number of frames; a voxel seen
    only by light (far) pixels still yields its point, since extraction counts observations."""
    depth, _, K = plane_frame()
    ones = np.ones(depth.shape, np.float32)
    vol = TsdfVolume(voxel=0.05)
    for lab, grey, w in ((9, 200, 0.1), (9, 200, 0.1), (5, 40, 1.0)):
        rgb = np.full(depth.shape + (3,), grey, np.uint8)
        vol.integrate(depth, rgb, np.full(depth.shape, lab, np.uint8), ones, 0 * ones, K, np.eye(4),
                      weight=np.full(depth.shape, w, np.float32))
    pts = vol.extract()
    assert len(pts) > 100
    assert (pts.label == 5).mean() > 0.99  # one heavy vote beats two light ones
    assert np.abs(np.median(pts.rgb[:, 0].astype(int)) - 65) <= 2  # (0.1*200*2 + 40) / 1.2 = 66.7, rounded per step
    # the same three frames unweighted: two votes beat one, colour the plain mean
    vol = TsdfVolume(voxel=0.05)
    for lab, grey in ((9, 200), (9, 200), (5, 40)):
        rgb = np.full(depth.shape + (3,), grey, np.uint8)
        vol.integrate(depth, rgb, np.full(depth.shape, lab, np.uint8), ones, 0 * ones, K, np.eye(4))
    pts = vol.extract()
    assert (pts.label == 9).mean() > 0.99
    # light frames alone, twice: as many points as heavy ones give
    light, heavy = TsdfVolume(voxel=0.05), TsdfVolume(voxel=0.05)
    for _ in range(2):
        rgb = np.full(depth.shape + (3,), 100, np.uint8)
        light.integrate(depth, rgb, np.full(depth.shape, 5, np.uint8), ones, 0 * ones, K, np.eye(4),
                        weight=np.full(depth.shape, 1 / 255, np.float32))
        heavy.integrate(depth, rgb, np.full(depth.shape, 5, np.uint8), ones, 0 * ones, K, np.eye(4))
    assert len(light.extract()) == len(heavy.extract()) > 100


@pytest.mark.parametrize("carve", [False, True])
def test_a_surface_later_frames_see_through_is_carved_only_with_carving(carve):
    """Two frames put a wrong surface at 1 m; six see through it to the seabed at 2 m. Without
    carving only the blocks around each frame's own surface hear of free space, so the wrong
    surface stays; with it, every block a frame sees through is carved."""
    H = W = 100
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1.0]])
    vol = TsdfVolume(0.02, carve=carve)
    zeros = np.zeros((H, W), np.uint8)
    rgb, prob, unc = np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), np.zeros((H, W), np.float32)
    for d, n in ((1.0, 2), (2.0, 6)):
        for _ in range(n):
            vol.integrate(np.full((H, W), d, np.float32), rgb, zeros, prob, unc, K, np.eye(4))
    z = vol.extract().xyz[:, 2]
    near, far = np.sum(np.abs(z - 1) < 0.1), np.sum(np.abs(z - 2) < 0.1)
    assert far > 9000  # the seabed, either way
    if carve:
        # what is left of the wall: blocks whose centre falls outside the view, at its border
        assert near < 0.45 * 2500
    else:
        assert near == 2500


def test_masked_pixels_are_not_fused():
    depth, rgb, K = plane_frame()
    valid = np.zeros(depth.shape, bool)
    valid[:, : depth.shape[1] // 2] = True
    vol = TsdfVolume(voxel=0.05)
    for _ in range(3):
        vol.integrate(depth, rgb, np.zeros(depth.shape, np.uint8), np.ones_like(depth), 0 * depth, K, np.eye(4), valid)
    pts = vol.extract()
    assert len(pts) and pts.xyz[:, 0].max() < 0.1


def test_finalize_releases_blocks_and_keeps_points():
    depth, rgb, K = plane_frame()
    vol = TsdfVolume(voxel=0.05, capacity=16)  # small pool: forces growth
    args = (np.zeros(depth.shape, np.uint8), np.ones_like(depth), 0 * depth, K)
    for k in range(3):
        vol.integrate(depth, rgb, *args[:3], K, np.eye(4))
    before = len(vol.extract())
    T = np.eye(4)
    T[0, 3] = 50.0  # far away: the first blocks are no longer seen
    for _ in range(3):
        vol.integrate(depth, rgb, *args[:3], K, T)
    live_before = vol.n_live
    released = vol.finalize(idle_frames=2)
    assert abs(len(released) - before) <= before * 0.05
    assert vol.n_live < live_before
    # released slots are reused, not grown
    cap = vol.capacity
    T[0, 3] = -50.0
    vol.integrate(depth, rgb, *args[:3], K, T)
    assert vol.capacity == cap


def test_colour_is_the_running_mean_of_what_the_voxel_saw():
    """Bright, then dark, then mid grey frames: the voxel colour is their mean (uint8 arithmetic
    once wrapped a darker pixel into a brighter voxel: maps came out white and speckled)."""
    depth, _, K = plane_frame()
    vol = TsdfVolume(voxel=0.05)
    ones = np.ones(depth.shape, np.float32)
    for grey in (200, 40, 120):
        rgb = np.full(depth.shape + (3,), grey, np.uint8)
        rgb[..., 2] = 255 - grey
        vol.integrate(depth, rgb, np.full(depth.shape, 5, np.uint8), ones, 0 * ones, K, np.eye(4))
    pts = vol.extract()
    assert len(pts) > 100
    assert np.abs(np.median(pts.rgb[:, 0].astype(int)) - 120) <= 2  # (200 + 40 + 120) / 3
    assert np.abs(np.median(pts.rgb[:, 2].astype(int)) - 135) <= 2  # (55 + 215 + 135) / 3


def test_attributes_come_from_frames_that_saw_the_voxel_near_their_surface():
    """Colour (and votes) are fused only within trunc/2 of a frame's surface: a frame whose surface
    lies 3 voxels behind moves the TSDF a little but does not paint the surface voxels."""
    depth, _, K = plane_frame()
    vol = TsdfVolume(voxel=0.05)  # trunc 0.2, attribute band 0.1
    ones = np.ones(depth.shape, np.float32)
    for grey, offset in ((200, 0.0), (200, 0.0), (200, 0.0), (40, 0.15)):
        rgb = np.full(depth.shape + (3,), grey, np.uint8)
        vol.integrate(depth + offset, rgb, np.full(depth.shape, 5, np.uint8), ones, 0 * ones, K, np.eye(4))
    pts = vol.extract()
    assert len(pts) > 100
    # the fused surface sits at 2.0375 m (3 frames at 2.0, one at 2.15), next to the voxel centred
    # at 2.025 m, which the 2.15 m frame saw 0.125 m (> 0.1) in front of its surface
    assert np.abs(np.median(pts.xyz[:, 2]) - 2.0375) < 0.01
    assert np.abs(np.median(pts.rgb[:, 0].astype(int)) - 200) <= 2  # all-bands averaging gave 160


@pytest.mark.parametrize("max_weight", [0, 256, 10.5])
def test_max_weight_must_fit_the_stored_weights(max_weight):
    with pytest.raises(ValueError, match="max_weight"):
        TsdfVolume(voxel=0.05, max_weight=max_weight)


@pytest.mark.parametrize("given, expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_openmp_threads_wait_passively_unless_the_user_chose(given, expected):
    """numba's OpenMP threads must not spin beside the map's other threads; a user's policy stays."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given:
        env["OMP_WAIT_POLICY"] = given
    # libgomp reads the policy once, when it loads: importing the map's pipeline must set it
    # without having loaded libgomp already (where /proc shows what is loaded)
    code = ("import os, reeffield.pipeline; maps = '/proc/self/maps'; "
            "loaded = os.path.exists(maps) and 'libgomp' in open(maps).read(); "
            "print(os.environ['OMP_WAIT_POLICY'], loaded)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [expected, "False"]


def test_the_openmp_wait_policy_is_reeffields_own_and_bench_peers_start_without_it():
    """reeffield.tsdf asks libgomp for a passive wait (unless the user chose a policy); a benchmark
    peer such as Open3D must not inherit that from the bench process (bench.common.peer_env)."""
    code = ("import os; from bench.common import peer_env; "
            "print(os.environ['OMP_WAIT_POLICY'], peer_env().get('OMP_WAIT_POLICY', '-'))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    root = Path(__file__).resolve().parents[1]

    def run(env):
        return subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True,
                              check=True).stdout.split()

    assert run(env) == ["PASSIVE", "-"]
    assert run({**env, "OMP_WAIT_POLICY": "ACTIVE"}) == ["ACTIVE", "ACTIVE"]  # the user's choice stays, for both
