"""Tiled benthic segmentation with probability averaging (DESIGN.md contract).

The frame (already undistorted) is cut into overlapping patches of the model's source patch size
(``reeffield.patch``, in pixels of the full frame; shrunk to fit, keeping its aspect, in a frame
smaller than it), each patch is resized to the network input,
and the softmax probabilities are resized back and averaged where patches overlap. Work happens on
a canvas scaled so that a patch is about the network's input size, so a full-HD frame is never
processed at full resolution.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import FrameAdapter
from .errors import InputError, ModelError
from .models import ModelInfo


def zoom_patch(frame_size: tuple[int, int], zoom: float | None,
               patch: tuple[int, int] | None = None) -> tuple[int, int] | None:
    """The source patch (W, H) of tiles of 1/zoom of the frame (``segment.zoom``); without a zoom,
    ``patch`` as given (None: the model's own)."""
    if zoom is None:
        return patch
    if not zoom >= 1:
        raise InputError(f"segmentation zoom {zoom} is below 1", "give --seg-zoom 1 (the whole frame in one tile) or more")
    W, H = frame_size
    return max(1, int(round(W / zoom))), max(1, int(round(H / zoom)))


def fit_patch(patch, frame_size: tuple[int, int]) -> tuple[int, int]:
    """The source patch (W, H) shrunk, keeping its aspect, until it fits the frame: a network sees
    its tiles with the proportions it was trained on, also in a frame smaller than its patch or of
    another shape (a 4:3 frame is cut into 16:9 tiles, not squeezed into one)."""
    pw, ph = int(patch[0]), int(patch[1])
    W, H = frame_size
    s = min(1.0, W / pw, H / ph)
    return min(W, max(1, int(round(pw * s)))), min(H, max(1, int(round(ph * s))))


def tile_starts(length: int, patch: int, overlap: float) -> list[int]:
    """Start offsets of patches of size ``patch`` covering [0, length) with at least ``overlap``
    (fraction) overlap; the last patch ends exactly at ``length``."""
    if patch >= length:
        return [0]
    step = max(1, int(patch * (1.0 - overlap)))
    n = int(math.ceil((length - patch) / step)) + 1
    if n == 1:
        return [0]
    return [int(round(i * (length - patch) / (n - 1))) for i in range(n)]


@dataclass
class Segmentation:
    """labels (H, W) u1 class ids; prob (H, W) f4 the probability of that class."""

    labels: np.ndarray
    prob: np.ndarray


class Segmenter:
    """Segments undistorted frames of one size (``frame_size`` = video W, H).

    ``canvas_size`` is the size frames should be handed in at: the full frame scaled so that one
    source patch is at most the network's input. ``__call__`` tiles that canvas.
    """

    def __init__(self, info: ModelInfo, session, frame_size: tuple[int, int], patch: tuple[int, int] | None = None,
                 overlap: float | None = None, batch: int = 4, flip: bool = False):
        self.info = info
        # flip: also segment each patch mirrored left-right and average the two (test-time
        # augmentation; the network was trained with flips, so both views are in distribution)
        self.flip = flip
        self.session = session
        self.input_size = info.input_size
        W, H = frame_size
        pw, ph = fit_patch(patch or info.metadata["reeffield.patch"], frame_size)
        self.overlap = float(info.metadata["reeffield.overlap"] if overlap is None else overlap)
        iw, ih = self.input_size
        scale = min(1.0, iw / pw, ih / ph)
        self.canvas_size = (max(1, int(round(W * scale))), max(1, int(round(H * scale))))
        self.patch = (min(self.canvas_size[0], int(round(pw * scale))), min(self.canvas_size[1], int(round(ph * scale))))
        self.ids = info.classes.ids
        self.batch = batch
        self.calls = 0
        self.seconds = 0.0  # spent in __call__, in whichever thread calls it

    @property
    def calls_per_frame(self) -> int:
        """Network calls one frame takes (its tiles in batches)."""
        return -(-len(self.tiles()) // self.batch)

    def tiles(self) -> list[tuple[int, int]]:
        cw, ch = self.canvas_size
        return [(x, y) for y in tile_starts(ch, self.patch[1], self.overlap)
                for x in tile_starts(cw, self.patch[0], self.overlap)]

    def probabilities(self, canvas: np.ndarray) -> np.ndarray:
        """Canvas RGB (ch, cw, 3) u1 -> probabilities (C, ch, cw), averaged where tiles overlap."""
        ch, cw = canvas.shape[:2]
        if (cw, ch) != self.canvas_size:
            raise ValueError(f"canvas is {cw}x{ch}, expected {self.canvas_size}")
        pw, ph = self.patch
        iw, ih = self.input_size
        C = len(self.ids)
        acc = np.zeros((C, ch, cw), np.float32)
        cnt = np.zeros((ch, cw), np.float32)
        boxes = self.tiles()
        for b0 in range(0, len(boxes), self.batch):
            chunk = boxes[b0:b0 + self.batch]
            x = np.stack([cv2.resize(canvas[y:y + ph, x0:x0 + pw], (iw, ih), interpolation=cv2.INTER_LINEAR)
                          for x0, y in chunk])
            probs = self._run(x)
            for (x0, y), p in zip(chunk, probs):
                back = cv2.resize(p.transpose(1, 2, 0), (pw, ph), interpolation=cv2.INTER_LINEAR)
                acc[:, y:y + ph, x0:x0 + pw] += back.reshape(ph, pw, C).transpose(2, 0, 1)
                cnt[y:y + ph, x0:x0 + pw] += 1.0
        return acc / cnt[None]

    def _run(self, x: np.ndarray) -> np.ndarray:
        """Network inputs (B, ih, iw, 3) u1 -> probabilities (B, C, ih, iw), one session call
        (with ``flip``, the mirrored copies ride in the same batch and are averaged back in)."""
        B = len(x)
        if self.flip:
            x = np.concatenate([x, x[:, :, ::-1]])
        probs = self.session.run(["probs"], {"image": np.ascontiguousarray(x)})[0]
        self.calls += 1
        if probs.ndim != 4 or probs.shape[:2] != (len(x), len(self.ids)):
            # a graph whose channel count is symbolic passes the load-time check; the first call tells
            raise ModelError(f"{self.info.path.name} gives probabilities of shape {list(probs.shape)} for "
                             f"{len(x)} images, but its class table has {len(self.ids)} classes",
                             "export it with export/onnx_export.py (see docs/model-contract.md)")
        if self.flip:
            probs = 0.5 * (probs[:B] + probs[B:, :, :, ::-1])
        return probs

    def __call__(self, canvas: np.ndarray, out_size: tuple[int, int]) -> Segmentation:
        """Labels and probabilities at ``out_size`` (W, H), e.g. the depth map's size."""
        start = time.perf_counter()
        try:
            return self._segment(canvas, out_size)
        finally:
            self.seconds += time.perf_counter() - start

    def _segment(self, canvas: np.ndarray, out_size: tuple[int, int]) -> Segmentation:
        probs = self.probabilities_at(canvas, out_size)
        best = probs.argmax(0)
        return Segmentation(self.ids[best], np.take_along_axis(probs, best[None], 0)[0].astype(np.float32))

    def probabilities_at(self, canvas: np.ndarray, out_size: tuple[int, int]) -> np.ndarray:
        """Canvas RGB (ch, cw, 3) u1 -> probabilities (C, H, W) f4 at ``out_size`` (W, H): what the
        labels are the argmax of (tiles averaged, flip-averaged where ``flip``)."""
        W, H = out_size
        if len(self.tiles()) == 1:
            # one tile (the fast and balanced presets): straight from the network's output to
            # out_size, one interpolation instead of two and no accumulation buffers
            iw, ih = self.input_size
            probs = self._run(cv2.resize(canvas, (iw, ih), interpolation=cv2.INTER_LINEAR)[None])[0]
        else:
            probs = self.probabilities(canvas)
        if probs.shape[1:] != (H, W):
            probs = cv2.resize(probs.transpose(1, 2, 0), (W, H), interpolation=cv2.INTER_LINEAR)
            probs = probs.reshape(H, W, -1).transpose(2, 0, 1)
        return probs


def map_segmenter(info: ModelInfo, session, camera, cfg) -> tuple[Segmenter, FrameAdapter]:
    """The Segmenter and the FrameAdapter that feeds it, as ``reeffield map`` segments frames of
    ``camera`` (the video's own, distorted or not) with a ``SegmentConfig`` ``cfg`` (zoom, patch,
    overlap, flip). Everything that scores or labels frames "as the map does" builds them here."""
    frame_size = (camera.width, camera.height)
    patch = zoom_patch(frame_size, cfg.zoom, cfg.patch)
    segmenter = Segmenter(info, session, frame_size, patch, cfg.overlap, flip=cfg.flip)
    return segmenter, FrameAdapter(camera, segmenter.canvas_size)
