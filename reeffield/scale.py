"""Metric scale for maps in model units: a given factor, a transect of known length, or ArUco
markers of known size that divers drop on the reef.

ArUco corners are found in the full-resolution video frame (before undistortion), undistorted with
the camera model into the network's pinhole image, lifted with the depth there and moved into the
world with the frame's pose; a marker's side in model units against its printed size gives the
scale (the cloud is made of the same depth, so its areas get the same scale). Marker centres are the
paper's ground markers for spatial accuracy: a marker seen from several places is located by
triangulating its corner rays from the camera poses (the poses are far more accurate than one
frame's depth); one seen from too narrow a baseline keeps the median of its depth-lifted centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Camera
from .errors import InputError


@dataclass
class MarkerObservations:
    """3-D corners (model units, world frame) of every detection, by marker id."""

    corners: dict = field(default_factory=dict)  # id -> list of (4, 3) arrays
    rays: dict = field(default_factory=dict)  # id -> list of (camera centre (3,), corner directions (4, 3))

    def add(self, marker_id: int, corners_world: np.ndarray, centre: np.ndarray | None = None,
            directions: np.ndarray | None = None) -> None:
        self.corners.setdefault(int(marker_id), []).append(np.asarray(corners_world, np.float64))
        if centre is not None and directions is not None:
            d = np.asarray(directions, np.float64)
            self.rays.setdefault(int(marker_id), []).append(
                (np.asarray(centre, np.float64), d / np.linalg.norm(d, axis=1, keepdims=True)))

    def state(self) -> dict:
        """The sightings as a checkpoint tree."""
        return {"corners": [[i, list(c)] for i, c in sorted(self.corners.items())],
                "rays": [[i, [list(r) for r in rs]] for i, rs in sorted(self.rays.items())]}

    @classmethod
    def from_state(cls, state: dict) -> "MarkerObservations":
        return cls({int(i): list(c) for i, c in state["corners"]},
                   {int(i): [tuple(r) for r in rs] for i, rs in state["rays"]})

    def side_lengths(self) -> np.ndarray:
        sides = []
        for obs in self.corners.values():
            for c in obs:
                sides.extend(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1))
        return np.asarray(sides)

    def centres(self, min_angle_deg: float = 3.0) -> dict[int, np.ndarray]:
        """Centre of each marker (world, model units): the mean of its triangulated corners where
        its rays span at least ``min_angle_deg``, else the median of its depth-lifted centres."""
        out = {}
        for i, obs in self.corners.items():
            tri = [triangulate([(c, d[j]) for c, d in self.rays.get(i, [])], min_angle_deg) for j in range(4)]
            out[i] = (np.mean(tri, axis=0) if all(t is not None for t in tri)
                      else np.median([c.mean(axis=0) for c in obs], axis=0))
        return out

    def __len__(self) -> int:
        return sum(len(v) for v in self.corners.values())


# frames whose longer side is above this many pixels are searched for markers at this size
DETECT_SIDE = 1920


class MarkerDetector:
    """Detect DICT_4X4_50 markers in a distorted full frame and lift their corners to 3-D."""

    def __init__(self, camera: Camera, model_camera: Camera, dictionary: int = cv2.aruco.DICT_4X4_50):
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), params)
        self.camera = camera
        self.model_camera = model_camera

    def detect(self, gray: np.ndarray, side: int = DETECT_SIDE) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Corners ((1, 4, 2) f4 each, full-frame pixels) and ids of the markers in a gray frame.
        A frame whose longer side exceeds ``side`` is searched at that size, and the corners found there are
        refined again in the full frame: the search is what costs, the corners keep the full
        frame's precision (python -m bench.resolution_bench; docs/decisions.md, "Code comments'
        figures")."""
        s = min(1.0, side / max(gray.shape))
        if s >= 1.0:
            corners, ids, _ = self.detector.detectMarkers(gray)
            return corners, ids
        small = cv2.resize(gray, (round(gray.shape[1] * s), round(gray.shape[0] * s)), interpolation=cv2.INTER_AREA)
        corners, ids, _ = self.detector.detectMarkers(small)
        if ids is None or len(ids) == 0:  # OpenCV 5 gives an empty array where 4.x gave None
            return [], None
        sx, sy = gray.shape[1] / small.shape[1], gray.shape[0] / small.shape[0]
        # pixel centres: u_full + 0.5 = (u_small + 0.5) * scale
        pts = np.concatenate([c.reshape(-1, 2) for c in corners]).astype(np.float32)
        pts = (pts + 0.5) * np.array([sx, sy], np.float32) - 0.5
        half = max(2, int(round(2.5 * max(sx, sy))))  # the small image's 5-pixel window, in full pixels
        cv2.cornerSubPix(gray, pts, (half, half), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        return [p.reshape(1, 4, 2) for p in pts.reshape(-1, 4, 2)], ids

    def __call__(self, rgb_full: np.ndarray, depth: np.ndarray, T_world_cam: np.ndarray, obs: MarkerObservations) -> int:
        gray = cv2.cvtColor(rgb_full, cv2.COLOR_RGB2GRAY)
        corners, ids = self.detect(gray)
        if ids is None:
            return 0
        n = 0
        mc = self.model_camera
        for c, i in zip(corners, ids.ravel()):
            uv = c[0].astype(np.float64)
            xd = (uv[:, 0] - self.camera.cx) / self.camera.fx
            yd = (uv[:, 1] - self.camera.cy) / self.camera.fy
            x, y = self.camera.undistort_normalized(xd, yd)
            u = mc.fx * x + mc.cx
            v = mc.fy * y + mc.cy
            d = _bilinear(depth, u, v)
            if d is None:
                continue
            cam = np.stack([x * d, y * d, d], 1)
            R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
            obs.add(i, cam @ R.T + t, centre=t, directions=np.stack([x, y, np.ones_like(x)], 1) @ R.T)
            n += 1
        return n


def triangulate(rays: list[tuple[np.ndarray, np.ndarray]], min_angle_deg: float = 3.0) -> np.ndarray | None:
    """The point nearest (least squares) to rays (origin (3,), unit direction (3,)); None with fewer
    than 3 rays or when they span less than ``min_angle_deg`` (depth along the rays is then
    ill-posed). One pass drops rays farther than 3x the median miss distance."""
    if len(rays) < 3:
        return None
    C = np.array([c for c, _ in rays])
    D = np.array([d for _, d in rays])
    spread = np.degrees(np.arccos(np.clip(D @ D.T, -1.0, 1.0))).max()
    if spread < min_angle_deg:
        return None
    keep = np.ones(len(rays), bool)
    for _ in range(2):
        P = np.eye(3)[None] - D[keep, :, None] * D[keep, None, :]  # projectors orthogonal to each ray
        x = np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, C[keep]))
        miss = np.linalg.norm(np.cross(x - C, D), axis=1)
        keep = miss <= 3 * np.median(miss) + 1e-12
        if keep.sum() < 3:
            break
    return x


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray):
    H, W = img.shape
    if np.any(u < 0) or np.any(v < 0) or np.any(u > W - 1) or np.any(v > H - 1):
        return None
    u0 = np.floor(u).astype(int).clip(0, W - 2)
    v0 = np.floor(v).astype(int).clip(0, H - 2)
    a = u - u0
    b = v - v0
    vals = (img[v0, u0] * (1 - a) * (1 - b) + img[v0, u0 + 1] * a * (1 - b) + img[v0 + 1, u0] * (1 - a) * b
            + img[v0 + 1, u0 + 1] * a * b)
    if np.any(vals <= 0):
        return None
    return vals


def scale_from_markers(obs: MarkerObservations, side_m: float) -> float:
    sides = obs.side_lengths()
    if len(sides) < 4:
        raise InputError(f"--markers {side_m}: no ArUco marker (DICT_4X4_50) was seen well enough to measure",
                         "check the marker size and dictionary, or scale with --transect-length / --scale")
    return side_m / float(np.median(sides))


def scale_from_transect(points: np.ndarray, length_m: float) -> float:
    """points (N, 3) of the transect-line class: the robust extent of their principal line."""
    if len(points) < 20:
        raise InputError(f"--transect-length {length_m}: the cloud has too few transect-line points ({len(points)})",
                         "is the tape in view and labelled? otherwise scale with --markers or --scale")
    c = np.median(points, axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    t = (points - c) @ vt[0]
    lo, hi = np.quantile(t, [0.005, 0.995])
    return length_m / float(hi - lo)
