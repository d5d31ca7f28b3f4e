"""Sliding-window depth and ego-motion with a depthpose model (DESIGN.md contract).

Windows of N frames advance by ``stride`` frames (default N-1: consecutive windows share one
frame, whose two estimates tie the windows' scales together). Poses are chained:
``T_world_cam[k+1] = T_world_cam[k] @ pose[k]``, world = the first camera.

Per-pixel uncertainty (higher = less trusted): the model's own ``uncertainty`` output when it has
one, plus the spread of the repeated estimates of a pixel where windows overlap; a model without
an uncertainty output gets the spread alone, or, where a frame has one estimate, the geometric
inconsistency of its depth with the next frame's. All of these are relative depth errors; a
DepthFrame carries them times depth / the frame's median depth, i.e. the expected error of the
point's position in units of the scene's depth. A point's place in the map is off by its relative
error times its distance, so this is what ranks pixels for fusion: a relative ranking keeps the
far, oblique part of each frame (low relative error, large metric error) and drops the close-up
part. On the synthetic dives it was measured on, the cloud lies nearer the seabed and the cover is
closer with it (docs/decisions.md, "Code comments' figures").
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

import numpy as np

from .models import ModelInfo
from .refine import gray, refine_pose

log = logging.getLogger("reeffield")


@dataclass
class DepthFrame:
    """One frame after depth/pose: model-size RGB (H, W, 3) u1, depth (H, W) f4 (model units),
    uncertainty (H, W) f4, T_world_cam 4x4 f8, plus whatever the caller attached (payload)."""

    index: int
    t: float
    rgb: np.ndarray
    depth: np.ndarray
    uncertainty: np.ndarray
    T_world_cam: np.ndarray
    payload: Any = None


@dataclass
class _Pending:
    index: int
    t: float
    rgb: np.ndarray
    payload: Any
    depths: list
    uncs: list
    T: np.ndarray | None = None


def _spread(depths: list[np.ndarray]) -> np.ndarray:
    if len(depths) < 2:
        return np.zeros_like(depths[0])
    d = np.stack(depths)
    return (d.max(0) - d.min(0)) / np.maximum(d.mean(0), 1e-6)


class DepthPoseEstimator:
    """Feed frames (index, t, rgb at the model's input size, payload); get DepthFrames in order:
    :meth:`run` over an iterable, or :meth:`push` one frame at a time and :meth:`finish`; between
    two pushes its whole state is :meth:`state` (a long map's checkpoint)."""

    def __init__(self, info: ModelInfo, session, stride: int | None = None, align_scale: bool | None = None,
                 K: np.ndarray | None = None, refine: bool = False):
        """K: intrinsics of the frames fed (default: the model's own); refine: polish each pair's
        pose by photometric alignment with the predicted depth (reeffield.refine)."""
        self.info = info
        self.K = np.asarray(K, np.float64) if K is not None else None
        self.refine = refine
        self.session = session
        self.N = info.window
        self.stride = stride or (self.N - 1)
        if not 1 <= self.stride <= self.N - 1:
            raise ValueError(f"stride must be in 1..{self.N - 1}")
        self.has_unc = "uncertainty" in info.outputs
        # relative depth drifts in scale between windows; tie them through the shared frames
        self.align_scale = (info.depth_units == "relative") if align_scale is None else align_scale
        self.windows_run = 0
        self.scales: list[float] = []
        self._buf: list[_Pending] = []  # frames not yet emitted (plus the shared ones), in order
        self._history: deque[_Pending] = deque(maxlen=self.N)  # the last N frames, emitted or not

    def _infer(self, rgbs: list[np.ndarray]):
        x = np.stack(rgbs)[None]
        names = ["depth", "pose"] + (["uncertainty"] if self.has_unc else [])
        out = self.session.run(names, {"frames": x})
        self.windows_run += 1
        depth, pose = out[0][0], out[1][0].astype(np.float64)
        unc = out[2][0] if self.has_unc else None
        return depth, pose, unc

    def run(self, frames: Iterable[tuple[int, float, np.ndarray, Any]]) -> Iterator[DepthFrame]:
        """DepthFrames of ``frames`` (index, t, rgb, payload), in order: :meth:`push` each, then
        :meth:`finish`."""
        self._buf, self._history = [], deque(maxlen=self.N)
        for index, t, rgb, payload in frames:
            yield from self.push(index, t, rgb, payload)
        yield from self.finish()

    def push(self, index: int, t: float, rgb: np.ndarray, payload: Any = None) -> list[DepthFrame]:
        """Take the next frame; returns the frames it completes (none until a window is full)."""
        N, S = self.N, self.stride
        keep = N - S  # frames a window shares with the next
        p = _Pending(index, t, rgb, payload, [], [])
        self._buf.append(p)
        self._history.append(p)
        if len(self._buf) < N:
            return []
        buf = self._buf
        self._window(buf, n_real=N)
        out = [self._emit(buf[i], buf[i + 1]) for i in range(N - keep)]
        self._buf = buf[N - keep:]
        return out

    def finish(self) -> list[DepthFrame]:
        """After the last frame: the frames still held back."""
        buf, history, N = self._buf, self._history, self.N
        self._buf = []
        if not buf:
            return []
        if self.windows_run == 0:
            if len(buf) < 2:
                return []  # a clip too short to estimate motion
            self._window(buf + [buf[-1]] * (N - len(buf)), n_real=len(buf))
        elif any(not p.depths for p in buf):
            # a last window that ends at the final frame, reaching back over emitted frames
            self._window(list(history), n_real=len(history))
        return [self._emit(p, buf[i + 1] if i + 1 < len(buf) else None) for i, p in enumerate(buf)]

    def state(self, payload_state=lambda payload: payload) -> dict:
        """What the estimator holds between two pushes, as a checkpoint tree (reeffield.checkpoint);
        ``payload_state`` turns a frame's payload into one."""
        history = list(self._history)
        n_buf = len(self._buf)
        if any(a is not b for a, b in zip(history[len(history) - n_buf:], self._buf)) or n_buf > len(history):
            raise AssertionError("the frames held back are not the last ones taken")
        return {"windows_run": self.windows_run, "scales": list(self.scales), "n_buf": n_buf,
                "history": [{"index": p.index, "t": p.t, "rgb": p.rgb, "payload": payload_state(p.payload),
                             "depths": list(p.depths), "uncs": list(p.uncs), "T": p.T} for p in history]}

    def restore(self, state: dict, payload_from_state=lambda tree: tree) -> None:
        """Continue from a :meth:`state` (on an estimator made with the same model and settings)."""
        self.windows_run = int(state["windows_run"])
        self.scales = [float(x) for x in state["scales"]]
        history = [_Pending(int(p["index"]), float(p["t"]), p["rgb"], payload_from_state(p["payload"]),
                            list(p["depths"]), list(p["uncs"]), p["T"]) for p in state["history"]]
        self._history = deque(history, maxlen=self.N)
        n_buf = int(state["n_buf"])
        self._buf = history[len(history) - n_buf:] if n_buf else []

    def _window(self, win: list[_Pending], n_real: int) -> None:
        """Run one window; give its frames depth estimates and (where missing) poses."""
        depth, pose, unc = self._infer([p.rgb for p in win])
        if win[0].T is None and self.windows_run == 1:
            win[0].T = np.eye(4)  # world = the first camera
        anchor = next(i for i, p in enumerate(win[:n_real]) if p.T is not None)
        scale = 1.0
        if self.align_scale and win[anchor].depths:
            prev, cur = win[anchor].depths[0], depth[anchor]
            ok = (prev > 0) & (cur > 0)
            if ok.sum() > 100:
                scale = float(np.median(prev[ok] / cur[ok]))
        self.scales.append(scale)
        depth = depth * scale
        pose = pose.copy()
        pose[:, :3, 3] *= scale
        if self.refine:
            images = [gray(p.rgb) for p in win[:n_real]]
            for i in range(n_real - 1):
                pose[i] = refine_pose(images[i], images[i + 1], depth[i], self._K(), pose[i])
        for i in range(anchor, n_real - 1):
            if win[i + 1].T is None:
                win[i + 1].T = win[i].T @ pose[i]
        for i in range(anchor - 1, -1, -1):
            if win[i].T is None:
                win[i].T = win[i + 1].T @ np.linalg.inv(pose[i])
        for i in range(n_real):
            win[i].depths.append(depth[i])
            win[i].uncs.append(unc[i] if unc is not None else None)

    def _emit(self, p: _Pending, nxt: _Pending | None) -> DepthFrame:
        depth = np.mean(p.depths, axis=0).astype(np.float32) if len(p.depths) > 1 else p.depths[0]
        spread = _spread(p.depths)
        if self.has_unc:
            unc = np.mean([u for u in p.uncs if u is not None], axis=0) + spread
        elif len(p.depths) > 1:
            unc = spread
        elif nxt is not None and nxt.depths and nxt.T is not None:
            unc = geometric_residual(depth, nxt.depths[0], np.linalg.inv(p.T) @ nxt.T, self._K())
        else:
            unc = np.zeros_like(depth)
        return DepthFrame(p.index, p.t, p.rgb, depth, in_scene_units(unc, depth), p.T, p.payload)

    def _K(self) -> np.ndarray:
        if self.K is not None:
            return self.K
        i = self.info.metadata["reeffield.intrinsics"]
        return np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1.0]])


