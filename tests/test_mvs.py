"""The depth sweep pulls a wrong depth towards the truth on rendered frames, leaves what it cannot
see alone, and streams frames in order with bounded look-ahead."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from reeffield import mvs
from reeffield.config import preset
from reeffield.synth import Dive, DiveSpec
from reeffield.synth.render import Optics


@pytest.fixture(scope="module")
def rendered():
    """Frames 40 +- 8, 16 (30 fps video: the balanced preset's neighbours at 7.5 depth frames/s)."""
    dive = Dive(DiveSpec(seed=8, width=320, height=192, lens="pinhole", fish_per_10m=0.0,
                         optics=Optics(noise=0.0, motion_blur=False)))
    frames = {k: dive.render(k) for k in (24, 32, 40, 48, 56)}
    return frames, dive.camera.K


def _rel_error(depth, truth, mask):
    return float(np.mean(np.abs(depth[mask] - truth[mask]) / truth[mask]))


def test_the_sweep_takes_out_a_smooth_depth_error(rendered):
    frames, K = rendered
    rgb, truth, _, T = frames[40]
    truth = truth.astype(np.float32)
    mask = (truth > 0) & (truth < 8)
    H, W = truth.shape
    # a network-like error: 15% too far overall, tilting to 25% across the frame
    tilt = np.linspace(0.0, 0.1, H, dtype=np.float32)[:, None]
    wrong = np.where(mask, truth * (1.15 + tilt), 0).astype(np.float32)
    nb = [(frames[k][0], frames[k][3]) for k in (24, 56)]
    fixed, sure = mvs.refine_depth(rgb, wrong, K, T, nb)
    before, after = _rel_error(wrong, truth, mask), _rel_error(fixed, truth, mask)
    assert before > 0.15
    assert after < 0.15 * before, (before, after)  # 0.213 -> 0.019
    assert 0.2 < sure <= 1.0
    # the sweep never invents depth where there was none
    assert np.all(fixed[wrong == 0] == 0)


HALF = mvs.SweepSettings(levels=(mvs.SweepLevel(0.5, 0.4, 11, 5),))


@pytest.mark.parametrize("settings, noise", [(mvs.SweepSettings(), 0.015), (HALF, 0.04)], ids=["full", "half"])
def test_the_right_depth_stays_right(rendered, settings, noise):
    """The sweep's own noise on true depth and poses: 0.8% at full resolution (the default), 2.7%
    for a pass at half resolution — as large as the network's whole error on validation dive
    2104, which is why the default sweeps at full resolution."""
    frames, K = rendered
    rgb, truth, _, T = frames[40]
    truth = truth.astype(np.float32)
    mask = (truth > 0) & (truth < 8)
    depth = np.where(mask, truth, 0).astype(np.float32)
    nb = [(frames[k][0], frames[k][3]) for k in (24, 56)]
    fixed, _ = mvs.refine_depth(rgb, depth, K, T, nb, settings)
    assert _rel_error(fixed, truth, mask) < noise


def test_without_texture_the_depth_is_left_alone(rendered):
    frames, K = rendered
    _, truth, _, T = frames[40]
    flat = np.full(truth.shape + (3,), 90, np.uint8)
    depth = np.where(truth > 0, truth * 1.2, 0).astype(np.float32)
    nb = [(flat, frames[k][3]) for k in (32, 48)]
    fixed, sure = mvs.refine_depth(flat, depth, K, T, nb)
    assert sure == 0.0
    assert np.array_equal(fixed, depth)


def test_neighbours_are_a_baseline_either_side():
    assert mvs.neighbour_offsets(7.5, 0.53) == (-4, 4)
    assert mvs.neighbour_offsets(5.0, 0.53) == (-3, 3)
    assert mvs.neighbour_offsets(2.0, 0.1) == (-1, 1)  # at least the next frame
    assert preset("paper").depth.sweep_baseline_s == 0  # the paper fuses the network's depth as is


@dataclass
class _Frame:
    index: int
    rgb: np.ndarray
    depth: np.ndarray
    T_world_cam: np.ndarray
    payload: object = None


def test_the_stream_keeps_order_refines_the_wanted_and_looks_ahead_only_as_far_as_it_must(rendered):
    frames, K = rendered
    pulled = []

    def source():
        for n, k in enumerate(sorted(frames)):
            rgb, truth, _, T = frames[k]
            pulled.append(n)
            yield _Frame(n, rgb, (truth * 1.2).astype(np.float32), T, payload="key" if n == 2 else None)

    out = []
    for df in mvs.swept(source(), K, (-2, -1, 1, 2), lambda f: f.payload is not None):
        # frame n is out when frame n + 2 was read, never later (bounded memory), except at the end
        assert len(pulled) == min(df.index + 3, len(frames))
        out.append(df)
    assert [f.index for f in out] == list(range(len(frames)))
    rgb, truth, _, _ = frames[40]
    mask = (truth > 0) & (truth < 8)
    assert _rel_error(out[2].depth, truth, mask) < 0.5 * 0.2  # the keyframe, refined
    assert np.array_equal(out[1].depth, (frames[32][1] * 1.2).astype(np.float32))  # the others as they came


def test_a_stream_shorter_than_the_look_ahead_comes_out_whole(rendered):
    frames, K = rendered
    rgb, truth, _, T = frames[40]
    one = [_Frame(0, rgb, truth.astype(np.float32), T, payload="key")]
    out = list(mvs.swept(iter(one), K, (-4, -2, 2, 4), lambda f: True))
    assert len(out) == 1 and np.array_equal(out[0].depth, truth.astype(np.float32))  # no neighbour: as is
