"""Numba ray caster for the procedural reef: RGB as a GoPro would see it, z-depth and class labels.

Image formation (per colour channel c, linear light):
    J = albedo · ao · E_c(z) · (ambient + (1 - ambient) · max(0, n·l) · (1 + caustics))
    I = J · exp(-β_c d) + B_c · (1 - exp(-β_c d))
with E_c(z) = exp(-β_c (z_surface - z)) the sunlight left at the point's depth below the surface,
d the distance along the ray, B the veiling light (backscatter). Far surfaces fade into the water
colour before ``visibility_m``; rays that hit nothing within it are open water (class background).
Sensor noise is added per pixel from a hash of (seed, frame, pixel), so a frame renders the same
whatever order frames are rendered in. Motion blur and compression are applied after the kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .. import classes as C
from .noise import hash_u32, smoothstep, value_noise
from .world import DETAIL, TAPE_Y_MAX, tape_y

# The kernels use numba's error_model="numpy": no ZeroDivisionError check (and branch) on every
# division. Every divisor below is guarded or positive; a zero would give inf/nan, not an exception.


@dataclass(frozen=True)
class Optics:
    """Water, light and sensor. ``turbidity`` scales attenuation and backscatter together."""

    turbidity: float = 1.0
    beta: tuple[float, float, float] = (0.30, 0.085, 0.065)  # attenuation per metre at turbidity 1 (R, G, B)
    backscatter: tuple[float, float, float] = (0.015, 0.09, 0.14)  # veiling light colour (linear)
    visibility_m: float = 14.0  # beyond this distance everything is water
    sun: tuple[float, float, float] = (0.35, 0.2, 0.91)  # direction to the sun (world)
    ambient: float = 0.4
    caustics: float = 0.7  # strength of the moving caustic pattern (0 = off)
    gain: float = 1.5  # exposure
    white_balance: float = 0.7  # how far the camera's auto white balance undoes the water's colour cast
    noise: float = 0.012  # sensor noise std (linear units)
    motion_blur: bool = True
    exposure_s: float = 1.0 / 120.0

    def as_array(self, water_depth_m: float) -> np.ndarray:
        sun = np.asarray(self.sun, np.float64)
        sun = sun / np.linalg.norm(sun)
        t = self.turbidity
        beta = np.asarray(self.beta) * t
        # per-channel gains of an auto white balance tuned to the seabed's depth below the surface
        down = np.exp(-beta * water_depth_m)
        wb = (down[1] / np.maximum(down, 1e-6)) ** self.white_balance
        return np.array([
            *beta, *(np.asarray(self.backscatter) * min(1.0, 0.35 + 0.65 * t)),
            self.visibility_m, *sun, self.ambient, self.caustics, self.noise, water_depth_m,
            *(self.gain * wb),
        ], dtype=np.float64)


# indices into the optics vector
_BETA, _BACK, _VIS, _SUN, _AMB, _CAUS, _NOISE, _SURF, _GAIN = 0, 3, 6, 7, 10, 11, 12, 13, 14

# fish colour patterns: base and stripe colours (linear RGB)
FISH_COLORS = np.array([
    [[0.85, 0.75, 0.15], [0.15, 0.12, 0.08]],  # yellow with dark bars
    [[0.15, 0.30, 0.70], [0.80, 0.85, 0.90]],  # blue and white
    [[0.70, 0.72, 0.75], [0.40, 0.42, 0.45]],  # silver
    [[0.85, 0.45, 0.15], [0.95, 0.95, 0.95]],  # orange and white
    [[0.35, 0.25, 0.20], [0.60, 0.55, 0.45]],  # brown grouper-ish
], dtype=np.float32)


# linear [0, 1] in 4096 steps -> sRGB-like gamma 1/2.2, uint8
_GAMMA = np.round(255.0 * np.linspace(0.0, 1.0, 4096) ** (1 / 2.2)).astype(np.uint8)


@njit(cache=True, inline="always", error_model="numpy")
def _lookup(x, y, lut, tx0, ty0, LT, cell):
    """Slot and local node coordinates of the cell containing (x, y); slot -1 if not resident.
    Tiles are 2**LT nodes a side: shifts and masks, not integer divisions (floor for negative too)."""
    gx = x / cell
    gy = y / cell
    fx = math.floor(gx)
    fy = math.floor(gy)
    ix = int(fx)
    iy = int(fy)
    tx = ix >> LT
    ty = iy >> LT
    lx = tx - tx0
    ly = ty - ty0
    if lx < 0 or ly < 0 or ly >= lut.shape[0] or lx >= lut.shape[1]:
        return -1, 0, 0, 0.0, 0.0
    mask = (1 << LT) - 1
    return lut[ly, lx], ix & mask, iy & mask, gx - fx, gy - fy


@njit(cache=True, error_model="numpy")
def height_at(x, y, lut, tx0, ty0, heights, T, cell):
    """Bilinear seabed height at (x, y); -1e9 where no tile is resident. T: nodes per tile side."""
    s, j, i, fx, fy = _lookup(x, y, lut, tx0, ty0, int(round(math.log2(T))), cell)
    if s < 0:
        return -1e9
    h00 = heights[s, i, j]
    h01 = heights[s, i, j + 1]
    h10 = heights[s, i + 1, j]
    h11 = heights[s, i + 1, j + 1]
    return (h00 + (h01 - h00) * fx) * (1.0 - fy) + (h10 + (h11 - h10) * fx) * fy


@njit(cache=True, error_model="numpy")
def heights_at(xs, ys, lut, tx0, ty0, heights, T, cell):
    """height_at for arrays of points (NaN where no tile is resident)."""
    out = np.empty(xs.shape[0], np.float64)
    for i in range(xs.shape[0]):
        h = height_at(xs[i], ys[i], lut, tx0, ty0, heights, T, cell)
        out[i] = h if h > -1e8 else np.nan
    return out


@njit(cache=True, inline="always", error_model="numpy")
def _cell_hit(ox, oy, oz, dx, dy, dz, ta, tb, x0, y0, cell, h00, h01, h10, h11):
    """Smallest t in [ta, tb] where the ray meets the bilinear patch of one cell, or -1.

    Along the ray, z(t) - h(s(t), r(t)) is a quadratic in t (s, r: the cell's local coordinates),
    so the crossing is solved exactly rather than sampled.
    """
    inv = 1.0 / cell
    s0 = (ox + ta * dx - x0) * inv
    r0 = (oy + ta * dy - y0) * inv
    ds = dx * inv
    dr = dy * inv
    b = h01 - h00
    c = h10 - h00
    d = h00 - h01 - h10 + h11
    A = -d * ds * dr
    B = dz - b * ds - c * dr - d * (s0 * dr + r0 * ds)
    C = oz + ta * dz - (h00 + b * s0 + c * r0 + d * s0 * r0)
    if C <= 0.0:
        return ta
    tau_max = tb - ta
    if abs(A) < 1e-12:
        if B >= 0.0:
            return -1.0
        tau = -C / B
        return ta + tau if tau <= tau_max else -1.0
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return -1.0
    sq = math.sqrt(disc)
    q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
    r1 = q / A
    r2 = C / q if q != 0.0 else 1e30
    lo = min(r1, r2)
    hi = max(r1, r2)
    if 0.0 <= lo <= tau_max:
        return ta + lo
    if 0.0 <= hi <= tau_max:
        return ta + hi
    return -1.0


@njit(cache=True, fastmath=True, error_model="numpy")
def march(ox, oy, oz, dx, dy, dz, tmax, zmin, zmax, lut, tx0, ty0, heights, mips, offs, T, LT, cell,
          t_start=0.0, level0=-1):
    """First t in [t_start, tmax] where o + t d meets the seabed, or -1 (nothing before t_start
    may be in the way: see cone_start). The walk begins at mip level ``level0`` (-1 = the tile).

    Max-mipmap traversal (after Tevs et al. 2008): a node whose highest point is below the ray over
    the node's extent is skipped whole; otherwise the walk descends, down to single cells, which are
    intersected exactly. After a skip it climbs to the largest node the ray has newly entered (the
    ancestors it shares with the skipped node were already found not skippable).
    """
    t = t_start
    t1 = tmax
    if abs(dz) < 1e-12:
        if oz > zmax or oz < zmin:
            return -1.0
    else:
        ta = (zmax - oz) / dz
        tb = (zmin - oz) / dz
        if ta > tb:
            ta, tb = tb, ta
        t = max(t, ta)
        t1 = min(t1, tb)
    if t >= t1:
        return -1.0
    inv_c = 1.0 / cell
    idx = 1.0 / dx if abs(dx) > 1e-12 else 0.0
    idy = 1.0 / dy if abs(dy) > 1e-12 else 0.0
    # boundary offsets: which side of a node the ray leaves through
    sx = 1 if idx > 0.0 else 0
    sy = 1 if idy > 0.0 else 0
    eps = 1e-7
    level = LT if level0 < 0 else level0
    ny_lut = lut.shape[0]
    nx_lut = lut.shape[1]
    mask = T - 1
    gx_old = 0
    gy_old = 0
    climb = False
    tx_c = -(1 << 40)
    ty_c = 0
    slot = -1
    for _ in range(20000):
        if t >= t1:
            return -1.0
        gx = int(math.floor((ox + t * dx) * inv_c))
        gy = int(math.floor((oy + t * dy) * inv_c))
        if climb:
            while level < LT and ((gx >> (level + 1)) != (gx_old >> (level + 1)) or
                                  (gy >> (level + 1)) != (gy_old >> (level + 1))):
                level += 1
        tx = gx >> LT
        ty = gy >> LT
        if tx != tx_c or ty != ty_c:
            tx_c = tx
            ty_c = ty
            lx = tx - tx0
            ly = ty - ty0
            slot = -1
            if 0 <= lx < nx_lut and 0 <= ly < ny_lut:
                slot = lut[ly, lx]
        if slot < 0:
            level = LT  # no tile here: skip it whole
        z_t = oz + t * dz
        # descend while the node under o + t d is not skippable: t (and so gx, gy) stay put
        while True:
            cl = cell * (1 << level)
            tex = (((gx >> level) + sx) * cl - ox) * idx if idx != 0.0 else 1e30
            tey = (((gy >> level) + sy) * cl - oy) * idy if idy != 0.0 else 1e30
            t_exit = min(tex, tey, t1)
            if slot < 0:
                break
            z_low = min(z_t, oz + t_exit * dz)
            if z_low > mips[slot, offs[level] + ((gy & mask) >> level) * (T >> level) + ((gx & mask) >> level)]:
                break
            if level == 0:
                j = gx & mask
                i = gy & mask
                th = _cell_hit(ox, oy, oz, dx, dy, dz, t, t_exit, gx * cell, gy * cell, cell, heights[slot, i, j],
                               heights[slot, i, j + 1], heights[slot, i + 1, j], heights[slot, i + 1, j + 1])
                if th >= 0.0:
                    return th
                break
            level -= 1
        t = t_exit + eps
        gx_old = gx
        gy_old = gy
        climb = True
    return -1.0


@njit(cache=True, inline="always", error_model="numpy")
def _node_max(nx, ny, level, lut, tx0, ty0, mips, offs, T, LT):
    """Max-mip value of global node (nx, ny) at ``level``; -1e30 where no tile is resident."""
    shift = LT - level
    lx = (nx >> shift) - tx0
    ly = (ny >> shift) - ty0
    if lx < 0 or ly < 0 or ly >= lut.shape[0] or lx >= lut.shape[1]:
        return -1e30
    s = lut[ly, lx]
    if s < 0:
        return -1e30
    side = T >> level
    return mips[s, offs[level] + (ny & (side - 1)) * side + (nx & (side - 1))]


@njit(cache=True, fastmath=True, error_model="numpy")
def cone_start(ox, oy, oz, ax, ay, az, tan_theta, smax, lut, tx0, ty0, mips, offs, T, LT, cell, s0=0.0, level0=-1):
    """How far a cone of rays (apex o, unit axis a, half-angle atan(tan_theta)) is provably clear.

    The axis walks the max-mipmap like ``march``, but a node is skipped only if the lowest point of
    the cone's cross-section stays above the highest point of every node under its footprint (the
    axis' segment in the node, grown by the radius r <= one node: at most the node and its 8
    neighbours). The walk stops at the level where r outgrows a node. Returns (distance, level):
    every ray inside the cone meets nothing closer than that distance, and may start its own walk
    there at that level.
    A cone inside another may go on from the outer cone's (distance, level): ``s0``, ``level0``.
    """
    inv_c = 1.0 / cell
    iax = 1.0 / ax if abs(ax) > 1e-12 else 0.0
    iay = 1.0 / ay if abs(ay) > 1e-12 else 0.0
    sx = 1 if iax > 0.0 else 0
    sy = 1 if iay > 0.0 else 0
    s = s0
    level = LT if level0 < 0 else level0
    gx_old = 0
    gy_old = 0
    climb = False
    for _ in range(4000):
        if s >= smax:
            return smax, LT
        gx = int(math.floor((ox + s * ax) * inv_c))
        gy = int(math.floor((oy + s * ay) * inv_c))
        if climb:
            while level < LT and ((gx >> (level + 1)) != (gx_old >> (level + 1)) or
                                  (gy >> (level + 1)) != (gy_old >> (level + 1))):
                level += 1
            climb = False
        nx = gx >> level
        ny = gy >> level
        cl = cell * (1 << level)
        sex = ((nx + sx) * cl - ox) * iax if iax != 0.0 else 1e30
        sey = ((ny + sy) * cl - oy) * iay if iay != 0.0 else 1e30
        s_exit = min(sex, sey, smax)
        r = s_exit * tan_theta
        if r > cl:
            return s, min(LT, level + 1)
        z_low = oz + min(s * az, s_exit * az) - r
        # the nodes under the cone's footprint: the axis segment's box grown by r (r <= cl: at most
        # the node and its 8 neighbours)
        xa = ox + s * ax
        xb = ox + s_exit * ax
        ya = oy + s * ay
        yb = oy + s_exit * ay
        inv_cl = 1.0 / cl
        m = -1e30
        for jy in range(int(math.floor((min(ya, yb) - r) * inv_cl)), int(math.floor((max(ya, yb) + r) * inv_cl)) + 1):
            for jx in range(int(math.floor((min(xa, xb) - r) * inv_cl)), int(math.floor((max(xa, xb) + r) * inv_cl)) + 1):
                m = max(m, _node_max(jx, jy, level, lut, tx0, ty0, mips, offs, T, LT))
        if z_low > m:
            s = s_exit + 1e-7
            gx_old = gx
            gy_old = gy
            climb = True
            continue
        if level > 0 and r <= 0.5 * cl:
            level -= 1
            continue
        return s, level
    return s, level


# exp and sin inline: libm's are calls the kernel makes ~9 times a pixel; these agree with them to
# ~1e-11 (exp, relative) and ~6e-8 (sin, absolute), far below the 8-bit output (tests/test_synth.py)
_POW2 = 2.0 ** np.arange(-1000, 1001, dtype=np.float64)


@njit(cache=True, inline="always", error_model="numpy")
def _exp(x):
    """e**x for x in [-690, 690]: 2**n (table) times a degree-9 Taylor polynomial on |r| <= ln2 / 2."""
    n = math.floor(x * 1.4426950408889634 + 0.5)
    r = (x - n * 0.693145751953125) - n * 1.4286068203094173e-06
    p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6 + r * (1.0 / 24 + r * (1.0 / 120 + r * (1.0 / 720 + r * (1.0 / 5040 + r * (1.0 / 40320 + r / 362880))))))))
    return p * _POW2[min(2000, max(0, int(n) + 1000))]


@njit(cache=True, inline="always", error_model="numpy")
def _sin(x):
    """sin x: x reduced by k pi (Cody-Waite, two parts), an odd degree-11 Taylor polynomial on |r| <= pi / 2."""
    k = math.floor(x * 0.3183098861837907 + 0.5)
    r = (x - k * 3.140625) - k * 9.67653589793e-4
    r2 = r * r
    p = r * (1.0 + r2 * (-0.16666666666666666 + r2 * (8.333333333333333e-3 + r2 * (-1.984126984126984e-4 + r2 * (2.7557319223985893e-6 - r2 * 2.505210838544172e-8)))))
    return -p if int(k) & 1 else p


@njit(cache=True, inline="always", error_model="numpy")
def _caustic(x, y, depth_below_surface, time, strength, seed):
    if strength <= 0.0:
        return 0.0
    # ridges of a drifting, time-warped noise: bright thin lines that wander like caustics
    a = value_noise(x / 0.3 + 0.21 * time + 0.3 * _sin(1.3 * time + 4.0 * y),
                    y / 0.3 - 0.13 * time + 0.3 * _sin(1.1 * time + 4.0 * x), seed + 70)
    ra = 1.0 - abs(2.0 * a - 1.0)
    ra2 = ra * ra
    ra4 = ra2 * ra2
    return 2.0 * strength * ra4 * ra4 * _exp(-0.12 * depth_below_surface)


@njit(cache=True, inline="always", error_model="numpy")
def _gauss(seed, frame, u, v, c):
    # sum of two 16-bit uniforms from one hash, scaled to unit variance: cheap, deterministic
    h = hash_u32(u * 3 + c, v, seed * 7919 + frame)
    return ((h & 0xFFFF) + (h >> 16) - 65535.0) * (2.449489742783178 / 65536.0)


@njit(cache=True, error_model="numpy")
def _fish_hit(f, ox, oy, oz, dx, dy, dz):
    """Nearest positive t where the ray meets fish ellipsoid f (row of the fish table), or -1."""
    px = ox - f[0]
    py = oy - f[1]
    pz = oz - f[2]
    # fish frame = R^T (world): R columns are the fish axes in world
    lpx = (f[3] * px + f[6] * py + f[9] * pz) / f[12]
    lpy = (f[4] * px + f[7] * py + f[10] * pz) / f[13]
    lpz = (f[5] * px + f[8] * py + f[11] * pz) / f[14]
    ldx = (f[3] * dx + f[6] * dy + f[9] * dz) / f[12]
    ldy = (f[4] * dx + f[7] * dy + f[10] * dz) / f[13]
    ldz = (f[5] * dx + f[8] * dy + f[11] * dz) / f[14]
    a = ldx * ldx + ldy * ldy + ldz * ldz
    b = 2.0 * (lpx * ldx + lpy * ldy + lpz * ldz)
    c = lpx * lpx + lpy * lpy + lpz * lpz - 1.0
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return -1.0
    sq = math.sqrt(disc)
    t = (-b - sq) / (2.0 * a)
    if t <= 1e-6:
        t = (-b + sq) / (2.0 * a)
    return t if t > 1e-6 else -1.0


@njit(cache=True, error_model="numpy")
def _marker_at(x, y, markers, bits, half_plate):
    """(index, is_black) of the marker plate under (x, y), or (-1, False)."""
    for m in range(markers.shape[0]):
        ddx = x - markers[m, 1]
        ddy = y - markers[m, 2]
        if ddx * ddx + ddy * ddy > 2.0 * half_plate * half_plate:
            continue
        ca = math.cos(markers[m, 3])
        sa = math.sin(markers[m, 3])
        u = ddx * ca + ddy * sa
        v = -ddx * sa + ddy * ca
        if abs(u) > half_plate or abs(v) > half_plate:
            continue
        module = half_plate / 4.0  # plate = 8 modules: 6 of marker + 1 white quiet zone each side
        col = int(math.floor((u + 3.0 * module) / module))
        row = int(math.floor((3.0 * module - v) / module))
        if 0 <= col < 6 and 0 <= row < 6:
            return m, bits[m, row, col] == 0
        return m, False
    return -1, False


BLOCK = 16  # pixels per side of the blocks that share a cone pre-pass
SUB = BLOCK // 2  # ... and of their quarters, whose narrower cones go on from where the block's stopped


@njit(cache=True, inline="always", error_model="numpy")
def _block_cone(rays, R, v0, v1, u0, u1):
    """World axis (unit) and tan(half-angle) of a cone that holds the rays of pixels [v0, v1) x [u0, u1):
    the axis through the mean of the corner rays, opening to the widest corner."""
    ax = 0.0
    ay = 0.0
    az = 0.0
    for cv in (v0, v1 - 1):
        for cu in (u0, u1 - 1):
            n = math.sqrt(rays[cv, cu, 0] ** 2 + rays[cv, cu, 1] ** 2 + 1.0)
            ax += rays[cv, cu, 0] / n
            ay += rays[cv, cu, 1] / n
            az += 1.0 / n
    n = math.sqrt(ax * ax + ay * ay + az * az)
    ax /= n
    ay /= n
    az /= n
    cos_min = 1.0
    for cv in (v0, v1 - 1):
        for cu in (u0, u1 - 1):
            n = math.sqrt(rays[cv, cu, 0] ** 2 + rays[cv, cu, 1] ** 2 + 1.0)
            cos_min = min(cos_min, (rays[cv, cu, 0] * ax + rays[cv, cu, 1] * ay + az) / n)
    theta = math.acos(min(1.0, cos_min)) * 1.05 + 1e-6
    return (R[0, 0] * ax + R[0, 1] * ay + R[0, 2] * az, R[1, 0] * ax + R[1, 1] * ay + R[1, 2] * az,
            R[2, 0] * ax + R[2, 1] * ay + R[2, 2] * az, math.tan(theta))


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def render_frame(rays, R, o, lut, tx0, ty0, heights, classes, albedo, ao, grad, mips, offs, T, cell, zmin, zmax,
                 opt, fish, fish_box, markers, marker_bits, half_plate, tape, seed, time, frame,
                 out_rgb, out_depth, out_label):
    """Render one frame.

    rays (H, W, 3) f4: camera-frame pixel rays with z = 1 (see Camera.pixel_rays).
    R (3, 3), o (3,): camera-to-world rotation and camera centre (world, metres).
    out_rgb (H, W, 3) u1 sRGB; out_depth (H, W) f4 z-depth in metres, 0 = open water;
    out_label (H, W) u1 class ids.

    Each BLOCK x BLOCK block of pixels first walks one cone that holds all its rays (cone_start),
    then each of its quarters walks a narrower cone on from there, so the rays begin their own walk
    near the surface instead of at the top of the mipmap.
    """
    H, W = rays.shape[0], rays.shape[1]
    LT = offs.shape[0] - 2  # log2(T)
    vis = opt[_VIS]
    nbv = (H + BLOCK - 1) // BLOCK
    nbu = (W + BLOCK - 1) // BLOCK
    cone_s = np.empty(((H + SUB - 1) // SUB, (W + SUB - 1) // SUB), np.float64)
    cone_level = np.empty(((H + SUB - 1) // SUB, (W + SUB - 1) // SUB), np.int64)
    half = (nbv + 1) // 2
    for brow in prange(nbv):
        # even block rows first, then odd ones: each thread's half of the range gets its share of
        # the costly rows near the horizon
        bv = 2 * brow if brow < half else 2 * (brow - half) + 1
        v0 = bv * BLOCK
        v1 = min(H, v0 + BLOCK)
        for bu in range(nbu):
            u0 = bu * BLOCK
            u1 = min(W, u0 + BLOCK)
            wx, wy, wz, tt = _block_cone(rays, R, v0, v1, u0, u1)
            s0, l0 = cone_start(o[0], o[1], o[2], wx, wy, wz, tt, vis, lut, tx0, ty0, mips, offs, T, LT, cell)
            # the block's four quarters: narrower cones, each walked on from where the block's stopped
            for q in range(4):
                a0 = v0 + (q >> 1) * SUB
                b0 = u0 + (q & 1) * SUB
                if a0 < v1 and b0 < u1:
                    wx, wy, wz, tt = _block_cone(rays, R, a0, min(v1, a0 + SUB), b0, min(u1, b0 + SUB))
                    cone_s[a0 // SUB, b0 // SUB], cone_level[a0 // SUB, b0 // SUB] = cone_start(
                        o[0], o[1], o[2], wx, wy, wz, tt, vis, lut, tx0, ty0, mips, offs, T, LT, cell, s0, l0)
    surf = opt[_SURF]
    # per row, the fish whose screen box spans it
    F = fish.shape[0]
    row_fish = np.empty((H, max(F, 1)), np.int64)
    row_nfish = np.zeros(H, np.int64)
    for f in range(F):
        for v in range(max(0, fish_box[f, 1]), min(H - 1, fish_box[f, 3]) + 1):
            row_fish[v, row_nfish[v]] = f
            row_nfish[v] += 1
    # one box around all marker plates, and over it a grid of cells one half-plate wide holding
    # the plate that may reach into each (-1 none, -2 several): a seabed hit inside the box tests
    # at most that one plate instead of all of them
    mk_box = np.array([1e30, -1e30, 1e30, -1e30])
    reach = 1.5 * half_plate  # > the plate's half-diagonal, the radius _marker_at tests first
    M = markers.shape[0]
    for m in range(M):
        mk_box[0] = min(mk_box[0], markers[m, 1] - reach)
        mk_box[1] = max(mk_box[1], markers[m, 1] + reach)
        mk_box[2] = min(mk_box[2], markers[m, 2] - reach)
        mk_box[3] = max(mk_box[3], markers[m, 2] + reach)
    mk_nx = int((mk_box[1] - mk_box[0]) / half_plate) + 1 if M > 0 else 1
    mk_ny = int((mk_box[3] - mk_box[2]) / half_plate) + 1 if M > 0 else 1
    mk_grid = np.full((mk_ny, mk_nx), -1, np.int64)
    for m in range(M):
        cx0 = int((markers[m, 1] - reach - mk_box[0]) / half_plate)
        cx1 = min(mk_nx - 1, int((markers[m, 1] + reach - mk_box[0]) / half_plate))
        cy0 = int((markers[m, 2] - reach - mk_box[2]) / half_plate)
        cy1 = min(mk_ny - 1, int((markers[m, 2] + reach - mk_box[2]) / half_plate))
        for cy in range(max(0, cy0), cy1 + 1):
            for cx in range(max(0, cx0), cx1 + 1):
                mk_grid[cy, cx] = m if mk_grid[cy, cx] == -1 else -2
    half_rows = (H + 1) // 2
    for row in prange(H):
        v = 2 * row if row < half_rows else 2 * (row - half_rows) + 1
        for u in range(W):
            rx = rays[v, u, 0]
            ry = rays[v, u, 1]
            dx = R[0, 0] * rx + R[0, 1] * ry + R[0, 2]
            dy = R[1, 0] * rx + R[1, 1] * ry + R[1, 2]
            dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2]
            norm = math.sqrt(rx * rx + ry * ry + 1.0)  # distance per unit of depth
            tmax = vis / norm
            t = march(o[0], o[1], o[2], dx, dy, dz, tmax, zmin, zmax, lut, tx0, ty0, heights, mips, offs, T, LT, cell,
                      cone_s[v // SUB, u // SUB] / norm, cone_level[v // SUB, u // SUB])
            # fish in front of the seabed? (only those whose box spans this row)
            fi = -1
            for q in range(row_nfish[v]):
                f = row_fish[v, q]
                if u < fish_box[f, 0] or u > fish_box[f, 2]:
                    continue
                tf = _fish_hit(fish[f], o[0], o[1], o[2], dx, dy, dz)
                if tf > 0.0 and tf < tmax and (t < 0.0 or tf < t):
                    t = tf
                    fi = f
            wr = opt[_BACK] * (0.75 + 0.5 * max(0.0, dz / norm))
            wg = opt[_BACK + 1] * (0.75 + 0.5 * max(0.0, dz / norm))
            wb = opt[_BACK + 2] * (0.75 + 0.5 * max(0.0, dz / norm))
            if t < 0.0:
                r, g, b = wr, wg, wb
                out_depth[v, u] = 0.0
                out_label[v, u] = C.BACKGROUND
            else:
                px = o[0] + t * dx
                py = o[1] + t * dy
                pz = o[2] + t * dz
                if fi >= 0:
                    fr = fish[fi]
                    # normal of the ellipsoid, and a stripe pattern along the body
                    qx = px - fr[0]
                    qy = py - fr[1]
                    qz = pz - fr[2]
                    lx = fr[3] * qx + fr[6] * qy + fr[9] * qz
                    ly = fr[4] * qx + fr[7] * qy + fr[10] * qz
                    lz = fr[5] * qx + fr[8] * qy + fr[11] * qz
                    gx = lx / (fr[12] * fr[12])
                    gy = ly / (fr[13] * fr[13])
                    gz = lz / (fr[14] * fr[14])
                    nx = fr[3] * gx + fr[4] * gy + fr[5] * gz
                    ny = fr[6] * gx + fr[7] * gy + fr[8] * gz
                    nz = fr[9] * gx + fr[10] * gy + fr[11] * gz
                    pat = int(fr[15])
                    stripe = 0.5 + 0.5 * math.sin(lx / fr[12] * 9.0 + fr[16])
                    mix = smoothstep(0.55, 0.8, stripe)
                    ar = FISH_COLORS[pat, 0, 0] * (1 - mix) + FISH_COLORS[pat, 1, 0] * mix
                    ag = FISH_COLORS[pat, 0, 1] * (1 - mix) + FISH_COLORS[pat, 1, 1] * mix
                    ab = FISH_COLORS[pat, 0, 2] * (1 - mix) + FISH_COLORS[pat, 1, 2] * mix
                    occ = 1.0
                    label = C.FISH
                    caus = 0.0
                else:
                    s, j, i, fx, fy = _lookup(px, py, lut, tx0, ty0, LT, cell)
                    jn = j + (1 if fx >= 0.5 else 0)
                    i_n = i + (1 if fy >= 0.5 else 0)
                    label = classes[s, i_n, jn]
                    w00 = (1.0 - fx) * (1.0 - fy)
                    w01 = fx * (1.0 - fy)
                    w10 = (1.0 - fx) * fy
                    w11 = fx * fy
                    ar = (w00 * albedo[s, i, j, 0] + w01 * albedo[s, i, j + 1, 0] + w10 * albedo[s, i + 1, j, 0] + w11 * albedo[s, i + 1, j + 1, 0]) / 255.0
                    ag = (w00 * albedo[s, i, j, 1] + w01 * albedo[s, i, j + 1, 1] + w10 * albedo[s, i + 1, j, 1] + w11 * albedo[s, i + 1, j + 1, 1]) / 255.0
                    ab = (w00 * albedo[s, i, j, 2] + w01 * albedo[s, i, j + 1, 2] + w10 * albedo[s, i + 1, j, 2] + w11 * albedo[s, i + 1, j + 1, 2]) / 255.0
                    occ = (w00 * ao[s, i, j] + w01 * ao[s, i, j + 1] + w10 * ao[s, i + 1, j] + w11 * ao[s, i + 1, j + 1]) / 255.0
                    # fine texture below the node spacing, so close-ups are not blurry
                    amp = DETAIL[label]
                    if amp > 0.0:
                        dn = value_noise(px / 0.008, py / 0.008, seed + 60) - 0.5
                        dn += 0.5 * (value_noise(px / 0.003, py / 0.003, seed + 61) - 0.5)
                        k = 1.0 + amp * dn
                        ar *= k
                        ag *= k
                        ab *= k
                    mi, black = -1, False
                    if mk_box[0] <= px <= mk_box[1] and mk_box[2] <= py <= mk_box[3]:
                        g = mk_grid[min(mk_ny - 1, int((py - mk_box[2]) / half_plate)),
                                    min(mk_nx - 1, int((px - mk_box[0]) / half_plate))]
                        if g == -2:
                            mi, black = _marker_at(px, py, markers, marker_bits, half_plate)
                        elif g >= 0:
                            mi, black = _marker_at(px, py, markers[g:g + 1], marker_bits[g:g + 1], half_plate)
                    if mi >= 0:
                        label = C.TRANSECT_TOOLS
                        ar = ag = ab = 0.04 if black else 0.85
                        occ = 1.0
                    elif tape[0] <= px <= tape[1] and abs(py) < TAPE_Y_MAX + tape[2] and abs(py - tape_y(px, seed)) < tape[2]:
                        label = C.TRANSECT_LINE
                        tick = (px - tape[0]) / 0.1
                        tick = tick - math.floor(tick)
                        metre = (px - tape[0]) - math.floor(px - tape[0])
                        if tick < 0.05 or metre < 0.012:
                            ar = ag = ab = 0.05
                        else:
                            ar, ag, ab = 0.9, 0.86, 0.62
                    # surface normal from the interpolated node gradients
                    nx = -(w00 * grad[s, i, j, 0] + w01 * grad[s, i, j + 1, 0] + w10 * grad[s, i + 1, j, 0] + w11 * grad[s, i + 1, j + 1, 0])
                    ny = -(w00 * grad[s, i, j, 1] + w01 * grad[s, i, j + 1, 1] + w10 * grad[s, i + 1, j, 1] + w11 * grad[s, i + 1, j + 1, 1])
                    nz = 1.0
                    caus = _caustic(px, py, surf - pz, time, opt[_CAUS], seed)
                nn = math.sqrt(nx * nx + ny * ny + nz * nz)
                ndl = max(0.0, (nx * opt[_SUN] + ny * opt[_SUN + 1] + nz * opt[_SUN + 2]) / nn)
                light = (opt[_AMB] + (1.0 - opt[_AMB]) * ndl * (1.0 + caus)) * occ
                dist = t * norm
                down = max(0.0, surf - pz)
                # sunlight down to the point (E), then the view path: one exp for both is exp(-b(d+z))
                tr = _exp(-opt[_BETA] * dist)
                tg = _exp(-opt[_BETA + 1] * dist)
                tb = _exp(-opt[_BETA + 2] * dist)
                r = ar * light * _exp(-opt[_BETA] * (down + dist)) + wr * (1.0 - tr)
                g = ag * light * _exp(-opt[_BETA + 1] * (down + dist)) + wg * (1.0 - tg)
                b = ab * light * _exp(-opt[_BETA + 2] * (down + dist)) + wb * (1.0 - tb)
                fade = smoothstep(0.7 * vis, vis, dist)
                r += (wr - r) * fade
                g += (wg - g) * fade
                b += (wb - b) * fade
                out_depth[v, u] = t
                out_label[v, u] = C.BACKGROUND if fade > 0.5 else label
            sigma = opt[_NOISE]
            r *= opt[_GAIN]
            g *= opt[_GAIN + 1]
            b *= opt[_GAIN + 2]
            if sigma > 0.0:
                # read noise plus a little shot noise
                r += (sigma + 0.02 * math.sqrt(max(r, 0.0))) * _gauss(seed, frame, u, v, 0)
                g += (sigma + 0.02 * math.sqrt(max(g, 0.0))) * _gauss(seed, frame, u, v, 1)
                b += (sigma + 0.02 * math.sqrt(max(b, 0.0))) * _gauss(seed, frame, u, v, 2)
            out_rgb[v, u, 0] = _GAMMA[int(min(1.0, max(0.0, r)) * 4095.0 + 0.5)]
            out_rgb[v, u, 1] = _GAMMA[int(min(1.0, max(0.0, g)) * 4095.0 + 0.5)]
            out_rgb[v, u, 2] = _GAMMA[int(min(1.0, max(0.0, b)) * 4095.0 + 0.5)]
