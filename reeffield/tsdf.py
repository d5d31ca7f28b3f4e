"""Sparse voxel-block TSDF with colour, class votes, confidence and uncertainty (numba).

Three calls, as in Open3D's pipeline: ``TsdfVolume(voxel)`` / ``integrate(frame)`` /
``extract()``; plus ``finalize(idle_frames)``, which turns blocks that left the view long ago into
surface points and releases them, so memory follows what is in view, not the dive's length.

Voxels live in blocks of B³ (B = 4: blocks that hug the surface band, since every voxel of a
touched block is visited each frame); blocks are found through an open-addressing hash table of
packed block coordinates. Integration is the classic projective TSDF (Curless & Levoy): each voxel
of the blocks near the observed surface is projected into the frame, ``sdf = depth - z`` along the
optical axis, truncated at ``trunc``, and averaged with weights: each pixel brings its own weight
in (0, 1] (1 by default; the map gives far pixels less, whose learned depth is worse), stored in
1/255ths, and each voxel also counts its observations, which the extraction's ``min_weight`` rule
reads (a voxel seen twice from afar is as real as one seen twice from near). Class votes are a
weighted Boyer–Moore majority per voxel (one label and one running margin: the majority label wins
whenever one holds more than half the weight), with the mean softmax confidence of the votes for it.

Frames: depth ``(H, W)`` float32 (0 = no measurement) in the units of the volume; ``K`` of that
image; ``T_world_cam`` 4x4.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from numba import get_num_threads, njit, prange

# numba runs these kernels on OpenMP (libgomp), whose threads by default spin for a while after
# each parallel region; in a map that takes a core from the segmentation and decoder threads that
# run beside fusion (docs/decisions.md, "Code comments' figures"). libgomp reads this when it
# loads, at the first parallel kernel; a policy the user set stays. Benchmarks start their peers
# (Open3D) without it when it was set here (bench.common.peer_env).
WAIT_POLICY_SET_HERE = "OMP_WAIT_POLICY" not in os.environ
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

B = 4  # voxels per block side (a power of two)
_LOG2B = B.bit_length() - 1
B3 = B * B * B
_EMPTY = np.int64(-1)
_OFF = 1 << 20  # block coordinates are packed as 21-bit unsigned offsets


@dataclass
class Points:
    """Surface points: xyz (N, 3) f4 world, rgb (N, 3) u1, label (N,) u1 (class id),
    confidence (N,) f4 (mean softmax probability of the label), uncertainty (N,) f4."""

    xyz: np.ndarray
    rgb: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    uncertainty: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)

    @staticmethod
    def empty() -> Points:
        return Points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8),
                      np.zeros(0, np.float32), np.zeros(0, np.float32))

    @staticmethod
    def concat(parts: list[Points]) -> Points:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Points.empty()
        return Points(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("xyz", "rgb", "label", "confidence", "uncertainty")))

    def select(self, mask: np.ndarray) -> Points:
        return Points(self.xyz[mask], self.rgb[mask], self.label[mask], self.confidence[mask], self.uncertainty[mask])


@njit(cache=True, inline="always")
def _pack(bx, by, bz):
    return ((bx + _OFF) << 42) | ((by + _OFF) << 21) | (bz + _OFF)


@njit(cache=True, inline="always")
def _hash(key, mask):
    # murmur3's 64-bit finaliser, in explicit uint64 arithmetic (mixing a 64-bit constant with
    # int64 would silently go through float64 and lose the low bits)
    h = np.uint64(key)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return np.int64(h & np.uint64(mask))


@njit(cache=True)
def _find(keys, vals, key):
    mask = keys.shape[0] - 1
    i = _hash(key, mask)
    while True:
        k = keys[i]
        if k == key:
            return vals[i]
        if k == _EMPTY:
            return -1
        i = (i + 1) & mask


@njit(cache=True)
def _insert(keys, vals, key, val):
    mask = keys.shape[0] - 1
    i = _hash(key, mask)
    while keys[i] != _EMPTY and keys[i] != key:
        i = (i + 1) & mask
    keys[i] = key
    vals[i] = val


@njit(cache=True, inline="always")
def _samples_across(d, trunc, f_min, inv_bs):
    """Samples per side of a pixel of depth ``d`` whose footprint (at ``d + trunc``) is wider than
    a block: edge to edge, no farther apart than a block; 1 (its centre) otherwise."""
    foot = (d + trunc) / f_min * inv_bs  # footprint in blocks, at the far end
    return 1 if foot <= 1.0 else min(16, int(math.ceil(foot)) + 1)


@njit(parallel=True, cache=True)
def _touched_keys(pix, K, R, t, voxel, trunc, n_chunks, out):
    """Packed keys of the blocks from ``2 trunc`` in front of to ``trunc`` behind the surface seen
    by every pixel with depth (``pix[..., 0] > 0``): (M,) int64, with duplicates (the caller
    dedups). Rows are split in ``n_chunks`` bands, one task each; ``out`` is a scratch buffer,
    replaced (and returned) when too small. Returns (keys, out)."""
    H, W = pix.shape[0], pix.shape[1]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    inv_bs = 1.0 / (voxel * B)
    rows = (H + n_chunks - 1) // n_chunks
    # samples per pixel: 4 along the ray, times ns^2 where a pixel is wider than a block
    d_max = 0.0
    for v in range(H):
        for u in range(W):
            d_max = max(d_max, pix[v, u, 0])
    ns_max = _samples_across(d_max, trunc, min(fx, fy), inv_bs)
    if out.shape[0] < n_chunks or out.shape[1] < rows * W * 4 * ns_max * ns_max:
        out = np.empty((n_chunks, rows * W * 4 * ns_max * ns_max), np.int64)
    counts = np.zeros(n_chunks, np.int64)
    ox, oy, oz = t[0] * inv_bs, t[1] * inv_bs, t[2] * inv_bs
    for c in prange(n_chunks):
        # neighbouring pixels mostly fall in the same blocks: a small direct-mapped cache of
        # recent blocks drops most duplicates before they reach the hash table
        recent = np.full(4096, -1, np.int64)
        n = 0
        for v in range(c * rows, min(H, (c + 1) * rows)):
            for u in range(W):
                d = pix[v, u, 0]
                if d <= 0:
                    continue
                # a pixel wider than a block (small images, fine voxels) is sampled at ns x ns
                # points from edge to edge of its footprint, no farther apart than a block: the
                # voxels it covers read its depth (nearest pixel), so their blocks must exist
                ns = 1 if ns_max == 1 else _samples_across(d, trunc, min(fx, fy), inv_bs)
                for j in range(ns * ns):
                    du = 0.0 if ns == 1 else (j % ns) / (ns - 1) - 0.5
                    dv = 0.0 if ns == 1 else (j // ns) / (ns - 1) - 0.5
                    xn = (u + du - cx) / fx
                    yn = (v + dv - cy) / fy
                    # the ray in block units: world point at z-depth z = o + z * r
                    rx = (R[0, 0] * xn + R[0, 1] * yn + R[0, 2]) * inv_bs
                    ry = (R[1, 0] * xn + R[1, 1] * yn + R[1, 2]) * inv_bs
                    rz = (R[2, 0] * xn + R[2, 1] * yn + R[2, 2]) * inv_bs
                    # samples along the ray over [d - 2 trunc, d + trunc]: the band, and free space
                    # up to 2 trunc in front of it, which later frames carve (learned depth
                    # disagrees from frame to frame by more than trunc: 8^3 blocks carved that
                    # far by their size alone, and without it the cloud keeps stray layers)
                    for k in range(4):
                        z = d - (k - 1) * trunc  # d + trunc, d, d - trunc, d - 2 trunc
                        if z <= 0:
                            continue
                        key = _pack(int(math.floor(ox + z * rx)), int(math.floor(oy + z * ry)),
                                    int(math.floor(oz + z * rz)))
                        h = _hash(key, 4095)
                        if recent[h] == key:
                            continue
                        recent[h] = key
                        out[c, n] = key
                        n += 1
        counts[c] = n
    keys = np.empty(counts.sum(), np.int64)
    n = 0
    for c in range(n_chunks):
        keys[n:n + counts[c]] = out[c, :counts[c]]
        n += counts[c]
    return keys, out


@njit(cache=True, inline="always")
def _unpack(key):
    m = (1 << 21) - 1
    return ((key >> 42) & m) - _OFF, ((key >> 21) & m) - _OFF, (key & m) - _OFF


@njit(parallel=True, cache=True)
def _pixel_records(depth, valid, weight, rgb, labels, prob, uncertainty, pix, pix_u16, pix_u8):
    """Fill the (H, W, 4) f4 per-pixel records ``pix`` read by ``_integrate``: depth (0 where not
    to fuse), prob; then through ``pix_u16`` and ``pix_u8`` (the same memory as (H, W, 8) uint16
    and (H, W, 16) bytes) the uncertainty (uint16 8-9, the voxels' encoding), the pixel's weight
    in 1/255ths (byte 10, at least 1), colour and class id (bytes 12-15)."""
    H, W = depth.shape
    for v in prange(H):
        for u in range(W):
            d = depth[v, u]
            # NaN > 0 is False: an invalid depth becomes 0, never NaN
            pix[v, u, 0] = d if (valid[v, u] and d > 0) else np.float32(0)
            pix[v, u, 1] = prob[v, u]
            pix_u16[v, u, 4] = _unc_encode(uncertainty[v, u])
            w = weight[v, u]
            # not(w > 0) also catches NaN
            pix_u8[v, u, 10] = np.uint8(1) if not w > 0.0 else np.uint8(max(1.0, min(255.0, w * 255.0 + 0.5)))
            pix_u8[v, u, 12] = rgb[v, u, 0]
            pix_u8[v, u, 13] = rgb[v, u, 1]
            pix_u8[v, u, 14] = rgb[v, u, 2]
            pix_u8[v, u, 15] = labels[v, u]


@njit(parallel=True, cache=True)
def _lookup_all(wanted, keys, vals, found):
    """found[i] = slot of block ``wanted[i]``, -1 if it has none yet: the read-only half of
    allocation, in parallel, so the serial pass only probes again for the misses."""
    for i in prange(wanted.shape[0]):
        found[i] = _find(keys, vals, wanted[i])


@njit(cache=True)
def _allocate(wanted, found, start, keys, vals, block_xyz, last_seen, frame, n_blocks, free, n_free, touched, nt,
              tsdf, weight, count, aweight, rgb, label, vote, conf, unc):
    """Insert the blocks of packed keys ``wanted[start:]`` that are missing (duplicates are fine)
    and list each block seen at ``frame`` once in ``touched``. ``found`` holds the slots that
    ``_lookup_all`` found before any insertion (-1: look again, a duplicate may have made it).
    Stops early when the pool or the hash table is full. Returns (next index, n_blocks, n_free, nt)."""
    capacity = block_xyz.shape[0]
    for i in range(start, wanted.shape[0]):
        key = wanted[i]
        s = found[i]
        if s < 0:
            s = _find(keys, vals, key)
        if s < 0:
            if n_free > 0:
                n_free -= 1
                s = free[n_free]
            elif n_blocks < capacity and 2 * (n_blocks + 1) <= keys.shape[0]:
                s = n_blocks
                n_blocks += 1
            else:
                return i, n_blocks, n_free, nt
            _insert(keys, vals, key, s)
            tsdf[s, :] = _TSDF_ONE
            weight[s, :] = 0
            count[s, :] = 0
            aweight[s, :] = 0
            rgb[s, :, :] = 0
            label[s, :] = 0
            vote[s, :] = 0
            conf[s, :] = 0
            unc[s, :] = 0
            block_xyz[s, 0], block_xyz[s, 1], block_xyz[s, 2] = _unpack(key)
            last_seen[s] = -1
        if last_seen[s] != frame:
            last_seen[s] = frame
            touched[nt] = s
            nt += 1
    return wanted.shape[0], n_blocks, n_free, nt


@njit(cache=True)
def _seen_through(live, last_seen, frame, block_xyz, pix, K, R_cw, t_cw, voxel, margin, out):
    """Of the ``live`` blocks this frame did not touch, those whose centre the frame sees through:
    it projects onto a fused pixel whose depth lies more than ``margin`` beyond the centre, so every
    voxel of the block is in the free space in front of the surface. Fills out; returns the count."""
    H, W = pix.shape[0], pix.shape[1]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = 0
    for s in live:
        if last_seen[s] == frame:
            continue
        vx = (block_xyz[s, 0] * B + 0.5 * B) * voxel
        vy = (block_xyz[s, 1] * B + 0.5 * B) * voxel
        vz = (block_xyz[s, 2] * B + 0.5 * B) * voxel
        z = R_cw[2, 0] * vx + R_cw[2, 1] * vy + R_cw[2, 2] * vz + t_cw[2]
        if z <= margin:
            continue
        x = R_cw[0, 0] * vx + R_cw[0, 1] * vy + R_cw[0, 2] * vz + t_cw[0]
        y = R_cw[1, 0] * vx + R_cw[1, 1] * vy + R_cw[1, 2] * vz + t_cw[1]
        fu = fx * x / z + cx + 0.5
        fv = fy * y / z + cy + 0.5
        if fu < 0.0 or fv < 0.0 or fu >= W or fv >= H:
            continue
        d = pix[int(fv), int(fu), 0]
        if d > 0.0 and d - z > margin:
            out[n] = s
            n += 1
    return n


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def _integrate(slots, block_xyz, tsdf, weight, count, aweight, rgb, label, vote, conf, unc, pix, pix_u16, pix_u8, K,
               R_cw, t_cw, voxel, trunc, attr_band, max_weight_q):
    """Projective TSDF update of every voxel of the given blocks. R_cw, t_cw map world -> camera.

    pix (H, W, 4) f4 holds each pixel's depth (0 wherever it is not to be fused; never NaN:
    fastmath) and label probability; pix_u16 / pix_u8 are the same memory as (H, W, 8) uint16 and
    (H, W, 16) bytes: the uncertainty (uint16 4), the pixel's weight in 1/255ths (byte 10), colour
    (bytes 12-14) and class id (byte 15) — 16 bytes a pixel, since the voxels' projections gather
    from the image in no particular order. Weights are summed in 1/255ths, capped at
    ``max_weight_q``; running means step by (pixel weight / new sum)."""
    H, W = pix.shape[0], pix.shape[1]
    inv_trunc = 1.0 / trunc
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # camera-frame steps of one voxel along world x, y, z (the columns of R_cw, scaled)
    ex0, ex1, ex2 = R_cw[0, 0] * voxel, R_cw[1, 0] * voxel, R_cw[2, 0] * voxel
    ey0, ey1, ey2 = R_cw[0, 1] * voxel, R_cw[1, 1] * voxel, R_cw[2, 1] * voxel
    ez0, ez1, ez2 = R_cw[0, 2] * voxel, R_cw[1, 2] * voxel, R_cw[2, 2] * voxel
    for bi in prange(slots.shape[0]):
        s = slots[bi]
        # camera coordinates of the block's first voxel centre; the rest by increments
        vx = (block_xyz[s, 0] * B + 0.5) * voxel
        vy = (block_xyz[s, 1] * B + 0.5) * voxel
        vz = (block_xyz[s, 2] * B + 0.5) * voxel
        b0 = R_cw[0, 0] * vx + R_cw[0, 1] * vy + R_cw[0, 2] * vz + t_cw[0]
        b1 = R_cw[1, 0] * vx + R_cw[1, 1] * vy + R_cw[1, 2] * vz + t_cw[1]
        b2 = R_cw[2, 0] * vx + R_cw[2, 1] * vy + R_cw[2, 2] * vz + t_cw[2]
        for i in range(B3):
            ix = i & (B - 1)
            iy = (i >> _LOG2B) & (B - 1)
            iz = i >> (2 * _LOG2B)
            cxw = b0 + ix * ex0 + iy * ey0 + iz * ez0
            cyw = b1 + ix * ex1 + iy * ey1 + iz * ez1
            czw = b2 + ix * ex2 + iy * ey2 + iz * ez2
            if czw <= 1e-6:
                continue
            inv_z = 1.0 / czw
            fu = fx * cxw * inv_z + cx + 0.5
            fv = fy * cyw * inv_z + cy + 0.5
            if fu < 0.0 or fv < 0.0 or fu >= W or fv >= H:
                continue
            u = int(fu)
            v = int(fv)
            d = pix[v, u, 0]
            if d <= 0.0:
                continue
            sdf = d - czw
            if sdf < -trunc:
                continue
            wq = np.int64(pix_u8[v, u, 10])
            w_sum = np.int64(weight[s, i]) + wq
            weight[s, i] = np.uint16(min(w_sum, max_weight_q))
            count[s, i] = np.uint8(min(np.int64(count[s, i]) + 1, 255))
            r = np.float32(wq) / np.float32(w_sum)  # this observation's share of the running mean
            if sdf > trunc:
                # free space in front of the surface: carve, but no colour or vote; a voxel that
                # is already free stays exactly 1 (the common case: skip the arithmetic)
                if tsdf[s, i] != _TSDF_ONE:
                    t0 = tsdf[s, i] * _TSDF_INV
                    tsdf[s, i] = _q16((t0 + (1.0 - t0) * r) * _TSDF_SCALE)
                continue
            f = sdf * inv_trunc
            t0 = tsdf[s, i] * _TSDF_INV
            tsdf[s, i] = _q16((t0 + (f - t0) * r) * _TSDF_SCALE)
            if abs(sdf) > attr_band:
                continue
            # colour, class vote, confidence and uncertainty only from frames that saw the voxel
            # near their surface: extraction reads the voxel nearest each zero crossing, and
            # observations 2-4 voxels away would only blur it
            aw_sum = np.int64(aweight[s, i]) + wq
            aweight[s, i] = np.uint16(min(aw_sum, max_weight_q))
            a = np.float32(wq) / np.float32(aw_sum)
            for c in range(3):
                # in float: uint8 - uint8 wraps around (a darker pixel would brighten the voxel)
                old = np.float32(rgb[s, i, c])
                rgb[s, i, c] = np.uint8(min(255.0, max(0.0, old + (np.float32(pix_u8[v, u, 12 + c]) - old) * a + 0.5)))
            # weighted Boyer-Moore vote: each vote weighs its probability times the pixel's weight
            # (the margin in 1/1024ths, so that a far pixel's vote still counts; capped so it
            # cannot overflow)
            lab = pix_u8[v, u, 15]
            p = pix[v, u, 1]
            pw = p * (np.float32(wq) * np.float32(1.0 / 255.0))
            margin = vote[s, i] * _VOTE_INV
            if margin <= 0.0:
                label[s, i] = lab
                margin = pw
                conf[s, i] = np.uint8(p * 255.0 + 0.5)
            elif label[s, i] == lab:
                margin = min(margin + pw, _VOTE_MAX)
                c0 = conf[s, i] * (1.0 / 255.0)
                conf[s, i] = np.uint8((c0 + (p - c0) * a) * 255.0 + 0.5)
            else:
                margin -= pw
                if margin < 0.0:
                    # the vote outweighs the held label's margin: it takes over with the excess
                    # (left negative, a later vote of any class would take a label that had won)
                    label[s, i] = lab
                    margin = -margin
                    conf[s, i] = np.uint8(p * 255.0 + 0.5)
            vote[s, i] = _q16(margin * _VOTE_SCALE)
            u_old = _unc_decode(unc[s, i])
            unc[s, i] = _unc_encode(u_old + (_unc_decode(pix_u16[v, u, 4]) - u_old) * a)


# quantised voxel storage: 16 bytes a voxel (tsdf i2, weight u2 and attribute weight u2 in
# 1/255ths, observation count u1, rgb 3xu1, label u1, vote i2, confidence u1, uncertainty u2:
# linear over [0, 4) — uncertainties are errors in units of the scene's depth, see
# depthpose.in_scene_units)
_TSDF_SCALE = 32767.0
_TSDF_INV = 1.0 / 32767.0
_TSDF_ONE = np.int16(32767)
_VOTE_SCALE = 1024.0
_VOTE_INV = 1.0 / 1024.0
_VOTE_MAX = 31.0
_W_UNIT = 255  # stored weights are in 1/255ths of a full (weight 1) observation


_UNC_SCALE = 16384.0


@njit(cache=True, inline="always")
def _q16(x):
    """Round to the nearest int16 (x is within range by construction)."""
    return np.int16(math.floor(x + 0.5))


@njit(cache=True, inline="always")
def _unc_encode(x):
    return np.uint16(min(65535.0, max(0.0, x * _UNC_SCALE + 0.5)))


@njit(cache=True, inline="always")
def _unc_decode(q):
    return q * (1.0 / _UNC_SCALE)


@njit(cache=True, inline="always")
def _voxel(keys, vals, bx, by, bz, ix, iy, iz):
    """(slot, index) of voxel (ix, iy, iz) relative to block (bx, by, bz), crossing into neighbours."""
    nbx = bx + ix // B
    nby = by + iy // B
    nbz = bz + iz // B
    s = _find(keys, vals, _pack(nbx, nby, nbz))
    return s, (ix % B) + B * (iy % B) + B * B * (iz % B)


@njit(cache=True)
def _extract(slots, block_xyz, keys, vals, tsdf, count, aweight, rgb, label, conf, unc, voxel, min_weight):
    """Zero crossings of the TSDF along +x, +y, +z from each voxel of ``slots``.
    Returns arrays xyz (N, 3) f4, rgb (N, 3) u1, label (N,) u1, conf (N,) f4, unc (N,) f4."""
    cap = 1024
    xyz = np.empty((cap, 3), np.float32)
    col = np.empty((cap, 3), np.uint8)
    lab = np.empty(cap, np.uint8)
    cf = np.empty(cap, np.float32)
    un = np.empty(cap, np.float32)
    n = 0
    for s in slots:
        bx, by, bz = block_xyz[s, 0], block_xyz[s, 1], block_xyz[s, 2]
        for i in range(B3):
            if count[s, i] < min_weight:
                continue
            f0 = tsdf[s, i] * _TSDF_INV
            if abs(f0) >= 1.0:
                continue
            ix = i % B
            iy = (i // B) % B
            iz = i // (B * B)
            for axis in range(3):
                jx = ix + (1 if axis == 0 else 0)
                jy = iy + (1 if axis == 1 else 0)
                jz = iz + (1 if axis == 2 else 0)
                s2, j = _voxel(keys, vals, bx, by, bz, jx, jy, jz)
                if s2 < 0 or count[s2, j] < min_weight:
                    continue
                f1 = tsdf[s2, j] * _TSDF_INV
                if (f0 > 0) == (f1 > 0) or abs(f1) >= 1.0:
                    continue
                a = f0 / (f0 - f1)
                # attributes from the voxel nearer the surface (the other if it has none); a
                # crossing that no frame saw near its surface has no colour and no class: it is
                # no point of the map (it showed as black, class 0 "unlabeled")
                src_s, src_i = (s, i) if a < 0.5 else (s2, j)
                if aweight[src_s, src_i] == 0:
                    src_s, src_i = (s2, j) if a < 0.5 else (s, i)
                    if aweight[src_s, src_i] == 0:
                        continue
                if n == cap:
                    cap *= 2
                    xyz2 = np.empty((cap, 3), np.float32)
                    col2 = np.empty((cap, 3), np.uint8)
                    xyz2[:n] = xyz[:n]
                    col2[:n] = col[:n]
                    lab2 = np.empty(cap, np.uint8)
                    cf2 = np.empty(cap, np.float32)
                    un2 = np.empty(cap, np.float32)
                    lab2[:n] = lab[:n]
                    cf2[:n] = cf[:n]
                    un2[:n] = un[:n]
                    xyz, col, lab, cf, un = xyz2, col2, lab2, cf2, un2
                xyz[n, 0] = ((bx * B + ix + 0.5) + a * (jx - ix)) * voxel
                xyz[n, 1] = ((by * B + iy + 0.5) + a * (jy - iy)) * voxel
                xyz[n, 2] = ((bz * B + iz + 0.5) + a * (jz - iz)) * voxel
                for c in range(3):
                    col[n, c] = rgb[src_s, src_i, c]
                lab[n] = label[src_s, src_i]
                cf[n] = conf[src_s, src_i] / 255.0
                # the mean of n full-weight observations is sqrt(n) surer; far (light) ones count less
                un[n] = _unc_decode(unc[src_s, src_i]) / math.sqrt(max(aweight[src_s, src_i] / _W_UNIT, 1.0))
                n += 1
    return xyz[:n], col[:n], lab[:n], cf[:n], un[:n]


class TsdfVolume:
    """A sparse TSDF that grows where the surface is seen and can release what is out of view.

    voxel: edge length (volume units); trunc: truncation distance (default 4 voxels);
    max_weight caps the running average so the map keeps adapting; min_weight: observations a
    voxel (and its neighbour across the surface) needs to yield a point.
    """

    def __init__(self, voxel: float, trunc: float | None = None, max_weight: float = 64.0,
                 min_weight: float = 2.0, capacity: int = 32768, carve: bool = False):
        if voxel <= 0:
            raise ValueError("voxel size must be positive")
        if not 1 <= max_weight <= 255 or max_weight != int(max_weight):
            raise ValueError("max_weight must be a whole number in 1..255 (weights are stored in "
                             "1/255ths as uint16)")
        self.voxel = float(voxel)
        self.trunc = float(trunc if trunc is not None else 4.0 * voxel)
        self.max_weight = float(max_weight)
        self.min_weight = float(min_weight)
        self.carve = bool(carve)
        self.frame = 0
        self.n_blocks = 0
        self._free = np.zeros(0, np.int64)
        self._pix = np.empty((0, 0, 4), np.float32)
        self._scratch = np.empty((0, 0), np.int64)
        self._alloc(capacity)

    # --- storage ----------------------------------------------------------------------------------
    def _alloc(self, capacity: int) -> None:
        old = getattr(self, "tsdf", None)
        n = self.n_blocks
        fields = {"tsdf": ((B3,), np.int16), "weight": ((B3,), np.uint16), "count": ((B3,), np.uint8),
                  "aweight": ((B3,), np.uint16),
                  "rgb": ((B3, 3), np.uint8), "label": ((B3,), np.uint8), "vote": ((B3,), np.int16),
                  "conf": ((B3,), np.uint8), "unc": ((B3,), np.uint16), "block_xyz": ((3,), np.int64),
                  "last_seen": ((), np.int64)}
        for name, (shape, dtype) in fields.items():
            # np.empty: pages of slots never used are never touched, so they cost no memory
            arr = np.empty((capacity, *shape), dtype)
            if old is not None:
                arr[:n] = getattr(self, name)[:n]
            setattr(self, name, arr)
        self.capacity = capacity
        self._rehash()

    def _rehash(self) -> None:
        """Rebuild the hash table from the live blocks (after growth or release)."""
        size = 1 << max(10, int(math.ceil(math.log2(max(self.capacity, 1) * 2 + 1))))
        self.keys = np.full(size, -1, np.int64)
        self.vals = np.full(size, -1, np.int64)
        live = self.live_slots()
        _rebuild(self.keys, self.vals, self.block_xyz, live)

    def live_slots(self) -> np.ndarray:
        free = np.zeros(self.n_blocks, bool)
        free[self._free[self._free < self.n_blocks]] = True
        return np.flatnonzero(~free).astype(np.int64)

    def voxels(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """Decoded (tsdf, weight) of one block's B³ voxels, float64 (for inspection and tests);
        the weight in full (weight 1) observations."""
        return self.tsdf[slot] * _TSDF_INV, self.weight[slot] / float(_W_UNIT)

    @property
    def n_live(self) -> int:
        return self.n_blocks - len(self._free)

    # the per-block arrays of the pool (one row per block slot)
    _BLOCK_FIELDS = ("tsdf", "weight", "count", "aweight", "rgb", "label", "vote", "conf", "unc", "block_xyz",
                     "last_seen")

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in self._BLOCK_FIELDS + ("keys", "vals"))

    # --- checkpoints -------------------------------------------------------------------------

    def state(self) -> dict:
        """The volume as a checkpoint tree (reeffield.checkpoint): settings, the slots in use (the
        pool's first ``n_blocks``, released ones included: their slots are handed out again in the
        same order), the free list and the hash table. Views, not copies (a checkpoint is written
        before the next frame): valid until the volume changes."""
        out = {k: getattr(self, k) for k in ("voxel", "trunc", "max_weight", "min_weight", "carve", "frame",
                                             "n_blocks", "capacity")}
        out.update({k: getattr(self, k)[:self.n_blocks] for k in self._BLOCK_FIELDS})
        out.update(free=self._free, keys=self.keys, vals=self.vals)
        return out

    @classmethod
    def from_state(cls, state: dict) -> "TsdfVolume":
        """The volume :meth:`state` saved, to integrate on exactly as it would have."""
        vol = cls(float(state["voxel"]), float(state["trunc"]), float(state["max_weight"]), float(state["min_weight"]),
                  capacity=int(state["capacity"]), carve=bool(state["carve"]))
        vol.frame, vol.n_blocks = int(state["frame"]), int(state["n_blocks"])
        for k in cls._BLOCK_FIELDS:
            getattr(vol, k)[:vol.n_blocks] = state[k]
        vol._free = np.asarray(state["free"], np.int64).copy()
        vol.keys, vol.vals = np.asarray(state["keys"], np.int64).copy(), np.asarray(state["vals"], np.int64).copy()
        return vol

    # --- the three calls ----------------------------------------------------------------------
    def integrate(self, depth, rgb, labels, prob, uncertainty, K, T_world_cam, valid=None, weight=None) -> None:
        """Fuse one frame. depth (H, W) f4; rgb (H, W, 3) u1; labels (H, W) u1 class ids;
        prob (H, W) f4 softmax probability of that label; uncertainty (H, W) f4; K 3x3;
        valid (H, W) bool — pixels to fuse (masked classes and the most uncertain pixels off);
        weight (H, W) f4 in (0, 1] — each pixel's weight in the running means and the vote
        (default 1; stored in 1/255ths, so at least 1/255)."""
        depth = np.ascontiguousarray(depth, np.float32)
        valid = np.ones(depth.shape, np.bool_) if valid is None else np.ascontiguousarray(valid, np.bool_)
        weight = np.ones(depth.shape, np.float32) if weight is None else np.ascontiguousarray(weight, np.float32)
        K = np.asarray(K, np.float64)
        T = np.asarray(T_world_cam, np.float64)
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        H, W = depth.shape
        # per-frame buffers are kept from frame to frame: fresh multi-MB arrays each frame cost page
        # faults (the kernel zeroes every page) comparable to the work itself
        if self._pix.shape[:2] != (H, W):
            self._pix = np.empty((H, W, 4), np.float32)
        pix = self._pix
        _pixel_records(depth, valid, weight, np.asarray(rgb, np.uint8), np.asarray(labels, np.uint8),
                       np.asarray(prob, np.float32), np.asarray(uncertainty, np.float32), pix, pix.view(np.uint16),
                       pix.view(np.uint8))
        wanted, self._scratch = _touched_keys(pix, K, R, t, self.voxel, self.trunc, 4 * get_num_threads(),
                                              self._scratch)
        self.frame += 1
        touched = np.empty(len(wanted), np.int64)
        found = np.empty(len(wanted), np.int64)
        _lookup_all(wanted, self.keys, self.vals, found)
        i, nt, n_free = 0, 0, len(self._free)
        while True:
            i, self.n_blocks, n_free, nt = _allocate(wanted, found, i, self.keys, self.vals, self.block_xyz,
                                                     self.last_seen, self.frame, self.n_blocks, self._free,
                                                     n_free, touched, nt, self.tsdf, self.weight, self.count,
                                                     self.aweight, self.rgb, self.label, self.vote, self.conf, self.unc)
            if i == len(wanted):
                break
            self._free = self._free[:n_free]
            # grow the pool and the hash table, then go on (growth keeps every block's slot, so
            # what _lookup_all found stays valid)
            self._alloc(int(1.5 * self.capacity) + 256)
        self._free = self._free[:n_free]
        slots = touched[:nt]
        R_cw = R.T.copy()
        t_cw = -R_cw @ t
        if self.carve:
            # blocks this frame sees through (a surface made of wrong depth, earlier): carved too,
            # not only the free space of the blocks around this frame's own surface
            live = self.live_slots()
            through = np.empty(len(live), np.int64)
            # the block's half diagonal plus the truncation: all of its voxels lie in free space
            margin = self.trunc + 0.87 * B * self.voxel
            n = _seen_through(live, self.last_seen, self.frame, self.block_xyz, pix, K, R_cw, t_cw, self.voxel,
                              margin, through)
            slots = np.concatenate([slots, through[:n]])
        _integrate(slots, self.block_xyz, self.tsdf, self.weight, self.count, self.aweight, self.rgb, self.label,
                   self.vote, self.conf, self.unc, pix, pix.view(np.uint16), pix.view(np.uint8), K, R_cw, t_cw,
                   self.voxel, self.trunc, 0.5 * self.trunc, int(self.max_weight) * _W_UNIT)

    def extract(self, slots: np.ndarray | None = None) -> Points:
        """Surface points of the given blocks (default: all live blocks)."""
        slots = self.live_slots() if slots is None else np.asarray(slots, np.int64)
        out = _extract(slots, self.block_xyz, self.keys, self.vals, self.tsdf, self.count, self.aweight, self.rgb,
                       self.label, self.conf, self.unc, self.voxel, self.min_weight)
        return Points(*out)

    def finalize(self, idle_frames: int) -> Points:
        """Extract and release the blocks not seen in the last ``idle_frames`` frames."""
        live = self.live_slots()
        old = live[self.last_seen[live] < self.frame - idle_frames]
        if not len(old):
            return Points.empty()
        pts = self.extract(old)
        self.last_seen[old] = -1  # the voxels are reset when the slot is handed out again
        self._free = np.concatenate([self._free, old])
        self._rehash()
        return pts


@njit(cache=True)
def _rebuild(keys, vals, block_xyz, live):
    for s in live:
        _insert(keys, vals, _pack(block_xyz[s, 0], block_xyz[s, 1], block_xyz[s, 2]), s)
