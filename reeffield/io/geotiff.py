"""GeoTIFF rasters of the ortho grid, for QGIS, GDAL and TagLab: the class map (uint8 with its
colour table), the DEM (float32 heights with a nodata value) and the colour map (RGB + alpha).

Written with ``tifffile`` (pure Python, a wheel on every platform: no GDAL on the field laptop),
tiled and deflate-compressed, the georeferencing in the standard GeoTIFF tags: pixel scale, a tie
point and a GeoKey directory. The map has no geographic position (a GoPro under water has no GPS
fix), so the CRS is a local engineering frame, as GDAL reads a user-defined model type: x, y in
the levelled map frame (+z up along gravity, +x along the dive path), in metres when the map is
metric and in unnamed model units otherwise. Row 0 is the map's northern (+y) edge, as GIS
rasters are laid out.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..classes import ClassTable
from .atomic import atomic_path

NODATA = -9999.0  # the DEM's empty cells (a finite value: TagLab and older GDAL readers mishandle NaN)
TILE = (256, 256)

# GeoTIFF tags and keys (OGC GeoTIFF 1.1)
_PIXEL_SCALE, _TIEPOINT, _GEOKEYS, _GEOASCII, _GDAL_NODATA = 33550, 33922, 34735, 34737, 42113
_MODEL_TYPE, _RASTER_TYPE, _CITATION, _LINEAR_UNITS = 1024, 1025, 1026, 3076
_USER_DEFINED, _PIXEL_IS_AREA, _METRE = 32767, 1, 9001


def frame_citation(metric: bool) -> str:
    """The local CRS's name, as GIS tools show it."""
    units = "metres" if metric else "model units (no metric scale: relative)"
    return f"reeffield local map frame (+z up along gravity, +x along the dive path), {units}"


def geo_tags(origin: tuple[float, float], cell: float, rows: int, metric: bool, nodata: float | None = None):
    """tifffile ``extratags`` placing a (rows, cols) raster whose cell (0, 0) of the grid (lowest
    y, row 0 of OrthoGrid) has its corner at ``origin``; the raster itself is flipped so that its
    row 0 is the highest y."""
    x0, y0 = origin
    citation = frame_citation(metric) + "|"
    keys = [(_MODEL_TYPE, 0, 1, _USER_DEFINED), (_RASTER_TYPE, 0, 1, _PIXEL_IS_AREA),
            (_CITATION, _GEOASCII, len(citation), 0)]
    if metric:
        keys.append((_LINEAR_UNITS, 0, 1, _METRE))
    directory = [1, 1, 0, len(keys)] + [v for k in sorted(keys) for v in k]
    tags = [(_PIXEL_SCALE, "d", 3, (cell, cell, 0.0), True),
            (_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, x0, y0 + rows * cell, 0.0), True),
            (_GEOKEYS, "H", len(directory), tuple(directory), True),
            (_GEOASCII, "s", 0, citation, True)]
    if nodata is not None:
        tags.append((_GDAL_NODATA, "s", 0, f"{nodata:g}", True))
    return tags


def _write(path: Path, data: np.ndarray, tags, description: str, **kw) -> None:
    import tifffile

    with atomic_path(path) as tmp:
        # deflate at level 1: most of level 6's compression of these rasters at a fraction of its time
        tifffile.imwrite(tmp, data, tile=TILE, compression="zlib", compressionargs={"level": 1}, extratags=tags,
                         description=description, metadata=None, **kw)


def write_class_tiff(path: Path, grid, table: ClassTable, metric: bool) -> None:
    """The class of each cell (uint8 ids, 0 = empty), with the class table's colours as the TIFF
    colour map (QGIS shows it in the class colours; the ids are the PLY's ``scalar_class``)."""
    colormap = np.zeros((3, 256), np.uint16)
    lut = table.color_lut()  # (256, 3) u1
    colormap[:] = (lut.astype(np.uint16) * 257).T
    colormap[:, 0] = 0  # empty cells black
    names = "; ".join(f"{c.id} {c.name}" for c in table)
    _write(path, np.ascontiguousarray(grid.label[::-1]), geo_tags(grid.origin, grid.cell, grid.shape[0], metric),
           f"benthic class per cell (0 = no data); classes: {names}", photometric="palette", colormap=colormap)


def write_dem_tiff(path: Path, grid, metric: bool) -> None:
    """Height (float32, +z up, the map's units) of each cell; empty cells hold :data:`NODATA`."""
    h = np.where(grid.occupied, grid.height, NODATA).astype(np.float32)[::-1]
    write_height_tiff(path, np.ascontiguousarray(h), (grid.origin, grid.cell), metric)


def write_rgb_tiff(path: Path, grid, metric: bool) -> None:
    """The mean colour of each cell, alpha 0 where the map has no points."""
    rgba = np.zeros((*grid.shape, 4), np.uint8)
    rgba[..., :3] = grid.rgb
    rgba[..., 3] = np.where(grid.occupied, 255, 0)
    write_rgba_tiff(path, np.ascontiguousarray(rgba[::-1]), (grid.origin, grid.cell), metric, "mean colour per cell")


def write_rgba_tiff(path: Path, rgba: np.ndarray, placement: tuple[tuple[float, float], float], metric: bool,
                    description: str) -> None:
    """An (rows, cols, 4) u1 RGBA raster, already north up (row 0 the highest y), whose lowest-x,
    lowest-y corner is ``placement[0]`` and pixel ``placement[1]``; read tile by tile from
    ``rgba`` (a file-backed array stays on disk)."""
    origin, px = placement
    _write(path, rgba, geo_tags(origin, px, rgba.shape[0], metric), description, photometric="rgb", extrasamples=[2])


def write_height_tiff(path: Path, height: np.ndarray, placement: tuple[tuple[float, float], float],
                      metric: bool) -> None:
    """An (rows, cols) f4 height raster, north up, empty pixels :data:`NODATA` (as write_rgba_tiff)."""
    origin, px = placement
    _write(path, height, geo_tags(origin, px, height.shape[0], metric, NODATA), "height (+z up)",
           photometric="minisblack")


@contextmanager
def scratch_array(near: Path, shape: tuple, dtype):
    """A zeroed array backed by a temporary file beside ``near`` (removed afterwards): a mosaic
    larger than memory pages through the disk."""
    fd, tmp = tempfile.mkstemp(prefix=f".{Path(near).name}.", suffix=".scratch", dir=Path(near).parent)
    os.close(fd)
    try:
        arr = np.memmap(tmp, dtype=dtype, mode="w+", shape=shape)
        try:
            yield arr
        finally:
            del arr
    finally:
        os.unlink(tmp)


def read_geotiff(path: Path) -> tuple[np.ndarray, dict]:
    """(raster, georeferencing) of a GeoTIFF written here: ``origin`` (x, y of the raster's top-left
    corner), ``cell``, ``citation``, ``nodata`` (None when not set) and ``colormap`` (3, 256) or None."""
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        tags = page.tags
        scale = tags[_PIXEL_SCALE].value
        tie = tags[_TIEPOINT].value
        info = {"origin": (tie[3], tie[4]), "cell": scale[0], "citation": tags[_GEOASCII].value.rstrip("|"),
                "nodata": float(tags[_GDAL_NODATA].value) if _GDAL_NODATA in tags else None,
                "colormap": page.colormap, "geokeys": tags[_GEOKEYS].value}
        return page.asarray(), info
