"""The procedural reef: a 2.5-D heightfield seabed with a class map, generated tile by tile.

World frame of a synthetic dive: metres, right-handed, +x along the transect (the diver's heading),
+y to the diver's left, +z up (against gravity); the seabed lies around z = 0.

The seabed is a grid of nodes ``cell_m`` apart. Node ``(i, j)`` of tile ``(tx, ty)`` sits at
``x = (tx*T + j) * cell_m``, ``y = (ty*T + i) * cell_m`` with ``T = tile_nodes``; a tile stores
``T+1`` nodes per side (it shares its far edge with its neighbour) so that any cell can be
interpolated inside one tile. Heights are bilinear between nodes; a point's class is its nearest
node's. Every field is a pure function of (seed, x, y): tiles come out identical in any order, which
is what lets a dive be of any length with only the tiles in view held in memory.

Overhangs are not modelled (table corals are mesas): from a diver's 1–5 m, looking 5–40° down, the
underside of a table is seldom in view, and a heightfield is what makes the renderer fast.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .. import classes as C
from .noise import fbm, hash01, smoothstep, value_noise

# Colony kinds and their classes by health (alive, bleached, dead).
MASSIVE, BRANCHING, TABLE = 0, 1, 2
_COLONY_CLASS = np.array(
    [
        [C.MASSIVE_ALIVE, C.MASSIVE_BLEACHED, C.MASSIVE_DEAD],
        [C.BRANCHING_ALIVE, C.BRANCHING_BLEACHED, C.BRANCHING_DEAD],
        [C.TABLE_ALIVE, C.TABLE_ALIVE, C.TABLE_DEAD],  # no "table bleached" class in Coralscapes
    ],
    dtype=np.uint8,
)

# Base albedo (linear RGB, 0..1) per class id and up to 4 colour variants (colonies pick one).
# Palettes overlap on purpose (dead coral vs algae, bleached vs sand) so colour alone does not
# separate the classes; texture and shape must.
_PALETTE = np.zeros((256, 4, 3), dtype=np.float32)


def _pal(cid: int, *cols) -> None:
    for k in range(4):
        _PALETTE[cid, k] = np.array(cols[k % len(cols)], dtype=np.float32) / 255.0


_pal(C.SAND, (205, 190, 155), (196, 184, 150), (214, 198, 160))
_pal(C.SEAGRASS_ID, (70, 118, 58), (86, 126, 62), (64, 104, 66))
_pal(C.ALGAE_SUBSTRATE, (118, 108, 70), (128, 104, 74), (104, 104, 72))
_pal(C.HARD_SUBSTRATE, (126, 122, 116), (112, 110, 108), (140, 132, 120))
_pal(C.RUBBLE, (176, 168, 148), (160, 156, 140), (186, 176, 156))
_pal(C.MASSIVE_ALIVE, (150, 112, 62), (122, 122, 64), (172, 134, 92), (138, 98, 104))
_pal(C.MASSIVE_BLEACHED, (236, 232, 222), (230, 230, 236), (240, 228, 226))
_pal(C.MASSIVE_DEAD, (120, 112, 92), (110, 112, 86), (128, 114, 100))
_pal(C.BRANCHING_ALIVE, (168, 116, 150), (150, 108, 70), (118, 136, 160), (190, 146, 108))
_pal(C.BRANCHING_BLEACHED, (238, 236, 230), (232, 234, 238), (242, 232, 236))
_pal(C.BRANCHING_DEAD, (112, 104, 92), (104, 100, 84), (122, 108, 98))
_pal(C.TABLE_ALIVE, (142, 120, 80), (112, 130, 92), (168, 150, 112), (130, 104, 120))
_pal(C.TABLE_DEAD, (106, 102, 90), (98, 100, 88), (116, 106, 96))
_pal(C.TRANSECT_TOOLS, (235, 235, 235))

# Per-class amplitude of the fine texture the renderer adds at each pixel (fraction of albedo).
DETAIL = np.zeros(256, dtype=np.float32)
for _cid, _amp in {
    C.SAND: 0.22, C.SEAGRASS_ID: 0.45, C.ALGAE_SUBSTRATE: 0.35, C.HARD_SUBSTRATE: 0.3,
    C.RUBBLE: 0.4, C.MASSIVE_ALIVE: 0.3, C.MASSIVE_BLEACHED: 0.12, C.MASSIVE_DEAD: 0.35,
    C.BRANCHING_ALIVE: 0.25, C.BRANCHING_BLEACHED: 0.1, C.BRANCHING_DEAD: 0.3,
    C.TABLE_ALIVE: 0.25, C.TABLE_DEAD: 0.3,
}.items():
    DETAIL[_cid] = _amp


@dataclass(frozen=True)
class SceneParams:
    """Everything that shapes the reef (not the camera). Defaults give a mixed fore-reef."""

    seed: int = 0
    cell_m: float = 0.02  # node spacing of the heightfield
    tile_nodes: int = 128  # nodes per tile side (a 2.56 m tile at 2 cm)
    relief_m: float = 0.35  # amplitude of the large-scale seabed undulation
    sand_fraction: float = 0.35  # rough share of the seabed that is sand / seagrass
    coral_density: float = 0.6  # chance that a 0.8 m lattice cell on hard ground holds a colony
    health: tuple[float, float, float] = (0.6, 0.2, 0.2)  # alive, bleached, dead
    water_depth_m: float = 8.0  # sea surface above z = 0 (sunlight attenuation)

    def as_array(self) -> np.ndarray:
        h = np.asarray(self.health, dtype=np.float64)
        h = h / h.sum()
        # substrate threshold: the substrate noise is ~N(0.5, 0.12); map the fraction to a quantile
        th = 0.5 + 0.12 * _norm_ppf(self.sand_fraction) if 0 < self.sand_fraction < 1 else (
            -1.0 if self.sand_fraction <= 0 else 2.0)
        return np.array([self.relief_m, th, self.coral_density, h[0], h[1], self.cell_m], dtype=np.float64)


def _norm_ppf(p: float) -> float:
    """Inverse standard normal CDF (Acklam's rational approximation; |error| < 1e-8)."""
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02, 1.383577518672690e02,
         -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02, 6.680131188771972e01,
         -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00, -2.549732539343734e00,
         4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    if p < 0.02425:
        q = math.sqrt(-2 * math.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    if p > 1 - 0.02425:
        return -_norm_ppf(1 - p)
    q = p - 0.5
    r = q * q
    return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / (
        ((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)


@dataclass(frozen=True)
class Layout:
    """What divers lay on the reef: the transect tape and the ground markers (world frame)."""

    tape_x: tuple[float, float] = (0.0, 0.0)  # tape start and end along x (m); equal = no tape
    tape_half_width_m: float = 0.013
    marker_side_m: float = 0.15  # side of the black ArUco square
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (M, 4): id, x, y, yaw

    def marker_array(self) -> np.ndarray:
        return np.asarray(self.markers, dtype=np.float64).reshape(-1, 4)


# --- ground and colonies (numba) ----------------------------------------------------------------

COLONY_LATTICE_M = 0.8
COLONY_MAX_RADIUS_M = 0.9


TAPE_Y_MAX = 0.12 + 0.05 * 0.5


@njit(cache=True)
def tape_y(x: float, seed: int) -> float:
    """Lateral position of the transect tape at x: a gentle meander, as a tape laid by hand.
    Never farther than TAPE_Y_MAX from y = 0 (fbm is in [0, 1])."""
    return 0.12 * math.sin(x / 6.0 + 6.283 * hash01(3, 7, seed)) + 0.05 * (fbm(x / 3.0, 0.5, seed + 91, 2) - 0.5)


@njit(cache=True)
def ground(x: float, y: float, seed: int, P: np.ndarray):
    """Seabed without colonies at (x, y): returns (height m, class id, hardness 0..1)."""
    relief, th = P[0], P[1]
    base = relief * 2.0 * (fbm(x / 9.0, y / 9.0, seed + 1, 3) - 0.5)
    s = fbm(x / 3.5, y / 3.5, seed + 2, 4)
    hard = smoothstep(th - 0.035, th + 0.035, s)
    h = base
    cls = C.SAND
    if hard > 0.0:
        rock = 0.24 * max(0.0, fbm(x / 1.3, y / 1.3, seed + 3, 4) - 0.42) / 0.58
        rough = 0.016 * (fbm(x / 0.11, y / 0.11, seed + 4, 2) - 0.5)
        h += hard * (rock + rough)
    if hard < 1.0:
        ang = 0.6 + 0.5 * (fbm(x / 6.0, y / 6.0, seed + 8, 2) - 0.5)
        phase = 6.283 * (x * math.cos(ang) + y * math.sin(ang)) / 0.11
        ripple = 0.006 * math.sin(phase + 4.0 * fbm(x / 0.9, y / 0.9, seed + 5, 2))
        h += (1.0 - hard) * ripple
    if hard >= 0.5:
        sub = fbm(x / 1.7, y / 1.7, seed + 6, 3)
        if sub < 0.4:
            cls = C.RUBBLE
            b = value_noise(x / 0.045, y / 0.045, seed + 10)
            h += 0.03 * b * b
        elif sub > 0.62:
            cls = C.HARD_SUBSTRATE
        else:
            cls = C.ALGAE_SUBSTRATE
            h += 0.006 * value_noise(x / 0.02, y / 0.02, seed + 11)
    else:
        g = fbm(x / 2.2, y / 2.2, seed + 7, 3)
        if g > 0.6:
            cls = C.SEAGRASS_ID
            # blades: anisotropic high-frequency bumps a few cm tall
            h += 0.05 * value_noise(x / 0.012, y / 0.05, seed + 12) * smoothstep(0.6, 0.66, g)
    return h, cls, hard


@njit(cache=True)
def colony_at(cx: int, cy: int, seed: int, P: np.ndarray, out: np.ndarray) -> bool:
    """The colony of lattice cell (cx, cy), if any. out = [x, y, z0, radius, height, kind, class,
    variant, aspect, angle, seed]."""
    G = COLONY_LATTICE_M
    x = (cx + 0.2 + 0.6 * hash01(cx, cy, seed + 21)) * G
    y = (cy + 0.2 + 0.6 * hash01(cx, cy, seed + 22)) * G
    _, _, hard = ground(x, y, seed, P)
    p = P[2] * (0.12 + 0.88 * hard)
    if hash01(cx, cy, seed + 20) >= p:
        return False
    u = hash01(cx, cy, seed + 23)
    kind = MASSIVE if u < 0.45 else (BRANCHING if u < 0.86 else TABLE)
    r = hash01(cx, cy, seed + 24)
    if kind == MASSIVE:
        radius = 0.15 + 0.45 * r * r
        height = radius * (0.45 + 0.4 * hash01(cx, cy, seed + 25))
    elif kind == BRANCHING:
        radius = 0.15 + 0.35 * r
        height = 0.1 + 0.25 * hash01(cx, cy, seed + 25)
    else:
        radius = 0.25 + 0.4 * r
        height = 0.12 + 0.18 * hash01(cx, cy, seed + 25)
    v = hash01(cx, cy, seed + 26)
    health = 0 if v < P[3] else (1 if v < P[3] + P[4] else 2)
    # the colony sits on the lowest ground under its rim, so it never floats
    z0 = 1e9
    for k in range(8):
        a = 0.785398 * k
        gz, _, _ = ground(x + 0.7 * radius * math.cos(a), y + 0.7 * radius * math.sin(a), seed, P)
        z0 = min(z0, gz)
    gz, _, _ = ground(x, y, seed, P)
    z0 = min(z0, gz) - 0.02
    out[0] = x
    out[1] = y
    out[2] = z0
    out[3] = radius
    out[4] = height
    out[5] = kind
    out[6] = _COLONY_CLASS[kind, health]
    out[7] = int(4 * hash01(cx, cy, seed + 27))
    out[8] = 0.75 + 0.25 * hash01(cx, cy, seed + 28)
    out[9] = 3.14159 * hash01(cx, cy, seed + 29)
    out[10] = hash_seed(cx, cy, seed)
    return True


@njit(cache=True)
def hash_seed(cx: int, cy: int, seed: int) -> int:
    return int(hash01(cx, cy, seed + 30) * 1e9)


@njit(cache=True)
def _colony_height(col: np.ndarray, x: float, y: float) -> float:
    """Height of the colony surface at (x, y), or -1e9 outside it."""
    dx = x - col[0]
    dy = y - col[1]
    ca = math.cos(col[9])
    sa = math.sin(col[9])
    u = (dx * ca + dy * sa) / col[8]
    v = -dx * sa + dy * ca
    R = col[3]
    r = math.sqrt(u * u + v * v) / R
    kind = int(col[5])
    s = int(col[10])
    if kind == MASSIVE:
        # lumpy dome; meandering grooves on the surface
        rr = r * (1.0 + 0.18 * (value_noise(2.0 + 3.0 * u / R, 5.0 + 3.0 * v / R, s) - 0.5))
        if rr >= 1.0:
            return -1e9
        groove = 0.012 * abs(math.sin(40.0 * (x + 0.3 * value_noise(x / 0.05, y / 0.05, s + 1) * 0.1) +
                                       25.0 * (fbm(x / 0.08, y / 0.08, s + 2, 2) - 0.5)))
        return col[2] + col[4] * math.sqrt(1.0 - rr * rr) - groove
    if kind == TABLE:
        rr = r * (1.0 + 0.22 * (value_noise(math.atan2(v, u) * 2.0 + 7.0, 1.0, s) - 0.5))
        if rr >= 1.0:
            return -1e9
        # a plate with a slightly raised centre, a rim that curls down, fine branchlet texture
        rim = smoothstep(0.8, 1.0, rr)
        return (col[2] + col[4] * (1.0 - 0.6 * rim) + 0.03 * (1.0 - rr * rr)
                + 0.006 * value_noise(x / 0.015, y / 0.015, s + 3))
    # branching: a low base mound of fused branches plus round-tipped branches
    if r >= 1.0:
        return -1e9
    best = col[2] + 0.35 * col[4] * (1.0 - r * r)
    nb = int(30 + 110 * R * R / 0.25)
    for b in range(nb):
        ang = 6.283 * hash01(b, 1, s)
        rad = R * math.sqrt(hash01(b, 2, s)) * 0.92
        bx = col[0] + rad * math.cos(ang)
        by = col[1] + rad * math.sin(ang)
        rb = 0.016 + 0.014 * hash01(b, 3, s)
        d2 = (x - bx) * (x - bx) + (y - by) * (y - by)
        if d2 < rb * rb:
            hb = col[4] * (1.0 - 0.55 * (rad / R) ** 2) * (0.7 + 0.3 * hash01(b, 4, s))
            best = max(best, col[2] + hb - rb + math.sqrt(rb * rb - d2))
    return best


@njit(cache=True)
def colony_free(x: float, y: float, radius: float, seed: int, P: np.ndarray) -> bool:
    """True if no colony reaches within ``radius`` of (x, y) (checked on a ring and the centre)."""
    G = COLONY_LATTICE_M
    R = COLONY_MAX_RADIUS_M + radius
    col = np.empty(11, np.float64)
    for cy in range(int(math.floor((y - R) / G)), int(math.floor((y + R) / G)) + 1):
        for cx in range(int(math.floor((x - R) / G)), int(math.floor((x + R) / G)) + 1):
            if not colony_at(cx, cy, seed, P, col):
                continue
            for k in range(17):
                px = x if k == 16 else x + radius * math.cos(0.3927 * k)
                py = y if k == 16 else y + radius * math.sin(0.3927 * k)
                if _colony_height(col, px, py) > -1e8:
                    return False
    return True


@njit(cache=True)
def _albedo(cls: int, variant: int, x: float, y: float, tip: float, seed: int, out: np.ndarray) -> None:
    """Node albedo (linear RGB) from class, colony colour variant and cell-scale texture."""
    n1 = fbm(x / 0.25, y / 0.25, seed + 40, 3)
    n2 = value_noise(x / 0.06, y / 0.06, seed + 41)
    k = 0.85 + 0.3 * n1
    r = _PALETTE[cls, variant, 0] * k
    g = _PALETTE[cls, variant, 1] * k
    b = _PALETTE[cls, variant, 2] * k
    if cls == C.MASSIVE_DEAD or cls == C.BRANCHING_DEAD or cls == C.TABLE_DEAD:
        # turf algae creeping over dead skeletons: greenish blotches
        a = smoothstep(0.45, 0.7, fbm(x / 0.12, y / 0.12, seed + 42, 3))
        r = r * (1 - 0.35 * a) + 0.35 * a * 0.42
        g = g * (1 - 0.35 * a) + 0.35 * a * 0.46
        b = b * (1 - 0.35 * a) + 0.35 * a * 0.28
    elif cls == C.BRANCHING_ALIVE or cls == C.TABLE_ALIVE:
        # lighter growing tips
        r += 0.18 * tip * (1 - r)
        g += 0.18 * tip * (1 - g)
        b += 0.18 * tip * (1 - b)
    elif cls == C.MASSIVE_ALIVE:
        spot = smoothstep(0.55, 0.8, n2)
        r *= 1 - 0.25 * spot
        g *= 1 - 0.2 * spot
    elif cls == C.RUBBLE:
        dark = smoothstep(0.5, 0.25, n2)
        r *= 1 - 0.45 * dark
        g *= 1 - 0.45 * dark
        b *= 1 - 0.4 * dark
    elif cls == C.HARD_SUBSTRATE:
        dark = smoothstep(0.6, 0.85, n2)
        r *= 1 - 0.4 * dark
        g *= 1 - 0.4 * dark
        b *= 1 - 0.35 * dark
    out[0] = min(r, 1.0)
    out[1] = min(g, 1.0)
    out[2] = min(b, 1.0)


@njit(cache=True)
def generate_tile(tx: int, ty: int, T: int, seed: int, P: np.ndarray, markers: np.ndarray,
                  marker_half: float):
    """One tile: heights (T+1, T+1) f4 m, classes u1, albedo (T+1, T+1, 3) u1 (linear, x255),
    ambient occlusion u1 (x255) and the height gradient (T+1, T+1, 2) f4 (dh/dx, dh/dy) that
    shading interpolates for smooth normals."""
    cell = P[5]
    pad = 8
    n = T + 1 + 2 * pad
    x0 = (tx * T - pad) * cell
    y0 = (ty * T - pad) * cell
    h = np.empty((n, n), np.float64)
    cls = np.empty((n, n), np.uint8)
    var = np.zeros((n, n), np.uint8)
    tip = np.zeros((n, n), np.float32)
    for i in range(n):
        for j in range(n):
            gh, gc, _ = ground(x0 + j * cell, y0 + i * cell, seed, P)
            h[i, j] = gh
            cls[i, j] = gc
    # colonies whose footprint can reach this tile
    G = COLONY_LATTICE_M
    R = COLONY_MAX_RADIUS_M
    col = np.empty(11, np.float64)
    for cy in range(int(math.floor((y0 - R) / G)), int(math.floor((y0 + n * cell + R) / G)) + 1):
        for cx in range(int(math.floor((x0 - R) / G)), int(math.floor((x0 + n * cell + R) / G)) + 1):
            if not colony_at(cx, cy, seed, P, col):
                continue
            ext = col[3] * 1.3 / min(col[8], 1.0)
            j0 = max(0, int((col[0] - ext - x0) / cell))
            j1 = min(n - 1, int((col[0] + ext - x0) / cell) + 1)
            i0 = max(0, int((col[1] - ext - y0) / cell))
            i1 = min(n - 1, int((col[1] + ext - y0) / cell) + 1)
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    ch = _colony_height(col, x0 + j * cell, y0 + i * cell)
                    if ch > h[i, j]:
                        h[i, j] = ch
                        cls[i, j] = np.uint8(col[6])
                        var[i, j] = np.uint8(col[7])
                        tip[i, j] = min(1.0, max(0.0, (ch - col[2]) / max(col[4], 1e-3)))
    # ground markers: flat plates lying on the ground (they flatten what is under them)
    for m in range(markers.shape[0]):
        mx, my, yaw = markers[m, 1], markers[m, 2], markers[m, 3]
        plate_z = ground(mx, my, seed, P)[0] + 0.01
        ca, sa = math.cos(yaw), math.sin(yaw)
        ext = marker_half * 1.5
        for i in range(max(0, int((my - ext - y0) / cell)), min(n, int((my + ext - y0) / cell) + 2)):
            for j in range(max(0, int((mx - ext - x0) / cell)), min(n, int((mx + ext - x0) / cell) + 2)):
                dx = x0 + j * cell - mx
                dy = y0 + i * cell - my
                u = dx * ca + dy * sa
                v = -dx * sa + dy * ca
                if abs(u) <= marker_half + cell and abs(v) <= marker_half + cell:
                    h[i, j] = plate_z
                if abs(u) <= marker_half and abs(v) <= marker_half:
                    cls[i, j] = C.TRANSECT_TOOLS
    # ambient occlusion: nodes below their neighbourhood's mean height are darker (crevices)
    k = 6
    integ = np.zeros((n + 1, n + 1), np.float64)
    for i in range(n):
        for j in range(n):
            integ[i + 1, j + 1] = h[i, j] + integ[i, j + 1] + integ[i + 1, j] - integ[i, j]
    m = T + 1
    heights = np.empty((m, m), np.float32)
    classes = np.empty((m, m), np.uint8)
    albedo = np.empty((m, m, 3), np.uint8)
    ao = np.empty((m, m), np.uint8)
    grad = np.empty((m, m, 2), np.float32)
    rgb = np.empty(3, np.float64)
    for i in range(m):
        for j in range(m):
            pi, pj = i + pad, j + pad
            a0, a1 = max(0, pi - k), min(n, pi + k + 1)
            b0, b1 = max(0, pj - k), min(n, pj + k + 1)
            mean = (integ[a1, b1] - integ[a0, b1] - integ[a1, b0] + integ[a0, b0]) / ((a1 - a0) * (b1 - b0))
            occ = min(1.0, max(0.3, 1.0 - 3.5 * (mean - h[pi, pj])))
            heights[i, j] = h[pi, pj]
            classes[i, j] = cls[pi, pj]
            _albedo(cls[pi, pj], var[pi, pj], x0 + pj * cell, y0 + pi * cell, tip[pi, pj], seed, rgb)
            for c in range(3):
                albedo[i, j, c] = np.uint8(min(255.0, rgb[c] * 255.0 + 0.5))
            ao[i, j] = np.uint8(occ * 255.0 + 0.5)
            grad[i, j, 0] = (h[pi, pj + 1] - h[pi, pj - 1]) / (2.0 * cell)
            grad[i, j, 1] = (h[pi + 1, pj] - h[pi - 1, pj]) / (2.0 * cell)
    return heights, classes, albedo, ao, grad


def mip_offsets(T: int) -> np.ndarray:
    """Start of each level in a flattened max-mipmap of a T x T-cell tile (level L has (T>>L)² cells)."""
    levels = int(round(math.log2(T)))
    sizes = [(T >> lv) ** 2 for lv in range(levels + 1)]
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


@njit(cache=True)
def max_mipmap(heights: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Max-mipmap of a tile: level 0 is each cell's highest corner node, level L the max over
    2^L x 2^L cells; flattened row-major per level at ``offsets[L]``. Level log2(T) is the tile."""
    T = heights.shape[0] - 1
    out = np.empty(offsets[-1], np.float32)
    for i in range(T):
        for j in range(T):
            out[i * T + j] = max(max(heights[i, j], heights[i, j + 1]), max(heights[i + 1, j], heights[i + 1, j + 1]))
    n = T
    for lv in range(1, offsets.shape[0] - 1):
        src = offsets[lv - 1]
        dst = offsets[lv]
        m = n // 2
        for i in range(m):
            for j in range(m):
                a = max(out[src + (2 * i) * n + 2 * j], out[src + (2 * i) * n + 2 * j + 1])
                b = max(out[src + (2 * i + 1) * n + 2 * j], out[src + (2 * i + 1) * n + 2 * j + 1])
                out[dst + i * m + j] = max(a, b)
        n = m
    return out


class TilePool:
    """A bounded cache of tiles packed into slot arrays the numba renderer can index.

    ``ensure(tiles)`` makes the given tiles resident (generating what is missing, evicting the least
    recently used) and returns a lookup table ``lut[ty - ty0, tx - tx0] -> slot`` (-1 = absent).
    Memory is ``capacity`` tiles, whatever the dive's length.
    """

    def __init__(self, params: SceneParams, layout: Layout, capacity: int = 192):
        self.params = params
        self.layout = layout
        self.P = params.as_array()
        self.T = params.tile_nodes
        if self.T < 2 or self.T & (self.T - 1):
            raise ValueError("tile_nodes must be a power of two")
        m = self.T + 1
        self.capacity = capacity
        self.heights = np.zeros((capacity, m, m), np.float32)
        self.classes = np.zeros((capacity, m, m), np.uint8)
        self.albedo = np.zeros((capacity, m, m, 3), np.uint8)
        self.ao = np.zeros((capacity, m, m), np.uint8)
        self.grad = np.zeros((capacity, m, m, 2), np.float32)
        self.mip_offsets = mip_offsets(self.T)
        self.mips = np.full((capacity, self.mip_offsets[-1]), -1e9, np.float32)
        self.hmin = np.zeros(capacity, np.float32)
        self._slots: OrderedDict[tuple[int, int], int] = OrderedDict()
        self._free = list(range(capacity - 1, -1, -1))
        self.generated = 0

    def _markers_near(self, tx: int, ty: int) -> np.ndarray:
        mk = self.layout.marker_array()
        if not len(mk):
            return mk
        size = self.T * self.params.cell_m
        cx, cy = (tx + 0.5) * size, (ty + 0.5) * size
        near = (np.abs(mk[:, 1] - cx) < size) & (np.abs(mk[:, 2] - cy) < size)
        return np.ascontiguousarray(mk[near])

    def tile_arrays(self, tx: int, ty: int):
        """Generate one tile outside the pool (heights, classes, albedo, ao, grad)."""
        return generate_tile(tx, ty, self.T, self.params.seed, self.P, self._markers_near(tx, ty),
                             self.layout.marker_side_m * 4.0 / 6.0)

    def ensure(self, tiles) -> tuple[np.ndarray, int, int]:
        tiles = sorted(set(tiles))
        if len(tiles) > self.capacity:
            raise ValueError(f"{len(tiles)} tiles in view exceed the pool's {self.capacity}")
        for key in tiles:
            if key in self._slots:
                self._slots.move_to_end(key)
        wanted = set(tiles)
        for key in tiles:
            if key in self._slots:
                continue
            if not self._free:
                for old in self._slots:
                    if old not in wanted:
                        break
                self._free.append(self._slots.pop(old))
            slot = self._free.pop()
            h, c, a, o, g = self.tile_arrays(*key)
            self.heights[slot], self.classes[slot], self.albedo[slot], self.ao[slot], self.grad[slot] = h, c, a, o, g
            self.mips[slot] = max_mipmap(h, self.mip_offsets)
            self.hmin[slot] = h.min()
            self._slots[key] = slot
            self.generated += 1
        txs = [t[0] for t in tiles]
        tys = [t[1] for t in tiles]
        tx0, ty0 = min(txs), min(tys)
        lut = np.full((max(tys) - ty0 + 1, max(txs) - tx0 + 1), -1, np.int32)
        for key in tiles:
            lut[key[1] - ty0, key[0] - tx0] = self._slots[key]
        return lut, tx0, ty0

    def height_range(self, lut: np.ndarray) -> tuple[float, float]:
        """Lowest and highest seabed point over the tiles of ``lut`` (the ray marcher's slab)."""
        slots = lut[lut >= 0]
        return float(self.hmin[slots].min()), float(self.mips[slots, -1].max())
