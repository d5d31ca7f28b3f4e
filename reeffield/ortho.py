"""Gravity-aligned ortho grid of a levelled cloud (+z up), and benthic cover.

Per cell of the grid (5 cm when metric): the 30% highest points vote — class by majority, RGB and
height by mean — so the map shows the reef's top surface, as a photo from above would. Cover is
cells per class over the occupied cells of classes that count for cover; empty cells the occupied
map encloses are reported as holes (what the video did not see).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .classes import COVER_GROUPS, ClassTable
from .io.cover_csv import CoverRow, cover_rows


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


def ortho_grid(xyz: np.ndarray, rgb: np.ndarray, label: np.ndarray, cell: float, top_fraction: float = 0.3,
               bounds: tuple[float, float, float, float] | None = None) -> OrthoGrid:
    """Grid the points (N, 3) of a levelled cloud. bounds = (x0, y0, x1, y1) crops the grid."""
    xyz = np.asarray(xyz, np.float64)
    if bounds is None:
        if not len(xyz):
            raise ValueError("no points to grid")
        x0, y0 = np.floor(xyz[:, :2].min(axis=0) / cell) * cell
        x1, y1 = xyz[:, :2].max(axis=0)
    else:
        x0, y0, x1, y1 = bounds
    W = max(1, int(math.ceil((x1 - x0) / cell)))
    H = max(1, int(math.ceil((y1 - y0) / cell)))
    ij = np.floor((xyz[:, :2] - (x0, y0)) / cell).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    ij, z, rgb, label = ij[inside], xyz[inside, 2], rgb[inside], label[inside]
    flat = ij[:, 1] * W + ij[:, 0]
    n = H * W
    count = np.bincount(flat, minlength=n)
    # the top `top_fraction` of each cell's points by height
    order = np.lexsort((-z, flat))
    flat_s = flat[order]
    starts = np.concatenate([[0], np.cumsum(count)])[:-1]
    rank = np.arange(len(order)) - starts[flat_s]
    quota = np.maximum(1, np.ceil(top_fraction * count[flat_s]).astype(np.int64))
    top = order[rank < quota]
    cells = flat[top]
    k = np.bincount(cells, minlength=n).astype(np.float64)
    height = np.full(n, np.nan)
    nz = k > 0
    height[nz] = np.bincount(cells, weights=z[top], minlength=n)[nz] / k[nz]
    mean_rgb = np.zeros((n, 3), np.uint8)
    for c in range(3):
        mean_rgb[nz, c] = np.round(np.bincount(cells, weights=rgb[top, c].astype(np.float64), minlength=n)[nz] / k[nz])
    # majority class among the top points
    key = cells * 256 + label[top].astype(np.int64)
    keys, votes = np.unique(key, return_counts=True)
    kc = keys // 256
    best = np.lexsort((-votes, kc))
    first = np.concatenate([[True], kc[best][1:] != kc[best][:-1]])
    lab = np.zeros(n, np.uint8)
    lab[kc[best][first]] = (keys[best][first] % 256).astype(np.uint8)
    return OrthoGrid((float(x0), float(y0)), float(cell), lab.reshape(H, W), mean_rgb.reshape(H, W, 3),
                     height.reshape(H, W).astype(np.float32), count.reshape(H, W).astype(np.int32))


def enclosed_holes(occupied: np.ndarray) -> np.ndarray:
    """Empty cells that the occupied region encloses (not connected to the grid's border)."""
    import cv2

    empty = (~occupied).astype(np.uint8)
    n, lab = cv2.connectedComponents(empty, connectivity=4)
    border = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])).tolist())
    holes = (lab > 0) & ~np.isin(lab, list(border))
    return holes


def cover_counts(grid: OrthoGrid, table: ClassTable, ignore: tuple[int, ...] = ()) -> dict[int, int]:
    """Occupied cells per class id, without the classes that do not count for cover."""
    ids, n = np.unique(grid.label[grid.occupied], return_counts=True)
    counts = {}
    for cid, k in zip(ids.tolist(), n.tolist()):
        if cid in ignore or cid not in table.ids:
            continue
        if table.by_id(cid).in_cover:
            counts[cid] = k
    return counts


def cover(grid: OrthoGrid, table: ClassTable, ignore: tuple[int, ...] = (), scale: float = 1.0) -> list[CoverRow]:
    """Cover rows; areas in (units x scale)²."""
    return cover_rows(cover_counts(grid, table, ignore), (grid.cell * scale) ** 2, table)


def group_cover(rows: list[CoverRow]) -> dict[str, float]:
    """Percent cover per field group (hard coral alive, bleached, dead coral, algae, ...)."""
    out = {g: 0.0 for g in COVER_GROUPS}
    for r in rows:
        if r.group:
            out[r.group] = out.get(r.group, 0.0) + r.percent
    return out
