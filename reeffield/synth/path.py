"""The diver's camera path: forward along the transect with sway, bob, and small roll/yaw.

Every motion is a seeded sum of sines, so a pose is a closed-form function of time: any length of
dive, any frame, in any order, without state. World frame as in ``world.py`` (x along the transect,
z up); poses are ``T_world_cam`` with the OpenCV camera frame (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .noise import fbm

# camera axes of a level camera looking along +x (columns: cam x, y, z in world)
_R_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PathParams:
    seed: int = 0
    speed_mps: float = 0.35  # mean forward speed (the swim varies ±20% around it)
    altitude_m: float = 2.0  # mean height above the smoothed seabed
    pitch_deg: float = -25.0  # camera pitch, negative = looking down
    sway_m: float = 0.25  # lateral wander amplitude
    bob_m: float = 0.08  # vertical bob amplitude
    roll_deg: float = 2.0  # roll wobble amplitude
    yaw_deg: float = 4.0  # heading wobble amplitude
    pitch_wobble_deg: float = 3.0


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CameraPath:
    """``pose(t)`` -> 4x4 ``T_world_cam`` for a time t in seconds since the dive's start."""

    def __init__(self, params: PathParams, scene_seed: int, relief_m: float):
        self.p = params
        self.scene_seed = scene_seed
        self.relief = relief_m
        rng = np.random.default_rng([params.seed, 7])
        # (amplitude, angular frequency, phase) triples for each wobbling quantity
        self._w = {k: self._wave(rng, n, lo, hi) for k, n, lo, hi in [
            ("speed", 3, 1 / 40, 1 / 8), ("sway", 3, 1 / 30, 1 / 6), ("bob", 3, 1 / 9, 1 / 2.5),
            ("alt", 2, 1 / 60, 1 / 15), ("roll", 3, 1 / 8, 1 / 2), ("yaw", 3, 1 / 20, 1 / 4),
            ("pitch", 3, 1 / 15, 1 / 3)]}

    @staticmethod
    def _wave(rng, n, fmin, fmax):
        amp = rng.uniform(0.5, 1.0, n)
        amp /= amp.sum()
        omega = 2 * np.pi * rng.uniform(fmin, fmax, n)
        phase = rng.uniform(0, 2 * np.pi, n)
        return amp, omega, phase

    def _s(self, key, t):
        a, w, ph = self._w[key]
        return float(np.sum(a * np.sin(w * t + ph)))

    def x(self, t: float) -> float:
        """Distance along the transect: the integral of a speed that varies ±20%."""
        a, w, ph = self._w["speed"]
        integral = np.sum(0.2 * a / w * (np.cos(ph) - np.cos(w * t + ph)))
        return self.p.speed_mps * (t + float(integral))

    def seabed_reference(self, x: float, y: float) -> float:
        """Smoothed large-scale seabed height the diver keeps the altitude over."""
        s = self.scene_seed
        vals = [self.relief * 2.0 * (fbm((x + dx) / 9.0, y / 9.0, s + 1, 3) - 0.5) for dx in (-1.5, -0.75, 0, 0.75, 1.5)]
        return float(np.mean(vals))

    def pose(self, t: float) -> np.ndarray:
        p = self.p
        x = self.x(t)
        y = p.sway_m * self._s("sway", t)
        alt = max(1.0, p.altitude_m * (1.0 + 0.15 * self._s("alt", t)))
        z = self.seabed_reference(x, y) + alt + p.bob_m * self._s("bob", t)
        yaw = math.radians(p.yaw_deg) * self._s("yaw", t)
        pitch = math.radians(p.pitch_deg + p.pitch_wobble_deg * self._s("pitch", t))
        roll = math.radians(p.roll_deg) * self._s("roll", t)
        # yaw about world up, then the level camera, pitched about its x axis (down for pitch < 0)
        # and rolled about its optical axis
        R = rot_z(yaw) @ _R_LEVEL @ rot_x(pitch) @ np.array(
            [[math.cos(roll), -math.sin(roll), 0.0], [math.sin(roll), math.cos(roll), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (x, y, z)
        return T


def gravity_in_camera(T_world_cam: np.ndarray) -> np.ndarray:
    """Unit gravity direction in the camera frame (what a GoPro GRAV stream reports)."""
    return T_world_cam[:3, :3].T @ np.array([0.0, 0.0, -1.0])
