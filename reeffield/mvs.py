"""Multi-view refinement of a frame's network depth with the network's own poses (a depth sweep).

The depth-pose network's depth is most of the map's geometric error, its poses are not
(lab.cover_sources: its depth on the true poses against the true depth on its poses). The
frames a baseline before and after a fused frame see the same seabed from places the poses know,
so they can correct its depth: per pixel, scaled versions ``d * s`` of its network depth are tried
(``s`` on a log grid around 1); the pixel's 3D point at that depth is projected into each neighbour
and the zero-mean normalised cross-correlation (ZNCC) of a window around it scores the match. The
best scale of the mean ZNCC over the neighbours that see the whole window (a parabola through the
best three for a sub-step scale) is kept where the match is sure: textured, well correlated, the
best inside the grid, not at its edge. The kept log-scales are pooled to half resolution and
spread by a Gaussian normalised over them, so the correction is smooth: the network's depth shape
inside a window survives, its slowly varying errors (scale, the tilt of far seabed) go, and
untextured sand between sure pixels follows them. Where no sure pixel is near, the depth is left
as it was. The whole window is scaled alike, so each of its pixels moves with its own network
depth and a window across a colony's edge still compares like with like.

lab.depth_sweep measures it against the true depth; bench.cover_bench measures what it does to
cover (docs/decisions.md, "Code comments' figures").

Frames: gray float32 (H, W) in [0, 1]; depth (H, W) float32 (the map's units, 0 = none);
K 3x3 of those images; poses T_world_cam 4x4 (the contract's convention).
"""

from __future__ import annotations

import math
from collections import deque
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np
from numba import njit

from .refine import gray


@dataclass(frozen=True)
class SweepLevel:
    """One pass of the sweep: at this share of the frame's resolution, scales exp(-range..range)
    in ``steps`` (odd, so the depth as it is is among them), ZNCC over ``window`` pixels a side."""

    resolution: float
    range: float
    steps: int
    window: int


@dataclass(frozen=True)
class SweepSettings:
    """levels: the passes, coarse to fine, each starting from the depth the last one left;
    min_zncc: mean correlation a sure match needs; min_texture: the window's intensity standard
    deviation a sure match needs (gray in [0, 1]; the hazy synthetic seabed has a median of 0.009
    at 320x192); sigma: the spread of the kept log-scales (pixels at half resolution, where every
    pass spreads); support: the spread's weight sum (in sure pixels at the centre) below which the
    correction fades to none.

    Chosen with lab.depth_sweep (docs/decisions.md, "Code comments' figures"): a half-resolution
    pass has a noise floor on true depth as large as the network's whole error on some dives
    (tests/test_mvs.py checks the floors), so the pass runs at full resolution, with as few scales
    and neighbours as matched more of both."""

    levels: tuple[SweepLevel, ...] = (SweepLevel(1.0, 0.25, 11, 7),)
    min_zncc: float = 0.7
    min_texture: float = 0.006
    sigma: float = 3.0
    support: float = 0.05


