"""Fusion: which pixels of a keyframe go into the TSDF, with what weight, and the fuser that
integrates them and streams finished blocks to the cloud on disk.

A pixel is fused when it has a depth, a class that belongs in the cloud (not water, fish, divers),
lies within ``max_depth_factor`` of the frame's median depth, faces the ray steeply enough
(``min_incidence``) and is not among the frame's most uncertain; beyond the median depth its
weight falls as (median / depth)^p. The settings are ``DepthConfig``'s and ``FusionConfig``'s.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import MapConfig
from .depthpose import DepthFrame
from .timing import StageTimer
from .tsdf import TsdfVolume


def far_pixel_weight(depth: np.ndarray, median: float, power: float) -> np.ndarray:
    """Fusion weight (H, W) f4 of each pixel: 1 up to the frame's median depth, (median / depth)^power
    beyond (1 everywhere when power is 0). A monocular network's depth error grows with depth, so a
    far view of the seabed is worth less than a near one; a weight (not a cut) still fuses far
    seabed that no nearer view saw (a cut at the median lost it: lab.cover_sources, docs/decisions.md)."""
    if power <= 0:
        return np.ones(depth.shape, np.float32)
    # the ratio capped before the power: pixels without depth would overflow it
    return (np.minimum(1.0, median / np.maximum(depth, 1e-9)) ** power).astype(np.float32)


def far_pixel_rules(depth: np.ndarray, valid: np.ndarray, cfg: MapConfig) -> tuple[np.ndarray, np.ndarray]:
    """(valid, weight): ``valid`` (H, W) without the pixels farther than ``max_depth_factor`` x the
    median depth of the valid ones, and each pixel's weight by that median
    (:func:`far_pixel_weight`, power ``depth.far_weight_power``)."""
    if not valid.any():
        return valid, np.ones(depth.shape, np.float32)
    med = float(np.median(depth[valid]))
    valid = valid & (depth < cfg.depth.max_depth_factor * med)
    return valid, far_pixel_weight(depth, med, cfg.depth.far_weight_power)


@lru_cache(maxsize=4)
def _pixel_rays(H: int, W: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H, W, 3) f8 rays (x/z, y/z, 1) of the pixels; one per image size and camera, not per frame."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    ray.flags.writeable = False
    return ray


def incidence(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) f4: |cos| of the angle between each pixel's ray and the surface its depth map shows
    there (the normal from central differences of the back-projected points; 1 where a neighbour
    has no depth, so a frame's border and holes keep their pixels)."""
    H, W = depth.shape
    ray = _pixel_rays(H, W, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    P = ray * depth[..., None]
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1) * np.linalg.norm(ray, axis=-1)
    cos = np.abs(np.sum(n * ray, axis=-1)) / np.maximum(norm, 1e-12)
    ok = depth > 0
    have = np.zeros((H, W), bool)
    have[1:-1, 1:-1] = ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1]
    return np.where(have & (norm > 0), cos, 1.0).astype(np.float32)


