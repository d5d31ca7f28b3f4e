"""Deterministic hash-based noise for the procedural reef (numba, no global state).

Every field of the scene is a pure function of world coordinates and a seed, so a tile of the reef
can be generated anywhere, in any order, and always comes out the same: that is what lets a dive be
of any length with a bounded window of tiles in memory.
"""

from __future__ import annotations

import math

from numba import njit

_MASK = 0xFFFFFFFF


@njit(cache=True, inline="always")
def hash_u32(ix: int, iy: int, seed: int) -> int:
    """A well-mixed 32-bit hash of two integer coordinates and a seed."""
    h = (ix * 374761393 + iy * 668265263 + (seed & _MASK) * 2246822519) & _MASK
    h = ((h ^ (h >> 13)) * 1274126177) & _MASK
    h = ((h ^ (h >> 16)) * 2246822519) & _MASK
    return h ^ (h >> 15)


@njit(cache=True, inline="always")
def hash01(ix: int, iy: int, seed: int) -> float:
    """Uniform in [0, 1) from two integer coordinates and a seed."""
    return hash_u32(ix, iy, seed) / 4294967296.0


@njit(cache=True, inline="always")
def _smooth(t: float) -> float:
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True)
def value_noise(x: float, y: float, seed: int) -> float:
    """Smooth value noise in [0, 1], one lattice cell per unit of x and y."""
    fx = math.floor(x)
    fy = math.floor(y)
    ix = int(fx)
    iy = int(fy)
    tx = _smooth(x - fx)
    ty = _smooth(y - fy)
    a = hash01(ix, iy, seed)
    b = hash01(ix + 1, iy, seed)
    c = hash01(ix, iy + 1, seed)
    d = hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * tx) * (1.0 - ty) + (c + (d - c) * tx) * ty


@njit(cache=True)
def fbm(x: float, y: float, seed: int, octaves: int) -> float:
    """Fractal sum of value noise, normalised to [0, 1]; gain 0.5, lacunarity ~2 (rotated)."""
    total = 0.0
    norm = 0.0
    amp = 1.0
    for o in range(octaves):
        total += amp * value_noise(x, y, seed + 1013 * o)
        norm += amp
        # rotate and scale between octaves so lattice artefacts do not line up
        x, y = 1.6 * x + 1.2 * y + 17.3, -1.2 * x + 1.6 * y + 9.1
        amp *= 0.5
    return total / norm


@njit(cache=True, inline="always")
def smoothstep(e0: float, e1: float, x: float) -> float:
    t = (x - e0) / (e1 - e0)
    if t < 0.0:
        return 0.0
    if t > 1.0:
        return 1.0
    return t * t * (3.0 - 2.0 * t)
