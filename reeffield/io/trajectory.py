"""Trajectories in TUM format: ``t tx ty tz qx qy qz qw`` per line, camera-to-world, seconds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) -> 3x3 rotation."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def tum_line(t: float, T_world_cam: np.ndarray) -> str:
    q = rotation_to_quaternion(T_world_cam[:3, :3])
    p = T_world_cam[:3, 3]
    return f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"


def format_tum(times, poses) -> str:
    return "".join(tum_line(t, T) for t, T in zip(times, poses))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (times (N,), poses (N, 4, 4) T_world_cam)."""
    path = Path(path)
    try:
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        data = np.array(rows, dtype=np.float64)
    except FileNotFoundError:
        raise InputError(f"trajectory not found: {path}", "check the path") from None
    except ValueError:
        raise InputError(f"{path} is not a TUM trajectory", "expected lines 't tx ty tz qx qy qz qw'") from None
    if data.ndim != 2 or data.shape[1] != 8:
        raise InputError(f"{path} is not a TUM trajectory", "expected 8 numbers per line")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    for i, row in enumerate(data):
        poses[i, :3, :3] = quaternion_to_rotation(row[4:8])
        poses[i, :3, 3] = row[1:4]
    return data[:, 0], poses
