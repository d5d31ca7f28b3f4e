"""An orthomosaic at the resolution the video supports: the keyframes' own pixels projected onto
the map's height model, north up, for TagLab and QGIS (a colony outlined on mm-scale pixels, not
on the ortho grid's 5 cm cells).

Each mosaic pixel (x, y) takes its height from the DEM (the ortho grid's heights, bilinear between
cell centres, holes filled from the nearest cell), is projected into every keyframe that sees it,
and takes a weighted mean of their colours. A view's weight falls steeply with its distance and
obliqueness, (cos θ / d)^8 with θ the angle between the ray and the vertical: the nearest, most
frontal view dominates each pixel (sharp), while seams between views are blended over the band
where two views weigh alike. The DEM is 2.5D: what an overhang hides is not tested for.

Memory is bounded: the mosaic is cut into tiles, a tile is accumulated in memory only while
keyframes that see it are being projected (known in advance from the footprints), then written
as RGBA to a file-backed array; the GeoTIFF is written from that array tile by tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

TILE = 512
WEIGHT_POWER = 8.0


@dataclass(frozen=True)
class MosaicGrid:
    """origin (x0, y0): the corner of pixel row 0 / column 0 at the lowest x and y; px: pixel edge
    (map units); shape (rows, cols). Row i lies at y0 + (i + 0.5) px (north up is rows reversed)."""

    origin: tuple[float, float]
    px: float
    shape: tuple[int, int]


def ground_sample_distance(depths: np.ndarray, focal_px: float) -> float:
    """The median footprint of one video pixel on the seabed (map units): depth / focal length."""
    return float(np.median(depths)) / focal_px


def mosaic_grid(grid, px: float, max_side: int) -> MosaicGrid:
    """The mosaic over the ortho grid's extent at pixel size ``px``, coarsened (px grown) so that
    neither side exceeds ``max_side`` pixels."""
    rows_m, cols_m = grid.shape[0] * grid.cell, grid.shape[1] * grid.cell
    px = max(px, max(rows_m, cols_m) / max_side)
    shape = (max(1, int(math.ceil(rows_m / px))), max(1, int(math.ceil(cols_m / px))))
    return MosaicGrid(tuple(grid.origin), px, shape)


def filled_heights(grid) -> np.ndarray:
    """The ortho grid's heights (H, W) f4 with every empty cell given its nearest cell's height."""
    import cv2

    h = grid.height.astype(np.float32)
    empty = ~np.isfinite(h)
    if not empty.any():
        return h
    if empty.all():
        return np.zeros_like(h)
    # the nearest occupied cell of every empty one (OpenCV's distance transform with labels)
    _, labels = cv2.distanceTransformWithLabels(empty.astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    src = np.zeros(labels.max() + 1, np.float32)
    ys, xs = np.nonzero(~empty)
    src[labels[ys, xs]] = h[ys, xs]
    return src[labels]


@njit(cache=True)
def _dem_at(dem, x0, y0, cell, x, y):
    """Bilinear height of the DEM (cell centres at x0 + (j + 0.5) cell) at (x, y), clamped."""
    H, W = dem.shape
    fx = (x - x0) / cell - 0.5
    fy = (y - y0) / cell - 0.5
    j = min(max(int(math.floor(fx)), 0), W - 1)
    i = min(max(int(math.floor(fy)), 0), H - 1)
    j1 = min(j + 1, W - 1)
    i1 = min(i + 1, H - 1)
    ax = min(max(fx - j, 0.0), 1.0)
    ay = min(max(fy - i, 0.0), 1.0)
    top = dem[i, j] * (1 - ax) + dem[i, j1] * ax
    bot = dem[i1, j] * (1 - ax) + dem[i1, j1] * ax
    return top * (1 - ay) + bot * ay


@njit(parallel=True, cache=True, fastmath=True)
def _splat(acc, wsum, r0, c0, mx0, my0, px, dem, dx0, dy0, cell, image, K, R_cw, t_cw, cam_z, power):
    """Add one keyframe's view of the tile at mosaic rows/cols (r0, c0): every tile pixel projected
    into ``image`` (H, W, 3) u1 by K [R_cw | t_cw], weighted (cos θ / d)^power; ``cam_z`` is the
    camera centre's height (the ray's vertical share is (cam_z - z) / d)."""
    th, tw = wsum.shape
    H, W = image.shape[0], image.shape[1]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for a in prange(th):
        y = my0 + (r0 + a + 0.5) * px
        for b in range(tw):
            x = mx0 + (c0 + b + 0.5) * px
            z = _dem_at(dem, dx0, dy0, cell, x, y)
            pc0 = R_cw[0, 0] * x + R_cw[0, 1] * y + R_cw[0, 2] * z + t_cw[0]
            pc1 = R_cw[1, 0] * x + R_cw[1, 1] * y + R_cw[1, 2] * z + t_cw[1]
            pc2 = R_cw[2, 0] * x + R_cw[2, 1] * y + R_cw[2, 2] * z + t_cw[2]
            if pc2 <= 1e-6:
                continue
            u = fx * pc0 / pc2 + cx
            v = fy * pc1 / pc2 + cy
            if u < 0.0 or v < 0.0 or u > W - 1.0 or v > H - 1.0:
                continue
            d = math.sqrt(pc0 * pc0 + pc1 * pc1 + pc2 * pc2)
            cos_t = max(cam_z - z, 0.0) / d
            if cos_t <= 0.05:
                continue
            w = (cos_t / d) ** power
            # bilinear colour
            ui = int(u)
            vi = int(v)
            ui1 = min(ui + 1, W - 1)
            vi1 = min(vi + 1, H - 1)
            au = u - ui
            av = v - vi
            for ch in range(3):
                top = image[vi, ui, ch] * (1 - au) + image[vi, ui1, ch] * au
                bot = image[vi1, ui, ch] * (1 - au) + image[vi1, ui1, ch] * au
                acc[a, b, ch] += w * (top * (1 - av) + bot * av)
            wsum[a, b] += w


def footprint_tiles(mg: MosaicGrid, dem: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                    size: tuple[int, int]) -> list[tuple[int, int]]:
    """The tiles (tile row, tile col) a keyframe may see: each tile's box (its extent, from the
    DEM's lowest to highest height) projected into the image must meet it. Conservative: a box
    partly behind the camera counts as seen."""
    W, H = size
    rows, cols = mg.shape
    nty, ntx = (rows + TILE - 1) // TILE, (cols + TILE - 1) // TILE
    r, c = np.meshgrid(np.arange(nty), np.arange(ntx), indexing="ij")
    r, c = r.ravel(), c.ravel()
    span = TILE * mg.px
    corners = []
    for dy in (0.0, 1.0):
        for dx in (0.0, 1.0):
            for z in (float(np.min(dem)), float(np.max(dem))):
                x = mg.origin[0] + (c + dx) * span
                y = mg.origin[1] + (r + dy) * span
                corners.append(np.stack([x, y, np.full_like(x, z)], -1))
    pts = np.stack(corners, 1)  # (tiles, 8, 3)
    R_cw = T_world_cam[:3, :3].T
    pc = (pts - T_world_cam[:3, 3]) @ R_cw.T
    behind = (pc[..., 2] <= 1e-6).any(1)
    z = np.maximum(pc[..., 2], 1e-6)
    u = K[0, 0] * pc[..., 0] / z + K[0, 2]
    v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    inside = (u.max(1) >= 0) & (u.min(1) <= W - 1) & (v.max(1) >= 0) & (v.min(1) <= H - 1)
    # a box wholly behind the camera is not seen; one across the image plane may be
    in_front = (pc[..., 2] > 1e-6).any(1)
    keep = np.where(behind, in_front, inside)
    return [(int(a), int(b)) for a, b in zip(r[keep], c[keep])]


class MosaicBuilder:
    """Accumulate keyframes into the mosaic tile by tile; ``out`` is a zeroed (rows, cols, 4) u1
    RGBA array (a file-backed one for a long dive), north up (row 0 the highest y), written as tiles
    finish; alpha 0 where no keyframe saw the pixel or the map has no points.

    ``dem`` is the grid's heights with holes filled (:func:`filled_heights`); ``last_use`` maps
    each tile to the index of the last keyframe that sees it: after that keyframe the tile is
    final and leaves memory."""

    def __init__(self, mg: MosaicGrid, grid, dem: np.ndarray, out: np.ndarray, last_use: dict):
        self.mg, self.grid, self.dem, self.out, self.last_use = mg, grid, dem, out, last_use
        self.footprint = map_footprint(grid)
        self.live: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def _tile(self, key):
        if key not in self.live:
            r, c = key
            rows, cols = self.mg.shape
            th, tw = min(TILE, rows - r * TILE), min(TILE, cols - c * TILE)
            self.live[key] = (np.zeros((th, tw, 3), np.float32), np.zeros((th, tw), np.float32))
        return self.live[key]

    def add(self, index: int, image: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, tiles) -> None:
        """Project keyframe ``index`` (its rectified full-size image and pose) into ``tiles``."""
        R_cw = T_world_cam[:3, :3].T.copy()
        t_cw = -R_cw @ T_world_cam[:3, 3]
        g = self.grid
        for key in tiles:
            acc, wsum = self._tile(key)
            _splat(acc, wsum, key[0] * TILE, key[1] * TILE, self.mg.origin[0], self.mg.origin[1], self.mg.px,
                   self.dem, g.origin[0], g.origin[1], g.cell, image, K.astype(np.float64), R_cw, t_cw,
                   float(T_world_cam[2, 3]), WEIGHT_POWER)
        for key in [k for k in self.live if self.last_use.get(k, -1) <= index]:
            self._finish(key)

    def _finish(self, key) -> None:
        acc, wsum = self.live.pop(key)
        r, c = key[0] * TILE, key[1] * TILE
        th, tw = wsum.shape
        tile = np.zeros((th, tw, 4), np.uint8)
        seen = (wsum > 0) & occupied_mask(self.footprint, self.grid, self.mg, r, c, th, tw)
        tile[..., :3][seen] = np.clip(acc[seen] / wsum[seen, None] + 0.5, 0, 255).astype(np.uint8)
        tile[..., 3] = np.where(seen, 255, 0)
        rows = self.mg.shape[0]
        self.out[rows - r - th:rows - r, c:c + tw] = tile[::-1]  # north up: the highest y in row 0

    def close(self) -> None:
        for key in list(self.live):
            self._finish(key)


def map_footprint(grid) -> np.ndarray:
    """(H, W) bool: the ortho cells with points or next to one — where the mosaic shows the map,
    not the DEM's filled holes beyond it."""
    import cv2

    return cv2.dilate(grid.occupied.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def occupied_mask(footprint: np.ndarray, grid, mg: MosaicGrid, r0: int, c0: int, th: int, tw: int) -> np.ndarray:
    """(th, tw) bool: the mosaic pixels of a tile (rows from r0, columns from c0) whose ortho cell
    is in ``footprint`` (:func:`map_footprint`)."""
    ys = mg.origin[1] + (r0 + np.arange(th) + 0.5) * mg.px
    xs = mg.origin[0] + (c0 + np.arange(tw) + 0.5) * mg.px
    i = np.clip(((ys - grid.origin[1]) / grid.cell).astype(int), 0, grid.shape[0] - 1)
    j = np.clip(((xs - grid.origin[0]) / grid.cell).astype(int), 0, grid.shape[1] - 1)
    return footprint[i[:, None], j[None, :]]


def dem_block(dem: np.ndarray, grid, mg: MosaicGrid, r0: int, r1: int) -> np.ndarray:
    """Heights (r1 - r0, cols) f4 of mosaic rows r0..r1 (from the lowest y), bilinear in the DEM."""
    import cv2

    ys = mg.origin[1] + (np.arange(r0, r1) + 0.5) * mg.px
    xs = mg.origin[0] + (np.arange(mg.shape[1]) + 0.5) * mg.px
    mx = np.broadcast_to(((xs - grid.origin[0]) / grid.cell - 0.5)[None, :], (r1 - r0, mg.shape[1]))
    my = np.broadcast_to(((ys - grid.origin[1]) / grid.cell - 0.5)[:, None], (r1 - r0, mg.shape[1]))
    return cv2.remap(dem, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
