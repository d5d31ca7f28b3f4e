"""lab.range_stretch: the bend of a depth range about each frame's median."""

import numpy as np

from lab.range_stretch import BentSession, bend


def test_bend_scales_each_frames_log_range_about_its_median():
    rng = np.random.default_rng(0)
    depth = np.exp(rng.normal(1.0, 0.5, (2, 3, 24, 32))).astype(np.float32)
    depth[1] *= 3.0  # frames of another scale keep theirs
    assert np.allclose(bend(depth, 1.0), depth, rtol=1e-5)
    half = bend(depth, 0.5)
    ld, lh = np.log(depth), np.log(half)
    med = np.median(ld, axis=(-2, -1), keepdims=True)
    assert np.allclose(np.median(lh, axis=(-2, -1), keepdims=True), med, atol=1e-5)
    assert np.allclose(lh - med, 0.5 * (ld - med), atol=1e-5)


def test_bent_session_bends_only_the_depth_output():
    class Session:
        def run(self, names, feeds):
            return [np.full((1, 2, 4, 4), 2.0) * np.arange(1, 5), np.eye(4)[None]]

    out = BentSession(Session(), 0.5).run(["depth", "pose"], {})
    assert np.allclose(np.log(out[0]) - np.median(np.log(out[0])), 0.5 * (np.log(2.0 * np.arange(1, 5)) - np.median(
        np.log(2.0 * np.arange(1, 5)))))
    assert np.array_equal(out[1], np.eye(4)[None])