@njit(cache=True)
def _rotated_points(depth, fx, fy, cx, cy, R, q):
    """q (H, W, 3): each pixel's point at its depth, rotated into a neighbour's axes (R); the
    point at depth * s lands at s * q + t there, so a scale costs a multiply-add per axis."""
    H, W = depth.shape
    for v in range(H):
        for u in range(W):
            d = depth[v, u]
            x = (u - cx) / fx * d
            y = (v - cy) / fy * d
            for k in range(3):
                q[v, u, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * d


@njit(cache=True, fastmath=True)
def _warp(src, ref, depth, q, scale, t, fx, fy, cx, cy, out):
    """Per pixel of the reference: where its point at depth * scale lands in the neighbour
    (q from :func:`_rotated_points`, t the reference -> neighbour translation), the neighbour's
    intensity b there (bilinear), into out (H, W, 4): b, b^2, a*b (a: the reference's intensity)
    and 1 (all 0 where it has no depth or falls outside)."""
    H, W = depth.shape
    for v in range(H):
        for u in range(W):
            Z = scale * q[v, u, 2] + t[2]
            ok = depth[v, u] > 0.0 and Z > 1e-6
            uu = -1.0
            vv = -1.0
            if ok:
                uu = fx * (scale * q[v, u, 0] + t[0]) / Z + cx
                vv = fy * (scale * q[v, u, 1] + t[1]) / Z + cy
            if not (0.0 <= uu < W - 1.0 and 0.0 <= vv < H - 1.0):
                out[v, u, 0] = 0.0
                out[v, u, 1] = 0.0
                out[v, u, 2] = 0.0
                out[v, u, 3] = 0.0
                continue
            x0 = int(uu)
            y0 = int(vv)
            ax = uu - x0
            ay = vv - y0
            top = src[y0, x0] + (src[y0, x0 + 1] - src[y0, x0]) * ax
            bot = src[y0 + 1, x0] + (src[y0 + 1, x0 + 1] - src[y0 + 1, x0]) * ax
            b = top + (bot - top) * ay
            out[v, u, 0] = b
            out[v, u, 1] = b * b
            out[v, u, 2] = ref[v, u] * b
            out[v, u, 3] = 1.0


@njit(cache=True)
def _add_zncc(sums, ma, va, total, count):
    """Add the ZNCC of each window (window means of b, b^2, ab, seen in ``sums`` (H, W, 4); the
    reference's mean and variance ma, va) to total, and 1 to count, where the whole window landed
    inside the neighbour."""
    H, W = ma.shape
    for v in range(H):
        for u in range(W):
            if sums[v, u, 3] < 0.999:
                continue
            mb = sums[v, u, 0]
            vb = max(sums[v, u, 1] - mb * mb, 0.0)
            cov = sums[v, u, 2] - ma[v, u] * mb
            total[v, u] += cov / math.sqrt(va[v, u] * vb + 1e-12)
            count[v, u] += 1.0


@njit(cache=True)
def _pick(score, logs, va, depth, min_zncc, min_var, log_s, sure):
    """Per pixel the best log-scale (a parabola through the best score and its two neighbours for
    the step's fraction) and whether it is sure: inside the grid, correlated, textured, with depth."""
    S, H, W = score.shape
    step = logs[1] - logs[0]
    for v in range(H):
        for u in range(W):
            b = 0
            for h in range(1, S):
                if score[h, v, u] > score[b, v, u]:
                    b = h
            s0 = score[b, v, u]
            log_s[v, u] = logs[b]
            sure[v, u] = False
            if b == 0 or b == S - 1:
                continue
            sm = score[b - 1, v, u]
            sp = score[b + 1, v, u]
            curv = sm - 2.0 * s0 + sp
            if curv < -1e-6:
                log_s[v, u] = logs[b] + min(0.5, max(-0.5, 0.5 * (sm - sp) / curv)) * step
            sure[v, u] = s0 >= min_zncc and va[v, u] >= min_var and depth[v, u] > 0.0


def _box(img: np.ndarray, n: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (n, n), normalize=True, borderType=cv2.BORDER_REFLECT)


def sweep_scales(ref: np.ndarray, depth: np.ndarray, K: np.ndarray, neighbours: list[tuple[np.ndarray, np.ndarray]],
                 level: SweepLevel, settings: SweepSettings = SweepSettings()) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the best log-scale of the depth and whether the match is sure.

    ref, depth: the reference frame's gray image and depth (H, W); neighbours: (gray (H, W),
    T_nb_ref 4x4: reference camera -> neighbour camera). Returns (log_s (H, W) f4, sure (H, W) bool).
    """
    H, W = depth.shape
    n = level.window
    logs = np.linspace(-level.range, level.range, level.steps)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    a = np.ascontiguousarray(ref, np.float32)
    ma = _box(a, n)
    va = np.maximum(_box(a * a, n) - ma * ma, 0.0)
    depth = np.ascontiguousarray(depth, np.float32)
    score = np.empty((level.steps, H, W), np.float32)
    products = np.empty((H, W, 4), np.float32)
    total = np.empty((H, W), np.float32)
    count = np.empty((H, W), np.float32)
    rotated = []
    for img, T in neighbours:
        q = np.empty((H, W, 3), np.float32)
        _rotated_points(depth, fx, fy, cx, cy, np.ascontiguousarray(T[:3, :3], np.float64), q)
        rotated.append((np.ascontiguousarray(img, np.float32), q, np.ascontiguousarray(T[:3, 3], np.float32)))
    for h, ls in enumerate(logs):
        total[:] = 0.0
        count[:] = 0.0
        for img, q, t in rotated:
            _warp(img, a, depth, q, np.float32(math.exp(ls)), t, np.float32(fx), np.float32(fy), np.float32(cx),
                  np.float32(cy), products)
            _add_zncc(_box(products, n), ma, va, total, count)
        score[h] = np.where(count > 0, total / np.maximum(count, 1), -1.0)
    log_s = np.empty((H, W), np.float32)
    sure = np.empty((H, W), np.bool_)
    _pick(score, logs, va, depth, settings.min_zncc, settings.min_texture ** 2, log_s, sure)
    return log_s, sure


def spread(log_s: np.ndarray, weight: np.ndarray, settings: SweepSettings = SweepSettings()) -> np.ndarray:
    """The log-scales (H, W) of sure pixels (``weight`` > 0: 1 for a sure pixel, a share where
    finer pixels were pooled) spread into a smooth field by a Gaussian normalised over them; it
    fades to 0 (no change) where the sure pixels near a pixel weigh less than ``support``."""
    k = (0, 0)
    w = weight.astype(np.float32)
    num = cv2.GaussianBlur(w * log_s, k, settings.sigma, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(w, k, settings.sigma, borderType=cv2.BORDER_REFLECT)
    return (num / np.maximum(den, 1e-6) * np.clip(den / settings.support, 0.0, 1.0)).astype(np.float32)


def refine_depth(ref_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_ref: np.ndarray,
                 neighbours: list[tuple[np.ndarray, np.ndarray]],
                 settings: SweepSettings = SweepSettings()) -> tuple[np.ndarray, float]:
    """The reference frame's depth (H, W) f4 corrected by its neighbours, and the share of its
    pixels with a sure match in the last pass. ref_rgb (H, W, 3) u1; neighbours: (rgb (H, W, 3)
    u1, T_world_cam)."""
    H, W = depth.shape
    half = (W // 2, H // 2)
    ref = gray(ref_rgb)
    pairs = [(gray(rgb), np.linalg.inv(T) @ T_world_ref) for rgb, T in neighbours]
    pyramid = {1.0: (ref, pairs, K)}
    if any(lv.resolution != 1.0 for lv in settings.levels):
        pyramid[0.5] = (_down(ref), [(_down(g), T) for g, T in pairs], _half_K(K))
    current = depth.astype(np.float32)
    sure_share = 0.0
    for level in settings.levels:
        img, nb, Kl = pyramid[level.resolution]
        d = current if level.resolution == 1.0 else cv2.resize(current, half, interpolation=cv2.INTER_NEAREST)
        log_s, sure = sweep_scales(img, d, Kl, nb, level, settings)
        sure_share = float(sure.mean())
        if level.resolution == 1.0:
            # pooled to half resolution, where the spread is cheap (its window is 4x smaller)
            w = cv2.resize(sure.astype(np.float32), half, interpolation=cv2.INTER_AREA)
            log_s = cv2.resize(np.where(sure, log_s, 0).astype(np.float32), half, interpolation=cv2.INTER_AREA)
            log_s = log_s / np.maximum(w, 1e-6)
            sure = w
        field = spread(log_s, sure, settings)
        field = cv2.resize(field, (W, H), interpolation=cv2.INTER_LINEAR)
        current = (current * np.exp(field)).astype(np.float32)
    return current, sure_share


def _down(img: np.ndarray) -> np.ndarray:
    return cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)


def _half_K(K: np.ndarray) -> np.ndarray:
    """Intrinsics of the image at half resolution (pixel centres at integers in both)."""
    Kh = np.array(K, np.float64)
    Kh[0, 0] *= 0.5
    Kh[1, 1] *= 0.5
    Kh[0, 2] = (K[0, 2] + 0.5) * 0.5 - 0.5
    Kh[1, 2] = (K[1, 2] + 0.5) * 0.5 - 0.5
    return Kh


def neighbour_offsets(rate_fps: float, baseline_s: float) -> tuple[int, ...]:
    """Depth-frame offsets of the neighbours a frame is swept against: the frames ``baseline_s``
    before and after it at ``rate_fps`` depth frames a second (at least one frame away)."""
    far = max(1, int(round(baseline_s * rate_fps)))
    return (-far, far)


class DepthSweep:
    """:func:`refine_depth` over a stream of DepthFrames, one at a time: :meth:`push` a frame, get
    the frames that now have every neighbour they will get; :meth:`finish` after the last. The
    ``wanted`` ones have their depth refined against the frames at ``offsets`` (those that exist:
    the first and last frames have neighbours on one side only). Holds back max(offsets) frames,
    so memory stays bounded; ``timer(stage)`` (a context manager, e.g. the pipeline's StageTimer)
    books the sweep's time as "depth_sweep". Between two pushes its state is the frames held
    (:attr:`window`) and how many came in (:attr:`n_in`)."""

    def __init__(self, K: np.ndarray, offsets: tuple[int, ...], wanted: Callable[[object], bool],
                 settings: SweepSettings = SweepSettings(), timer=None):
        self.K, self.offsets, self.wanted, self.settings = K, offsets, wanted, settings
        self.ahead = max(o for o in offsets if o > 0) if any(o > 0 for o in offsets) else 0
        behind = -min(o for o in offsets if o < 0) if any(o < 0 for o in offsets) else 0
        self.window: deque = deque(maxlen=behind + 1 + self.ahead)  # frames i - behind .. i + ahead
        self.n_in = 0
        self._clock = timer or (lambda stage: nullcontext())

    def _emit(self, pos: int):
        window = self.window
        df = window[pos]
        if self.wanted(df):
            nb = [(window[pos + o].rgb, window[pos + o].T_world_cam) for o in self.offsets
                  if 0 <= pos + o < len(window)]
            if nb:
                with self._clock("depth_sweep"):
                    df.depth, _ = refine_depth(df.rgb, df.depth, self.K, df.T_world_cam, nb, self.settings)
        return df

    def push(self, df) -> list:
        self.window.append(df)
        self.n_in += 1
        if self.n_in > self.ahead:
            # the frame ``ahead`` frames back now has every neighbour it will get
            return [self._emit(len(self.window) - 1 - self.ahead)]
        return []

    def finish(self) -> list:
        n = len(self.window)
        return [self._emit(pos) for pos in range(max(0, n - min(self.ahead, self.n_in)), n)]

    def restore(self, window: list, n_in: int) -> None:
        self.window.clear()
        self.window.extend(window)
        self.n_in = int(n_in)

    def run(self, frames: Iterable) -> Iterator:
        """Every frame of ``frames`` (DepthFrames, in order) through the sweep, then :meth:`finish`."""
        for df in frames:
            yield from self.push(df)
        yield from self.finish()


def swept(frames: Iterable, K: np.ndarray, offsets: tuple[int, ...], wanted: Callable[[object], bool],
          settings: SweepSettings = SweepSettings(), timer=None) -> Iterator:
    """:class:`DepthSweep` over an iterable of DepthFrames, in order."""
    return DepthSweep(K, offsets, wanted, settings, timer).run(frames)
