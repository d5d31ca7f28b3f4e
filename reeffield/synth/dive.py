"""Render a whole synthetic dive and write it with its ground truth (``reeffield synth``).

Output folder (written to a temporary sibling and renamed at the end, so a failed run leaves
nothing half-written):

    dive.mp4                 the video (H.264 through PyAV's libx264, or MPEG-4 Part 2)
    scene.json               every parameter, the seed and the reeffield version
    gt/intrinsics.json       the camera at the video size (K, RADIAL distortion k1 k2)
    gt/trajectory.txt        TUM, T_world_cam, metres, seconds
    gt/gravity.csv           frame, t, gx, gy, gz: unit gravity in the camera frame
    gt/depth/NNNNNN.tiff     float32 z-depth in metres, 0 = open water (every ``gt_every`` frame)
    gt/labels/NNNNNN.png     uint8 Coralscapes class ids (same frames)
    gt/cover.csv             true cover of the surveyed corridor, top-down from the class map
    gt/markers.json          ground markers: ids, centres, corners, measured pairwise distances
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .. import __version__
from .. import classes as C
from ..camera import Camera, profile
from ..errors import InputError, OutputError
from ..io.atomic import atomic_dir
from ..cover import cover_rows
from ..io.cover_csv import format_cover
from ..io.trajectory import tum_line
from . import gpmf
from .fish import FishSchool, screen_boxes
from .path import CameraPath, PathParams, gravity_in_camera
from .render import Optics, heights_at, render_frame
from .world import Layout, SceneParams, TilePool, colony_free, ground, tape_y

Progress = Callable[[int, int], None]

LENSES = ("hero10", "pinhole")


@dataclass(frozen=True)
class DiveSpec:
    """All options of a synthetic dive (echoed into scene.json)."""

    seed: int = 0
    width: int = 1280
    height: int = 720
    fps: float = 30.0
    duration_s: float = 20.0
    length_m: float | None = None  # if given, the dive lasts until the diver has covered it
    corridor_width_m: float = 2.0
    lens: str = "hero10"  # GoPro HERO10 Linear in housing (radial distortion) or plain pinhole
    gt_every: int = 5  # write depth and labels for every k-th frame
    fish_per_10m: float = 4.0
    markers: int = 10
    marker_side_m: float = 0.15
    codec: str = "h264"  # h264 (ffmpeg libx264) or mp4v (OpenCV)
    crf: int = 18
    telemetry: bool = True  # embed a GoPro-style gpmd track (GRAV, ACCL) and udta camera info
    scene: SceneParams = field(default_factory=SceneParams)
    path: PathParams = field(default_factory=PathParams)
    optics: Optics = field(default_factory=Optics)

    def camera(self) -> Camera:
        if self.lens == "hero10":
            return profile("hero10-linear-housing").scaled(self.width, self.height)
        rect = profile("hero10-linear-housing-rectified").scaled(self.width, self.height)
        return replace(rect, name="pinhole")


def validate(spec: DiveSpec) -> None:
    """One clear InputError for the first bad option."""
    checks = [
        (spec.width >= 16 and spec.height >= 16, f"video size {spec.width}x{spec.height} is too small", "use at least 16x16, e.g. --size 608x352"),
        (spec.width % 2 == 0 and spec.height % 2 == 0, f"video size {spec.width}x{spec.height} has an odd side", "H.264 needs even sizes, e.g. --size 608x352"),
        (spec.fps > 0, f"fps must be positive (got {spec.fps})", "use e.g. --fps 30"),
        (spec.duration_s > 0, f"duration must be positive (got {spec.duration_s} s)", "use e.g. --duration 20"),
        (spec.length_m is None or spec.length_m > 0, f"length must be positive (got {spec.length_m} m)", "use e.g. --length 25"),
        (spec.corridor_width_m > 0, f"corridor width must be positive (got {spec.corridor_width_m} m)", "use e.g. --width 2"),
        (spec.gt_every >= 1, f"--gt-every must be at least 1 (got {spec.gt_every})", "1 writes ground truth for every frame"),
        (spec.fish_per_10m >= 0, f"fish count must not be negative (got {spec.fish_per_10m})", "use 0 for no fish"),
        (spec.markers >= 0, f"marker count must not be negative (got {spec.markers})", "use 0 for no markers"),
        (spec.marker_side_m > 0, f"marker side must be positive (got {spec.marker_side_m} m)", "use e.g. 0.15"),
        (spec.lens in LENSES, f"unknown lens '{spec.lens}'", f"use one of: {', '.join(LENSES)}"),
        (spec.codec in ("h264", "mp4v"), f"unknown codec '{spec.codec}'", "use h264 or mp4v"),
        (0.05 <= spec.path.speed_mps <= 3.0, f"speed {spec.path.speed_mps} m/s is outside 0.05–3", "divers swim 0.2–0.6 m/s"),
        (0.3 <= spec.path.altitude_m <= 20.0, f"altitude {spec.path.altitude_m} m is outside 0.3–20", "transects are filmed from 1–5 m"),
        (-89.0 <= spec.path.pitch_deg <= 10.0, f"pitch {spec.path.pitch_deg}° is outside -89–10", "negative looks down, e.g. --pitch -25"),
        (spec.optics.turbidity >= 0, f"turbidity must not be negative (got {spec.optics.turbidity})", "0 = clear water, 1 = default, 3 = murky"),
    ]
    for ok, message, hint in checks:
        if not ok:
            raise InputError(message, hint)


def parse_size(text: str) -> tuple[int, int]:
    """'608x352' -> (608, 352)."""
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise InputError(f"unknown size format '{text}'", "give WIDTHxHEIGHT, e.g. 608x352 or 1920x1080") from None
    if w <= 0 or h <= 0:
        raise InputError(f"size '{text}' must be positive", "give WIDTHxHEIGHT, e.g. 608x352")
    return w, h


class Dive:
    """A synthetic dive: the scene, the layout on it, the camera path and the camera. Pure: every
    frame can be rendered independently, in any order."""

    def __init__(self, spec: DiveSpec):
        validate(spec)
        self.spec = spec
        self.camera = spec.camera()
        self.scene = replace(spec.scene, seed=spec.seed) if spec.scene.seed != spec.seed else spec.scene
        self.path = CameraPath(replace(spec.path, seed=spec.seed), self.scene.seed, self.scene.relief_m)
        self.duration_s = self._duration()
        self.n_frames = max(1, int(round(self.duration_s * spec.fps)))
        self.corridor = self._corridor()
        self.layout = self._layout()
        self.pool = TilePool(self.scene, self.layout)
        self.P = self.scene.as_array()
        self.fish = FishSchool(spec.seed, spec.fish_per_10m, lambda x, y: ground(x, y, self.scene.seed, self.P)[0])
        self.optics_array = spec.optics.as_array(self.scene.water_depth_m)
        self.rays = self.camera.pixel_rays()
        self.marker_bits = _aruco_bits(self.layout.marker_array()[:, 0].astype(int))
        self._last_view = None

    # --- geometry of the survey --------------------------------------------------------------
    def _duration(self) -> float:
        if self.spec.length_m is None:
            return self.spec.duration_s
        lo, hi = 0.0, self.spec.length_m / self.spec.path.speed_mps * 2 + 10
        for _ in range(60):  # bisection on the monotonic distance travelled
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.path.x(mid) < self.spec.length_m else (lo, mid)
        return hi

    def _near_offset(self) -> float:
        """How far ahead of the diver the bottom edge of the view meets the seabed (nominal)."""
        rect = self.camera.rectified()
        half_vfov = math.atan((rect.height / 2) / rect.fy)
        down = max(math.radians(5.0), -math.radians(self.spec.path.pitch_deg) + half_vfov)
        return self.spec.path.altitude_m / math.tan(min(down, math.radians(89.0)))

    def _strip(self) -> tuple[float, float]:
        """x range of the strip the bottom edge of the view sweeps over (nominal): the tape's."""
        near = self._near_offset()
        return self.path.x(0.0) + near, self.path.x(self.duration_s) + near

    def _full_width_start(self, x_from: float) -> float:
        """The first x >= x_from at which the first frame's view holds the corridor's whole width.

        The view's footprint on the seabed is a trapezoid, narrowest at the bottom edge of the
        image: just past the bottom edge's line, the corners of the corridor are outside the first
        frame and, the diver swimming on, are never filmed. Seabed without colonies, 1 cm steps."""
        rect = self.camera.rectified()
        T = self.path.pose(0.0)
        w = self.spec.corridor_width_m
        ys = np.linspace(-w / 2, w / 2, 41)
        xs = x_from + 0.01 * np.arange(300)
        P = self.scene.as_array()
        X, Y = np.meshgrid(xs, ys)
        Z = np.array([ground(float(x), float(y), self.scene.seed, P)[0] for x, y in zip(X.ravel(), Y.ravel())])
        pc = (np.stack([X.ravel(), Y.ravel(), Z], 1) - T[:3, 3]) @ T[:3, :3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = rect.project(pc)
        inside = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= rect.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= rect.height - 1)
        full = inside.reshape(X.shape).all(axis=0)
        return float(xs[np.argmax(full)]) if full.any() else float(xs[-1])

    def _corridor(self) -> dict:
        x0, x1 = self._strip()
        x0 = self._full_width_start(x0)
        w = self.spec.corridor_width_m
        return {"x0": x0, "x1": max(x1, x0 + 0.1), "y0": -w / 2, "y1": w / 2, "frame": "world",
                "note": "the strip the bottom edge of the view sweeps over, as wide as the survey corridor, "
                        "from where the first frame holds its whole width"}

    def _layout(self) -> Layout:
        spec = self.spec
        rng = np.random.default_rng([spec.seed, 5])
        # the tape and the markers lie along the strip the bottom edge of the view sweeps over, so
        # the whole transect is in view
        x0, x1 = self._strip()
        c = {"x0": x0, "x1": x1, "y0": -spec.corridor_width_m / 2, "y1": spec.corridor_width_m / 2}
        tape = (c["x0"], c["x1"])
        plate_half = spec.marker_side_m * 4.0 / 6.0
        rows = []
        length = max(c["x1"] - c["x0"], 0.1)
        mean_step = min(0.9, length / max(spec.markers, 1))
        x = c["x0"] + 0.2 * mean_step
        P = self.scene.as_array()
        for i in range(spec.markers):
            # a diver drops a marker on open ground beside the tape, not on a colony nor on another
            # marker; where the corridor has no room left, fewer markers are laid
            for attempt in range(200):
                y = rng.uniform(c["y0"] + plate_half, c["y1"] - plate_half)
                xi = x + rng.uniform(-0.3, 0.3) * mean_step * min(1.0, attempt / 20)
                apart = all(math.hypot(xi - r[1], y - r[2]) > 3.2 * plate_half for r in rows)
                if apart and abs(y - tape_y(xi, self.scene.seed)) > plate_half * 1.5 + 0.03 and colony_free(
                        xi, y, plate_half * 1.5, self.scene.seed, P):
                    rows.append((len(rows), xi, y, rng.uniform(0, 2 * np.pi)))
                    break
            x += mean_step * rng.uniform(0.6, 1.4)
        markers = np.array(rows, dtype=np.float64).reshape(-1, 4)
        return Layout(tape_x=tape, marker_side_m=spec.marker_side_m, markers=markers)

    # --- rendering -----------------------------------------------------------------------------
    def time(self, k: int) -> float:
        return k / self.spec.fps

    def tiles_in_view(self, T_world_cam: np.ndarray) -> list[tuple[int, int]]:
        """Tiles the view can reach: rays sampled over the image, clipped at the lowest possible
        seabed and the visibility distance; each sample claims the tiles within 0.35 m of it."""
        cam = self.camera
        us = np.linspace(0, cam.width - 1, 25)
        vs = np.linspace(0, cam.height - 1, 15)
        rays = self.rays[np.ix_(vs.astype(int), us.astype(int))].reshape(-1, 3).astype(np.float64)
        d = rays @ T_world_cam[:3, :3].T
        o = T_world_cam[:3, 3]
        vis = self.spec.optics.visibility_m / np.linalg.norm(rays, axis=1)
        zlow = -self.scene.relief_m - 0.1
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(d[:, 2] < 0, (o[2] - zlow) / -d[:, 2], np.inf)
        t_end = np.minimum(vis, t_ground)
        s = np.linspace(0.0, 1.0, 48)[None, :, None] * t_end[:, None, None]
        pts = o[None, None, :2] + s * d[:, None, :2]
        size = self.scene.tile_nodes * self.scene.cell_m
        pts = pts.reshape(-1, 2)
        # pack (tx, ty) into one int64 so unique is a 1-D sort
        keys = []
        for ox in (-0.35, 0.35):
            for oy in (-0.35, 0.35):
                ij = np.floor((pts + (ox, oy)) / size).astype(np.int64)
                keys.append((ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF))
        packed = np.unique(np.concatenate(keys))
        tx = packed >> 32
        ty = (packed & 0xFFFFFFFF).astype(np.int64)
        ty = np.where(ty >= 1 << 31, ty - (1 << 32), ty)
        keys = list(zip(tx.tolist(), ty.tolist()))
        return sorted(keys)

    def _view_tiles(self, T: np.ndarray):
        """Resident tiles for pose T. The tile set is recomputed only when the camera has moved
        more than the 0.35 m margin tiles_in_view leaves can absorb (0.1 m or 0.5°)."""
        last = self._last_view
        if last is not None:
            dR = last[0][:3, :3].T @ T[:3, :3]
            angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2))))
            if np.linalg.norm(last[0][:3, 3] - T[:3, 3]) < 0.1 and angle < 0.5:
                return last[1]
        view = self.pool.ensure(self.tiles_in_view(T))
        self._last_view = (T, view)
        return view

    def render(self, k: int):
        """Frame k -> (rgb (H, W, 3) u1, depth (H, W) f4 m, labels (H, W) u1, T_world_cam 4x4)."""
        t = self.time(k)
        T = self.path.pose(t)
        lut, tx0, ty0 = self._view_tiles(T)
        zmin, zmax = self.pool.height_range(lut)
        fish = self.fish.at(t, T[0, 3])
        boxes = screen_boxes(fish, T, self.camera)
        H, W = self.camera.height, self.camera.width
        rgb = np.empty((H, W, 3), np.uint8)
        depth = np.empty((H, W), np.float32)
        labels = np.empty((H, W), np.uint8)
        p = self.pool
        render_frame(self.rays, T[:3, :3].copy(), T[:3, 3].copy(), lut, tx0, ty0, p.heights, p.classes,
                     p.albedo, p.ao, p.grad, p.mips, p.mip_offsets, self.scene.tile_nodes, self.scene.cell_m, zmin - 1e-3, zmax + 1e-3,
                     self.optics_array, fish, boxes, self.layout.marker_array(), self.marker_bits,
                     self.layout.marker_side_m * 4.0 / 6.0,
                     np.array([*self.layout.tape_x, self.layout.tape_half_width_m]), self.spec.seed, t, k,
                     rgb, depth, labels)
        if self.spec.optics.motion_blur:
            rgb = self._motion_blur(rgb, depth, T, t)
        return rgb, depth, labels, T

    def _motion_blur(self, rgb, depth, T, t):
        """Blur along the image motion of the centre of view during the exposure."""
        cam = self.camera
        v, u = cam.height // 2, cam.width // 2
        d = float(depth[v, u])
        if d <= 0:
            return rgb
        p_world = T[:3, :3] @ (d * self.rays[v, u].astype(np.float64)) + T[:3, 3]
        T2 = self.path.pose(t + self.spec.optics.exposure_s)
        p2 = T2[:3, :3].T @ (p_world - T2[:3, 3])
        if p2[2] <= 0:
            return rgb
        duv = cam.project(p2[None])[0] - (u, v)
        length = float(np.hypot(*duv))
        if length < 1.0:
            return rgb
        n = int(math.ceil(length)) | 1
        kernel = np.zeros((n, n), np.float32)
        c = (n - 1) / 2
        h = duv / 2
        cv2.line(kernel, (int(round(c - h[0])), int(round(c - h[1]))), (int(round(c + h[0])), int(round(c + h[1]))), 1.0, 1, cv2.LINE_AA)
        kernel /= kernel.sum()
        return cv2.filter2D(rgb, -1, kernel, borderType=cv2.BORDER_REFLECT)

    # --- ground truth that is not per frame -----------------------------------------------------
    def corridor_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every seabed node inside the corridor, top-down: x (n,) and y (n,) world metres, class
        (n,) u1, with the tape and markers drawn in. One node per cell_m x cell_m of seabed."""
        c = self.corridor
        cell = self.scene.cell_m
        T = self.scene.tile_nodes
        size = T * cell
        tape_x0, tape_x1 = self.layout.tape_x
        xs_all, ys_all, cls_all = [], [], []
        for tx in range(int(math.floor(c["x0"] / size)), int(math.floor(c["x1"] / size)) + 1):
            xs = (tx * T + np.arange(T)) * cell
            tape_ys = np.array([tape_y(float(x), self.scene.seed) for x in xs])
            for ty in range(int(math.floor(c["y0"] / size)), int(math.floor(c["y1"] / size)) + 1):
                ys = (ty * T + np.arange(T)) * cell
                cls = self.pool.tile_arrays(tx, ty)[1][:T, :T].copy()
                on_tape = (np.abs(ys[:, None] - tape_ys[None, :]) < self.layout.tape_half_width_m) & (
                    (xs >= tape_x0) & (xs <= tape_x1))[None, :]
                cls[on_tape] = C.TRANSECT_LINE
                inside = ((xs >= c["x0"]) & (xs < c["x1"]))[None, :] & ((ys >= c["y0"]) & (ys < c["y1"]))[:, None]
                gx, gy = np.meshgrid(xs, ys)
                xs_all.append(gx[inside])
                ys_all.append(gy[inside])
                cls_all.append(cls[inside])
        return np.concatenate(xs_all), np.concatenate(ys_all), np.concatenate(cls_all).astype(np.uint8)

    def cover_counts(self) -> dict[int, int]:
        """Nodes per class inside the corridor (top-down), with the tape and markers."""
        ids, n = np.unique(self.corridor_nodes()[2], return_counts=True)
        return dict(zip(ids.tolist(), n.tolist()))

    def heights(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True seabed height (m, world frame) under points (x, y) — the GT surface."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        size = self.scene.tile_nodes * self.scene.cell_m
        tx = np.floor(x / size).astype(np.int64)
        ty = np.floor(y / size).astype(np.int64)
        keys = sorted(set(zip(tx.tolist(), ty.tolist())))
        out = np.full(len(x), np.nan)
        step = self.pool.capacity // 2
        for b in range(0, len(keys), step):
            batch = keys[b:b + step]
            lut, tx0, ty0 = self.pool.ensure(batch)
            sel = np.isin(tx * (1 << 32) + (ty & 0xFFFFFFFF), [k[0] * (1 << 32) + (k[1] & 0xFFFFFFFF) for k in batch])
            out[sel] = heights_at(x[sel], y[sel], lut, tx0, ty0, self.pool.heights, self.scene.tile_nodes,
                                  self.scene.cell_m)
        self._last_view = None  # the pool changed under the cached view
        return out

    def transect_length(self) -> float:
        """End-to-end length of the tape (what a diver reports as the transect's length), m."""
        x0, x1 = self.layout.tape_x
        s = self.scene.seed
        return float(math.hypot(x1 - x0, tape_y(x1, s) - tape_y(x0, s)))

    def markers_truth(self) -> dict:
        mk = self.layout.marker_array()
        s = self.layout.marker_side_m
        out = []
        for mid, x, y, yaw in mk:
            z = float(ground(x, y, self.scene.seed, self.P)[0]) + 0.01
            ca, sa = math.cos(yaw), math.sin(yaw)
            corners = []
            # ArUco corner order: top-left, top-right, bottom-right, bottom-left of the marker image
            for u, v in ((-s / 2, s / 2), (s / 2, s / 2), (s / 2, -s / 2), (-s / 2, -s / 2)):
                corners.append([x + u * ca - v * sa, y + u * sa + v * ca, z])
            out.append({"id": int(mid), "dictionary": "DICT_4X4_50", "center": [x, y, z], "corners": corners})
        pos = np.array([m["center"] for m in out]).reshape(-1, 3)
        pairs = [(i, j, float(np.linalg.norm(pos[i] - pos[j]))) for i in range(len(pos)) for j in range(i + 1, len(pos))]
        good = [p for p in pairs if 0.7 <= p[2] <= 3.7]
        rng = np.random.default_rng([self.spec.seed, 9])
        if len(good) > 12:
            good = [good[i] for i in sorted(rng.choice(len(good), 12, replace=False))]
        return {"side_m": s, "frame": "world", "markers": out,
                "distances": [{"a": out[i]["id"], "b": out[j]["id"], "distance_m": d} for i, j, d in good]}

    def scene_record(self) -> dict:
        return {
            "reeffield_version": __version__, "seed": self.spec.seed, "spec": _jsonable(asdict(self.spec)),
            "camera": self.camera.to_dict(), "frames": self.n_frames, "duration_s": self.duration_s,
            "corridor": self.corridor, "layout": {"tape_x": list(self.layout.tape_x),
                                                 "tape_half_width_m": self.layout.tape_half_width_m,
                                                 "transect_length_m": self.transect_length()},
            "world_frame": "metres; x along the transect, y left, z up (against gravity); seabed near z=0",
        }


def spec_from_record(scene: dict) -> DiveSpec:
    """The DiveSpec a scene.json was written from (so a dive's world can be rebuilt exactly)."""
    d = dict(scene["spec"])
    tup = lambda x: tuple(x) if isinstance(x, list) else x  # noqa: E731
    d["scene"] = SceneParams(**{k: tup(v) for k, v in d["scene"].items()})
    d["path"] = PathParams(**d["path"])
    d["optics"] = Optics(**{k: tup(v) for k, v in d["optics"].items()})
    return DiveSpec(**d)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


def _aruco_bits(ids: np.ndarray) -> np.ndarray:
    """(M, 6, 6) uint8 module images (0 black, 255 white, border included) of DICT_4X4_50 ids."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    if len(ids) > 50:
        raise InputError(f"{len(ids)} markers requested", "DICT_4X4_50 has 50 ids: use --markers 50 or fewer")
    bits = np.zeros((max(len(ids), 1), 6, 6), np.uint8)
    for m, i in enumerate(ids):
        bits[m] = cv2.aruco.generateImageMarker(dictionary, int(i), 6)
    return bits


class VideoSink:
    """Frames in, an MP4 out: H.264 through PyAV's own FFmpeg and libx264 (no system ffmpeg; bit-exact
    flags, macroblock-tree rate control off, so the same frames give the same file), or OpenCV's MPEG-4 writer."""

    def __init__(self, path: Path, width: int, height: int, fps: float, codec: str, crf: int):
        self.path = path
        self.container = None
        self.writer = None
        if codec == "h264":
            import av
            from fractions import Fraction

            if "libx264" not in av.codecs_available:
                raise InputError("this PyAV build has no libx264 encoder, so H.264 cannot be written",
                                 "reinstall PyAV from its wheel (pip install --force-reinstall av) or pass --codec mp4v")
            try:
                self.container = av.open(str(path), "w", format="mp4", options={"fflags": "+bitexact"})
            except OSError as e:
                raise OutputError(f"cannot write {path}: {e.strerror or e}", "check the folder is writable") from None
            rate = Fraction(fps).limit_denominator(1001)
            stream = self.container.add_stream("libx264", rate=rate)
            stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
            # macroblock-tree rate control off: with it, the libx264 of PyAV's wheel does not give the
            # same bitstream for the same frames twice in one process (tests/test_synth.py::
            # test_same_seed_same_files; docs/decisions.md, sixteenth session). Threads as a codec option:
            # PyAV's thread_count attribute does not reach the encoder.
            stream.options = {"crf": str(crf), "preset": "veryfast", "flags": "+bitexact", "threads": "2",
                              "x264-params": "mbtree=0"}
            self.stream = stream
        else:
            self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
            if not self.writer.isOpened():
                raise OutputError(f"OpenCV cannot open a video writer for {path}", "check the folder is writable")

    def write(self, rgb: np.ndarray) -> None:
        if self.container is not None:
            import av

            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            self._mux(self.stream.encode(frame))
        else:
            self.writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def _mux(self, packets) -> None:
        try:
            self.container.mux(packets)
        except OSError as e:
            raise OutputError(f"writing {self.path} failed: {e.strerror or e}", "check free disk space") from None

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode(None))
            try:
                self.container.close()
            except OSError as e:
                raise OutputError(f"writing {self.path} failed: {e.strerror or e}", "check free disk space") from None
            self.container = None
        elif self.writer is not None:
            self.writer.release()

    def abort(self) -> None:
        if self.container is not None:
            try:
                self.container.close()
            except Exception:  # the file is removed with its temporary folder
                pass
            self.container = None
        elif self.writer is not None:
            self.writer.release()


