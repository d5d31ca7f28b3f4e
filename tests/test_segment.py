"""Segmenter: one-tile and tiled paths, and flip averaging (with stand-in sessions, no model file)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from reeffield.models import ModelInfo
from reeffield.segment import Segmenter

W_IN, H_IN = 64, 32


def _info(patch=(1920, 1080)) -> ModelInfo:
    meta = {"reeffield.kind": "segment", "reeffield.input_size": [W_IN, H_IN], "reeffield.patch": list(patch),
            "reeffield.overlap": 0.25,
            "reeffield.classes": [{"id": 5, "name": "sand", "color": [194, 178, 128]},
                                  {"id": 17, "name": "massive/meandering alive", "color": [236, 150, 21]}]}
    return ModelInfo(Path("stand-in.onnx"), "segment", meta, {}, {}, "")


class RedIsCoral:
    """P(coral) = red / 255: the same whichever way round the image is (flip-equivariant)."""

    def __init__(self):
        self.batches = []

    def run(self, names, feeds):
        x = feeds["image"]
        self.batches.append(len(x))
        p = x[..., 0].astype(np.float32) / 255.0
        return [np.stack([1.0 - p, p], 1)]


class LeftIsSand:
    """Ignores the image: P(sand) falls from 1 at the left edge to 0 at the right one."""

    def run(self, names, feeds):
        B, H, W, _ = feeds["image"].shape
        ramp = np.broadcast_to(np.linspace(1.0, 0.0, W, dtype=np.float32), (B, H, W))
        return [np.stack([ramp, 1.0 - ramp], 1)]


def _frame(w, h):
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 3, 0] = 255  # a red (coral) band on the left third only: not mirror-symmetric
    return img


@pytest.mark.parametrize("patch", [(1920, 1080), (48, 24)])  # one tile, and tiles
def test_flip_averaging_maps_the_mirrored_view_back(patch):
    frame_size = (96, 48)
    for flip in (False, True):
        sess = RedIsCoral()
        seg = Segmenter(_info(patch), sess, frame_size, flip=flip)
        canvas = _frame(*seg.canvas_size)
        out = seg(canvas, (W_IN, H_IN))
        # an equivariant network gives the same labels with or without flip: coral on the left only
        assert (out.labels[:, : W_IN // 4] == 17).all() and (out.labels[:, W_IN // 2:] == 5).all()
        # the mirrored copies ride in the same batch: one call per chunk of tiles, twice the images
        n_tiles = len(seg.tiles())
        assert sum(sess.batches) == n_tiles * (2 if flip else 1)
        assert seg.calls == len(sess.batches)


def test_flip_averaging_cancels_what_is_not_mirror_consistent():
    plain = Segmenter(_info(), LeftIsSand(), (W_IN, H_IN))(np.zeros((H_IN, W_IN, 3), np.uint8), (W_IN, H_IN))
    flipped = Segmenter(_info(), LeftIsSand(), (W_IN, H_IN), flip=True)(np.zeros((H_IN, W_IN, 3), np.uint8),
                                                                         (W_IN, H_IN))
    assert plain.prob[:, 0].min() > 0.99 and (plain.labels[:, :8] == 5).all() and (plain.labels[:, -8:] == 17).all()
    # a position-only bias and its mirror average to 1/2 everywhere
    assert np.allclose(flipped.prob, 0.5, atol=1e-5)


def test_flip_averaging_is_on_in_the_default_preset_only():
    from reeffield.config import MapConfig, preset

    assert MapConfig().segment.flip and preset("balanced").segment.flip
    assert not preset("fast").segment.flip and not preset("paper").segment.flip  # speed; the paper's settings


def test_zoom_cuts_tiles_of_a_fraction_of_the_frame_at_any_resolution():
    from reeffield.errors import InputError
    from reeffield.segment import zoom_patch

    assert zoom_patch((1280, 720), None, (800, 500)) == (800, 500)  # no zoom: the patch as given
    for size in ((1280, 720), (3840, 2160)):
        # the same zoom tiles a 4K frame as it tiles a 720p one: 2 x 2 tiles of 1/1.7 of it (with the
        # stand-in's 25% overlap, the most a 2 x 2 tiling can zoom is 1.75)
        seg = Segmenter(_info(), RedIsCoral(), size, zoom_patch(size, 1.7))
        assert len(seg.tiles()) == 4
        # a tile fits the network's input (its height is the limit: 16:9 tiles, a 2:1 input), so
        # the canvas is 1.7 inputs high
        assert seg.patch[1] == pytest.approx(H_IN, abs=1) and seg.patch[0] <= W_IN
        assert seg.canvas_size[1] == pytest.approx(1.7 * H_IN, abs=1)
    assert len(Segmenter(_info(), RedIsCoral(), (1280, 720), zoom_patch((1280, 720), 1.0)).tiles()) == 1
    with pytest.raises(InputError, match="below 1"):
        zoom_patch((1280, 720), 0.5)


def test_a_patch_larger_than_the_frame_shrinks_keeping_its_aspect():
    from reeffield.segment import fit_patch

    assert fit_patch((5312, 2988), (1920, 1080)) == (1920, 1080)  # 16:9 in 16:9: the whole frame
    assert fit_patch((5312, 2988), (2704, 2028)) == (2704, 1521)  # 2.7K 4:3: full-width 16:9 bands
    assert fit_patch((800, 500), (1280, 720)) == (800, 500)  # a patch that fits stays as it is
    assert fit_patch((1024, 1024), (1280, 720)) == (720, 720)  # square tiles stay square, not 1024x720
    seg = Segmenter(_info((5312, 2988)), RedIsCoral(), (2704, 2028))
    assert len(seg.tiles()) == 2 and seg.patch[0] == seg.canvas_size[0]


@pytest.mark.parametrize("size", [(1280, 720), (1920, 1080), (2704, 1520), (3840, 2160), (5312, 2988)])
def test_a_whole_frame_patch_segments_every_16_9_resolution_alike(size):
    """The shipped net's patch (export.set_patch): a 4K frame is one tile on the same canvas as a
    1080p one (it was 3 x 3 tiles of a quarter of the view with a 1920x1080 patch)."""
    seg = Segmenter(_info((5312, 2988)), RedIsCoral(), size)
    assert len(seg.tiles()) == 1
    assert seg.canvas_size == pytest.approx(Segmenter(_info((5312, 2988)), RedIsCoral(), (1920, 1080)).canvas_size,
                                            abs=1)