def in_scene_units(relative_error: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Relative depth error (H, W) -> expected error of the point in units of the frame's median
    depth: relative_error * depth / median(depth > 0). Free of the model's depth scale, so one
    quantisation range (TSDF) and one ranking rule fit every model."""
    ok = depth > 0
    med = float(np.median(depth[ok])) if ok.any() else 1.0
    return (relative_error * (depth / max(med, 1e-12))).astype(np.float32)


def geometric_residual(depth_a: np.ndarray, depth_b: np.ndarray, T_a_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """|z of a's points seen from b - b's depth there| / sum, per pixel of a (0 where unseen).
    T_a_b maps b's camera points into a's frame."""
    H, W = depth_a.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x = (u - K[0, 2]) / K[0, 0] * depth_a
    y = (v - K[1, 2]) / K[1, 1] * depth_a
    pts = np.stack([x, y, depth_a], -1).reshape(-1, 3)
    T_b_a = np.linalg.inv(T_a_b)
    pb = pts @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    z = pb[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = np.round(K[0, 0] * pb[:, 0] / z + K[0, 2]).astype(np.int64)
        vb = np.round(K[1, 1] * pb[:, 1] / z + K[1, 2]).astype(np.int64)
    ok = (z > 1e-6) & (ub >= 0) & (vb >= 0) & (ub < W) & (vb < H)
    out = np.zeros(H * W, np.float32)
    db = depth_b[vb[ok], ub[ok]]
    out[ok] = np.abs(z[ok] - db) / np.maximum(z[ok] + db, 1e-6)
    return out.reshape(H, W)
