"""Levelling the map: a rotation of the world so that +z is up (against gravity).

Sources, best first: the camera's gravity vector (GoPro GRAV) seen through the estimated poses;
else the dominant plane of the cloud, its normal pointing to the side the cameras are on.
After levelling, the map is turned about z so the diver's path runs along +x (ortho maps then
read along the transect).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Levelling:
    """R (3, 3) maps the estimated world into the levelled one; source says where "down" came from;
    spread_deg is the scatter of the per-frame gravity directions (a check on pose drift)."""

    R: np.ndarray
    source: str
    spread_deg: float | None = None


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def smooth(values: np.ndarray, times: np.ndarray, window_s: float) -> np.ndarray:
    """Moving average over ``window_s`` seconds (rows of values, sorted times)."""
    if len(values) < 2 or window_s <= 0:
        return values
    c = np.cumsum(np.vstack([np.zeros((1, values.shape[1])), values]), axis=0)
    lo = np.searchsorted(times, times - window_s / 2, side="left")
    hi = np.searchsorted(times, times + window_s / 2, side="right")
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)[:, None]


def from_gravity(poses: np.ndarray, g_cam: np.ndarray, times: np.ndarray, window_s: float = 3.0) -> Levelling:
    """poses (N, 4, 4) T_world_cam, g_cam (N, 3) gravity in each camera frame at ``times``."""
    g = smooth(g_cam / np.linalg.norm(g_cam, axis=1, keepdims=True), times, window_s)
    g_world = np.einsum("nij,nj->ni", poses[:, :3, :3], g)
    g_world /= np.linalg.norm(g_world, axis=1, keepdims=True)
    down = np.median(g_world, axis=0)
    down /= np.linalg.norm(down)
    spread = float(np.degrees(np.arccos(np.clip(g_world @ down, -1, 1))).std())
    return Levelling(rotation_between(down, np.array([0.0, 0.0, -1.0])), "gravity (GoPro GRAV)", spread)


def from_plane(points: np.ndarray, camera_centres: np.ndarray) -> Levelling:
    """The dominant plane of the cloud (robust PCA on a sample), normal towards the cameras."""
    rng = np.random.default_rng(0)
    pts = points if len(points) <= 200_000 else points[rng.choice(len(points), 200_000, replace=False)]
    centre = np.median(pts, axis=0)
    keep = np.ones(len(pts), bool)
    for _ in range(3):  # trim outliers (coral heads, far noise) and refit
        c = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        n = vt[2]
        d = np.abs((pts - c) @ n)
        keep = d <= np.quantile(d, 0.8)
        centre = c
    if np.dot(camera_centres.mean(axis=0) - centre, n) < 0:
        n = -n
    return Levelling(rotation_between(n, np.array([0.0, 0.0, 1.0])), "dominant plane of the cloud")


def heading(R: np.ndarray, camera_centres: np.ndarray) -> np.ndarray:
    """Rotation about z (after R) that lays the path's main direction along +x, start to end."""
    c = camera_centres @ R.T
    xy = c[:, :2] - c[:, :2].mean(axis=0)
    if len(xy) < 2 or np.allclose(xy, 0):
        return np.eye(3)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    d = vt[0]
    if np.dot(xy[-1] - xy[0], d) < 0:
        d = -d
    a = -np.arctan2(d[1], d[0])
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def view_elevation_deg(poses: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle of each camera's optical axis above the horizontal of the levelled world, degrees
    (negative: looking down; -90: straight down). poses (N, 4, 4) T_world_cam, R the levelling."""
    axis = np.einsum("ij,njk->nik", R, poses[:, :3, :3])[:, :, 2]
    return np.degrees(np.arcsin(np.clip(axis[:, 2] / np.linalg.norm(axis, axis=1), -1.0, 1.0)))

