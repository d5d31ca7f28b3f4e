"""Gravity-aligned ortho grid of a levelled cloud (+z up); benthic cover from it is ``cover``'s.

Per cell of the grid (5 cm when metric): the cell's points vote — all of them by default, the
highest 30% in the paper's preset (see OrthoConfig) — class by majority (a tie broken by a hash of
the cell and the class, not towards any class: see tie_rank), RGB and height by mean, so the map
shows the reef from above, as a photo would. Cover is
cells per class over the occupied cells of classes that count for cover; empty cells the occupied
map encloses are reported as holes (what the video did not see).

The grid is built from chunks of points in a few passes (bounds; count and height range per cell;
two levels of a per-cell height histogram that find each cell's top-fraction threshold; votes), so
memory follows the grid's area, never the number of points: a 20-minute dive's 40 M points are
read from the PLY on disk a chunk at a time. Exactly ``ceil(top_fraction * n)`` points of a cell
vote; which of those within 1/4096 of the cell's height range of the threshold do is arbitrary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from numba import njit

from .config import OrthoConfig
from .errors import InputError

# a source of point chunks: called once per pass, yields (xyz (n, 3), rgb (n, 3) u1, label (n,) u1)
Chunks = Callable[[], Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]]
# The grid is a dense box over the cloud's extent, about 50 bytes a cell while it is built: this
# many cells (a 250 m x 250 m box at 5 cm) keep it near 1 GB. A cloud that needs more is refused
# with its extent: almost always a few stray points far from the reef, not a reef that large.
MAX_CELLS = 25_000_000
BINS = 64  # histogram bins per level; two levels resolve 1/4096 of a cell's height range


@dataclass
class OrthoGrid:
    """origin (x0, y0) of cell [0, 0]'s corner; cell edge; arrays of shape (H, W) with row i at
    y = y0 + (i + 0.5) cell: label u1 (0 = empty), rgb u1 (H, W, 3), height f4 (NaN = empty),
    count i4 (points per cell)."""

    origin: tuple[float, float]
    cell: float
    label: np.ndarray
    rgb: np.ndarray
    height: np.ndarray
    count: np.ndarray

    @property
    def occupied(self) -> np.ndarray:
        return self.count > 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.label.shape


def ortho_grid(xyz: np.ndarray, rgb: np.ndarray, label: np.ndarray, cell: float,
               top_fraction: float = OrthoConfig.top_fraction,
               bounds: tuple[float, float, float, float] | None = None) -> OrthoGrid:
    """Grid the points (N, 3) of a levelled cloud. bounds = (x0, y0, x1, y1) crops the grid to the
    points inside [x0, x1) x [y0, y1); a last row or column of cells that reaches past x1 or y1 is
    voted only by the points inside."""
    return ortho_grid_chunked(lambda: [(xyz, rgb, label)], cell, top_fraction, bounds)


def cloud_extent(chunks: Chunks, cell: float) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of the cloud's points, x0 and y0 on the cell lattice; one pass."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for xyz, _, _ in chunks():
        if len(xyz):
            lo = np.minimum(lo, np.min(xyz[:, :2], axis=0))
            hi = np.maximum(hi, np.max(xyz[:, :2], axis=0))
    if not np.isfinite(lo).all() or not np.isfinite(hi).all():
        raise InputError("the cloud has no points, or points at infinite or undefined positions",
                         "map the dive again; a cloud edited elsewhere must keep finite x, y, z")
    x0, y0 = np.floor(lo / cell) * cell
    return float(x0), float(y0), float(hi[0]), float(hi[1])


def check_grid_size(x0: float, y0: float, x1: float, y1: float, cell: float) -> None:
    """Refuse (InputError) a grid over [x0, x1] x [y0, y1] of more than MAX_CELLS cells."""
    if not (math.isfinite(x0) and math.isfinite(y0) and math.isfinite(x1) and math.isfinite(y1)):
        raise InputError("the cloud has points at infinite or undefined positions", "map the dive again")
    cells = math.ceil((x1 - x0) / cell) * math.ceil((y1 - y0) / cell)
    if cells > MAX_CELLS:
        raise InputError(
            f"the cloud spans {x1 - x0:.4g} x {y1 - y0:.4g} (x {x0:.4g} to {x1:.4g}, y {y0:.4g} to {y1:.4g}): "
            f"{cells:.3g} cells of {cell:g}, more than the {MAX_CELLS:,} an ortho grid holds",
            "stray points far from the reef? remove them (e.g. in CloudCompare), or give a larger --cell")


def ortho_grid_chunked(chunks: Chunks, cell: float, top_fraction: float = OrthoConfig.top_fraction,
                       bounds: tuple[float, float, float, float] | None = None) -> OrthoGrid:
    """:func:`ortho_grid` over a cloud given as chunks (``chunks()`` is called once per pass)."""
    x0, y0, x1, y1 = bounds if bounds is not None else cloud_extent(chunks, cell)
    check_grid_size(x0, y0, x1, y1, cell)
    W = max(1, int(math.ceil((x1 - x0) / cell)))
    H = max(1, int(math.ceil((y1 - y0) / cell)))
    n = H * W

    def cells_of(xyz):
        """Flat cell index per point (-1 outside the grid), heights f8."""
        xyz = np.asarray(xyz)
        xy = xyz[:, :2].astype(np.float64)
        ij = np.floor((xy - (x0, y0)) / cell).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        if bounds is not None:
            # a corridor is seldom a whole number of cells long: its last cells must not count the
            # seabed beyond it, which the corridor's truth (gt/cover.csv) does not count
            inside &= (xy[:, 0] < x1) & (xy[:, 1] < y1)
        return np.where(inside, ij[:, 1] * W + ij[:, 0], -1), xyz[:, 2].astype(np.float64)

    count = np.zeros(n, np.int64)
    zmin, zmax = np.full(n, np.inf), np.full(n, -np.inf)
    present = np.zeros(256, bool)
    for xyz, _, label in chunks():
        flat, z = cells_of(xyz)
        _count_range(flat, z, count, zmin, zmax)
        present |= np.bincount(np.asarray(label)[flat >= 0], minlength=256) > 0
    occ = np.flatnonzero(count)
    slot = np.full(n, -1, np.int64)  # flat cell -> row of the per-occupied-cell arrays
    slot[occ] = np.arange(len(occ))
    need = np.maximum(1, np.ceil(top_fraction * count[occ])).astype(np.int64)
    if top_fraction >= 1.0:
        # every point votes (the default): no threshold to find, two passes over the cloud saved
        upper = lower = np.full(len(occ), -np.inf)
    else:
        # the interval [lo, lo + width) that holds the threshold, narrowed by one histogram per level
        lo = zmin[occ].copy()
        width = np.maximum(zmax[occ] - lo, 1e-9) * (1 + 1e-9)  # zmax falls inside the last bin
        hist = np.zeros((len(occ), BINS), np.int64)
        for _level in range(2):
            hist[:] = 0
            for xyz, _, _ in chunks():
                flat, z = cells_of(xyz)
                _histogram(flat, z, slot, lo, width, hist)
            _narrow(hist, lo, width, need)
        # points above the final sliver all vote; of those in it, the first `need` (a point on an
        # edge counts as inside, whatever the rounding)
        upper, lower = lo + 0.999 * width, lo - 1e-3 * width
    classes = np.flatnonzero(present)
    class_slot = np.full(256, -1, np.int64)
    class_slot[classes] = np.arange(len(classes))
    votes = np.zeros((len(occ), max(1, len(classes))), np.int32)
    sums = np.zeros((len(occ), 4))  # r, g, b, z of the voting points
    for xyz, rgb, label in chunks():
        flat, z = cells_of(xyz)
        _vote(flat, z, np.asarray(rgb), np.asarray(label), slot, lower, upper, need, class_slot, votes, sums)
    k = votes.sum(axis=1).astype(np.float64)
    height = np.full(n, np.nan, np.float32)
    mean_rgb = np.zeros((n, 3), np.uint8)
    lab = np.zeros(n, np.uint8)
    if len(occ):
        height[occ] = sums[:, 3] / k
        mean_rgb[occ] = np.round(sums[:, :3] / k[:, None])
        ci, cj = world_cells((x0, y0), cell, W, occ)
        lab[occ] = classes[_majority(votes, ci, cj, classes.astype(np.int64))]
    return OrthoGrid((float(x0), float(y0)), float(cell), lab.reshape(H, W), mean_rgb.reshape(H, W, 3),
                     height.reshape(H, W), count.reshape(H, W).astype(np.int32))


@njit(cache=True)
def _count_range(flat, z, count, zmin, zmax):
    for i in range(flat.shape[0]):
        c = flat[i]
        if c < 0:
            continue
        count[c] += 1
        if z[i] < zmin[c]:
            zmin[c] = z[i]
        if z[i] > zmax[c]:
            zmax[c] = z[i]


@njit(cache=True)
def _histogram(flat, z, slot, lo, width, hist):
    nb = hist.shape[1]
    for i in range(flat.shape[0]):
        if flat[i] < 0:
            continue
        s = slot[flat[i]]
        b = int(math.floor((z[i] - lo[s]) / width[s] * nb))
        if 0 <= b < nb:
            hist[s, b] += 1


@njit(cache=True)
def _narrow(hist, lo, width, need):
    """Per cell: the bin, counted from the top, where the points still needed run out; the
    interval becomes that bin and ``need`` what is left to take from it."""
    nb = hist.shape[1]
    for s in range(hist.shape[0]):
        above = 0
        b = nb - 1
        while b > 0 and above + hist[s, b] < need[s]:
            above += hist[s, b]
            b -= 1
        need[s] -= above
        width[s] /= nb
        lo[s] += b * width[s]


@njit(cache=True)
def _vote(flat, z, rgb, label, slot, lower, upper, need, class_slot, votes, sums):
    for i in range(flat.shape[0]):
        if flat[i] < 0:
            continue
        s = slot[flat[i]]
        if z[i] < lower[s]:
            continue
        if z[i] < upper[s]:
            if need[s] <= 0:
                continue
            need[s] -= 1
        votes[s, class_slot[label[i]]] += 1
        sums[s, 0] += rgb[i, 0]
        sums[s, 1] += rgb[i, 1]
        sums[s, 2] += rgb[i, 2]
        sums[s, 3] += z[i]


def world_cells(origin: tuple[float, float], cell: float, W: int, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell indices (n,) of a grid W cells wide with corner ``origin`` -> the cells' (column,
    row) counted from the world's origin, int64: what ties are broken by, so a crop by whole
    cells keeps each cell's tie-break."""
    return (int(round(origin[0] / cell)) + flat % W, int(round(origin[1] / cell)) + flat // W)


@njit(cache=True)
def tie_rank(ci, cj, cid):
    """A pseudo-random rank of class ``cid`` in world cell (ci, cj) (integers), for breaking a tied
    majority vote. Ties are common where a 5 cm cell holds 4-9 points; giving them to the lower class
    id (np.argmax) moved 0.5-1.5 points of cover to the low ids on the synthetic dives. A hash of
    (cell, class) favours no class and gives the same map for the same cloud."""
    h = np.uint64(ci) * np.uint64(0x9E3779B97F4A7C15) ^ np.uint64(cj) * np.uint64(0xC2B2AE3D27D4EB4F) \
        ^ np.uint64(cid) * np.uint64(0x165667B19E3779F9)
    h ^= h >> np.uint64(31)  # splitmix64's finaliser: every input bit reaches every output bit
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return h


@njit(cache=True)
def tie_ranks(ci, cj, cid):
    """:func:`tie_rank` of arrays (n,) -> (n,) u8."""
    out = np.empty(ci.shape[0], np.uint64)
    for k in range(ci.shape[0]):
        out[k] = tie_rank(ci[k], cj[k], cid[k])
    return out


@njit(cache=True)
def _majority(votes, ci, cj, classes):
    """Per occupied cell (row of votes (n, C)) the column with the most votes; a tie goes to the
    tied class of highest :func:`tie_rank`."""
    out = np.zeros(votes.shape[0], np.int64)
    for s in range(votes.shape[0]):
        best, rank = 0, np.uint64(0)
        for c in range(votes.shape[1]):
            if votes[s, c] > votes[s, best] or c == 0:
                best, rank = c, tie_rank(ci[s], cj[s], classes[c])
            elif votes[s, c] == votes[s, best]:
                r = tie_rank(ci[s], cj[s], classes[c])
                if r > rank:
                    best, rank = c, r
        out[s] = best
    return out


def enclosed_holes(occupied: np.ndarray) -> np.ndarray:
    """Empty cells that the occupied region encloses (not connected to the grid's border)."""
    import cv2

    empty = (~occupied).astype(np.uint8)
    n, lab = cv2.connectedComponents(empty, connectivity=4)
    border = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])).tolist())
    holes = (lab > 0) & ~np.isin(lab, list(border))
    return holes