def _embed_telemetry(video: Path, dive: Dive, gravity: list[np.ndarray]) -> None:
    """GRAV (one sample per frame) and ACCL in one-second payloads, as a HERO10 in Linear mode."""
    fps = dive.spec.fps
    per = max(1, int(round(fps)))
    g = np.asarray(gravity)
    payloads, durations = [], []
    for k in range(0, len(g), per):
        chunk = g[k:k + per]
        payloads.append(gpmf.gravity_payload(chunk))
        durations.append(len(chunk) / fps)
    rect = dive.camera.rectified()
    hfov = float(np.degrees(2 * np.arctan(rect.width / 2 / rect.fx)))
    gpmf.add_gpmf_track(video, payloads, durations, gpmf.udta_gpmf("HERO10 Black (reeffield synth)", "L", hfov, "N"))


def write_dive(spec: DiveSpec, out_dir: str | Path, force: bool = False, progress: Progress | None = None) -> Path:
    """Render ``spec`` into ``out_dir`` (see the module docstring). Returns the folder."""
    dive = Dive(spec)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, force=force) as tmp:
        gt = tmp / "gt"
        (gt / "depth").mkdir(parents=True)
        (gt / "labels").mkdir()
        sink = VideoSink(tmp / "dive.mp4", dive.camera.width, dive.camera.height, spec.fps, spec.codec, spec.crf)
        traj, grav, grav_vectors = [], ["frame,t,gx,gy,gz\n"], []
        try:
            for k in range(dive.n_frames):
                rgb, depth, labels, T = dive.render(k)
                sink.write(rgb)
                t = dive.time(k)
                traj.append(tum_line(t, T))
                g = gravity_in_camera(T)
                grav_vectors.append(g)
                grav.append(f"{k},{t:.6f},{g[0]:.9f},{g[1]:.9f},{g[2]:.9f}\n")
                if k % spec.gt_every == 0:
                    cv2.imwrite(str(gt / "depth" / f"{k:06d}.tiff"), depth,
                                [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_LZW])
                    cv2.imwrite(str(gt / "labels" / f"{k:06d}.png"), labels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if progress:
                    progress(k + 1, dive.n_frames)
            sink.close()
        except BaseException:
            sink.abort()
            raise
        if spec.telemetry:
            _embed_telemetry(tmp / "dive.mp4", dive, grav_vectors)
        (gt / "trajectory.txt").write_text("".join(traj))
        (gt / "gravity.csv").write_text("".join(grav))
        (gt / "intrinsics.json").write_text(json.dumps({**dive.camera.to_dict(), "fps": spec.fps}, indent=2))
        counts = dive.cover_counts()
        rows = cover_rows(counts, spec.scene.cell_m ** 2, C.CORALSCAPES)
        (gt / "cover.csv").write_text(format_cover(rows, metric=True))
        (gt / "markers.json").write_text(json.dumps(dive.markers_truth(), indent=2))
        (tmp / "scene.json").write_text(json.dumps(dive.scene_record(), indent=2))
    return out_dir