def fusion_pixels(df: DepthFrame, labels: np.ndarray, in_cloud: np.ndarray,
                  cfg: MapConfig, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(valid, weight) of the pixels to fuse: a depth, a class that belongs in the cloud, the
    far-pixel rules (:func:`far_pixel_rules`), a surface the ray meets at least as steeply as
    ``depth.min_incidence`` (:func:`incidence`; K: the depth map's intrinsics), and not among the
    most uncertain ``drop_uncertain`` of the frame; weight (H, W) f4 in (0, 1]."""
    valid, weight = far_pixel_rules(df.depth, (df.depth > 0) & in_cloud[labels], cfg)
    if cfg.depth.min_incidence > 0:
        valid &= incidence(df.depth, K) >= cfg.depth.min_incidence
    if cfg.depth.drop_uncertain > 0 and valid.sum() > 10:
        thr = np.quantile(df.uncertainty[valid], 1.0 - cfg.depth.drop_uncertain)
        valid &= df.uncertainty <= thr
    return valid, weight


class Fuser:
    """Masked frames into a TSDF; finalised points stream to ``sink`` (a callable taking Points).

    The voxel size is fixed at the first frame: given, or the frame's median depth times
    ``voxel_per_depth`` (relative units carry no metric voxel size).
    """

    def __init__(self, cfg, sink, timer: StageTimer | None = None):
        self.cfg = cfg
        self.sink = sink
        self.timer = timer or StageTimer()
        self.volume: TsdfVolume | None = None
        self.fused = 0

    def add(self, depth, rgb, labels, prob, uncertainty, K, T_world_cam, valid, weight=None) -> None:
        with self.timer("fusion"):
            if self.volume is None:
                voxel = self.cfg.voxel or float(np.median(depth[valid])) * self.cfg.voxel_per_depth
                self.volume = TsdfVolume(voxel, self.cfg.trunc_voxels * voxel, carve=self.cfg.carve)
            self.volume.integrate(depth, rgb, labels, prob, uncertainty, K, T_world_cam, valid, weight)
            self.fused += 1
            pts = self.volume.finalize(self.cfg.idle_frames) if self.fused % 10 == 0 else None
        if pts is not None:
            with self.timer("writing"):
                self.sink(pts)

    def state(self) -> dict:
        """The fuser between two frames, as a checkpoint tree: its volume and frame count."""
        return {"fused": self.fused, "volume": self.volume.state() if self.volume is not None else None}

    def restore(self, state: dict) -> None:
        self.fused = int(state["fused"])
        self.volume = TsdfVolume.from_state(state["volume"]) if state["volume"] is not None else None

    def close(self) -> None:
        if self.volume is None:
            return
        with self.timer("fusion"):
            rest = self.volume.extract()
        with self.timer("writing"):
            self.sink(rest)


class CloudSamples:
    """What the later stages need to know of the fused cloud, kept as it streams past, in bounded
    memory: a sample of positions (the dominant plane, where there is no gravity to level by), every
    position of the ``keep_classes`` (the transect tape, for its length), and a sample of the
    points' uncertainties (the threshold that drops the most uncertain fraction).

    Positions are in the fusion frame (the first camera's), before levelling and scale.
    """

    UNCERTAINTY_SAMPLE = 2000  # per batch
    POSITION_SAMPLE = 5000  # per batch
    KEPT_PER_CLASS = 2_000_000

    def __init__(self, keep_classes=(), seed: int = 0):
        self.keep_classes = set(keep_classes)
        self.positions = np.zeros((0, 3), np.float32)  # (n, 3) f4, n <= 400,000
        self._uncertainty: list[np.ndarray] = []
        self._kept: dict[int, list[np.ndarray]] = {}
        self._rng = np.random.default_rng(seed)

    def add(self, points) -> None:
        """Take note of one batch of finalised :class:`~reeffield.tsdf.Points`."""
        if not len(points):
            return
        rng = self._rng
        u = points.uncertainty
        if len(u) > self.UNCERTAINTY_SAMPLE:
            u = rng.choice(u, self.UNCERTAINTY_SAMPLE, replace=False)
        self._uncertainty.append(u.astype(np.float32))
        if sum(len(x) for x in self._uncertainty) > 400_000:  # keep the sample bounded
            every = np.concatenate(self._uncertainty)
            self._uncertainty = [rng.choice(every, 200_000, replace=False)]
        xyz = points.xyz
        if len(xyz) > self.POSITION_SAMPLE:
            xyz = xyz[rng.choice(len(xyz), self.POSITION_SAMPLE, replace=False)]
        self.positions = np.concatenate([self.positions, xyz])
        if len(self.positions) > 400_000:
            self.positions = self.positions[rng.choice(len(self.positions), 200_000, replace=False)]
        for cid in self.keep_classes:
            sel = points.xyz[points.label == cid]
            if len(sel):
                bucket = self._kept.setdefault(cid, [])
                if sum(len(b) for b in bucket) < self.KEPT_PER_CLASS:
                    bucket.append(sel.copy())

    def state(self) -> dict:
        """What was noted so far, with the sampler's random state, as a checkpoint tree."""
        return {"positions": self.positions, "uncertainty": list(self._uncertainty),
                "kept": [[cid, list(parts)] for cid, parts in sorted(self._kept.items())],
                "rng": self._rng.bit_generator.state}

    def restore(self, state: dict) -> None:
        self.positions = np.asarray(state["positions"], np.float32)
        self._uncertainty = list(state["uncertainty"])
        self._kept = {int(cid): list(parts) for cid, parts in state["kept"]}
        self._rng.bit_generator.state = state["rng"]

    def drop_threshold(self, fraction: float) -> float:
        """The uncertainty above which the ``fraction`` most uncertain points lie (inf: keep all)."""
        if not self._uncertainty or fraction <= 0:
            return float("inf")
        return float(np.quantile(np.concatenate(self._uncertainty), 1.0 - fraction))

    def class_points(self, cid: int) -> np.ndarray:
        """(n, 3) f4 positions of class ``cid`` (one of ``keep_classes``) in the fusion frame."""
        parts = self._kept.get(cid, [])
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
