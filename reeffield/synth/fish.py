"""Fish: ellipsoids circling over the reef, the moving occluders a mapper must mask out.

Fish are seeded per 10 m segment of the transect, so a dive of any length only ever considers the
fish of the segments near the camera.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from .render import FISH_COLORS

SEGMENT_M = 10.0
FISH_COLUMNS = 17  # centre (3), rotation world<-fish (9, row-major), semi-axes (3), pattern, phase


class FishSchool:
    def __init__(self, seed: int, per_10m: float, ground_fn):
        self.seed = seed
        self.per_10m = per_10m
        self.ground = ground_fn  # (x, y) -> seabed height, for the swimming depth
        self._cache: dict[int, np.ndarray] = {}

    def _segment(self, k: int) -> np.ndarray:
        """Parameters of the fish homed in segment k: (n, 10)."""
        if k not in self._cache:
            rng = np.random.default_rng([self.seed, 11, k + 1_000_000])
            n = rng.poisson(self.per_10m) if self.per_10m > 0 else 0
            hx = (k + rng.uniform(0, 1, n)) * SEGMENT_M
            hy = rng.uniform(-3.0, 3.0, n)
            hz = np.array([self.ground(a, b) for a, b in zip(hx, hy)]) + rng.uniform(0.4, 2.0, n)
            radius = rng.uniform(0.6, 2.5, n)
            speed = rng.uniform(0.2, 0.7, n) * rng.choice([-1.0, 1.0], n)
            length = rng.uniform(0.06, 0.2, n)
            pattern = rng.integers(0, len(FISH_COLORS), n)
            phase = rng.uniform(0, 2 * np.pi, n)
            self._cache[k] = np.stack([hx, hy, hz, radius, speed, length, pattern, phase,
                                       rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.5, n)], axis=1)
            if len(self._cache) > 64:
                self._cache.pop(next(iter(self._cache)))
        return self._cache[k]

    def at(self, t: float, x_center: float, reach_m: float = 16.0) -> np.ndarray:
        """Fish table (F, 17) float64 at time t for the segments within reach of x_center."""
        rows = []
        k0 = int(math.floor((x_center - reach_m) / SEGMENT_M))
        k1 = int(math.floor((x_center + reach_m) / SEGMENT_M))
        for k in range(k0, k1 + 1):
            for hx, hy, hz, r, v, ln, pat, ph, ang0, wob in self._segment(k):
                ang = ang0 + v / r * t
                cx = hx + r * math.cos(ang)
                cy = hy + r * math.sin(ang)
                cz = hz + 0.15 * math.sin(wob * t + ph)
                # heading = tangent of the circle (sign of v), body axis = fish x
                hd = np.array([-math.sin(ang), math.cos(ang), 0.0]) * math.copysign(1.0, v)
                side = np.array([-hd[1], hd[0], 0.0])
                up = np.array([0.0, 0.0, 1.0])
                R = np.stack([hd, side, up], axis=1)  # columns: fish axes in world
                rows.append([cx, cy, cz, *R.ravel(), ln, 0.3 * ln, 0.42 * ln, pat, ph])
        if not rows:
            return np.zeros((0, FISH_COLUMNS))
        return np.asarray(rows, dtype=np.float64)


def screen_boxes(fish: np.ndarray, T_world_cam: np.ndarray, camera: Camera) -> np.ndarray:
    """Conservative pixel boxes (F, 4) int32 [u0, v0, u1, v1] of each fish (empty box if unseen)."""
    boxes = np.zeros((len(fish), 4), np.int32)
    boxes[:, 0] = 1
    boxes[:, 1] = 1
    if not len(fish):
        return boxes
    R = T_world_cam[:3, :3]
    c = (fish[:, :3] - T_world_cam[:3, 3]) @ R  # camera-frame centres
    radius = fish[:, 12]
    W, H = camera.width, camera.height
    for i in range(len(fish)):
        z = c[i, 2]
        if z <= radius[i] * 1.05:
            if np.linalg.norm(c[i]) < radius[i] * 1.5 or z > -radius[i]:
                boxes[i] = (0, 0, W - 1, H - 1)  # very close: test every pixel
            continue
        uv = camera.project(c[i:i + 1])[0]
        # the distortion stretches the image by at most this factor near the corners
        stretch = 1.0 + 3.0 * (abs(camera.k1) + abs(camera.k2))
        rpx = stretch * max(camera.fx, camera.fy) * radius[i] / (z - radius[i]) + 2
        if not np.all(np.isfinite(uv)):
            continue
        u0, v0 = max(0.0, uv[0] - rpx), max(0.0, uv[1] - rpx)
        u1, v1 = min(W - 1.0, uv[0] + rpx + 1), min(H - 1.0, uv[1] + rpx + 1)
        if u0 <= u1 and v0 <= v1:
            boxes[i] = (int(u0), int(v0), int(u1), int(v1))
    return boxes
