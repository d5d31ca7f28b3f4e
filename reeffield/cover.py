"""Benthic cover: cells per class of the ortho grid, over the classes that count for cover.

One row per class (``CoverRow``); percent is over the occupied cells of classes that count
(``BenthicClass.in_cover``), so water, fish and transect gear never dilute it; the group roll-up
(hard coral alive, bleached, dead coral, algae, ...) sums the rows per field group.
``cover_from_cloud`` recomputes a cloud's cover with another cell, ignore list or scale
(``reeffield cover``); reading and writing the CSV is ``io.cover_csv``'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .classes import CORALSCAPES, COVER_GROUPS, ClassTable
from .config import OrthoConfig, ScaleConfig
from .errors import InputError
from .ortho import OrthoGrid, ortho_grid_chunked


@dataclass(frozen=True)
class CoverRow:
    id: int
    name: str
    group: str
    cells: int
    area: float  # in the map's units squared (m² when metric)
    percent: float


def cover_rows(counts: dict[int, int], cell_area: float, table: ClassTable) -> list[CoverRow]:
    """Cover rows from cell counts per class id; classes outside cover are dropped."""
    kept = {cid: n for cid, n in counts.items() if n > 0 and cid in table.ids and table.by_id(cid).in_cover}
    total = sum(kept.values())
    rows = []
    for cid in sorted(kept):
        c = table.by_id(cid)
        n = kept[cid]
        rows.append(CoverRow(cid, c.name, c.group or "", n, n * cell_area, 100.0 * n / total))
    return rows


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


@dataclass(frozen=True)
class CloudCover:
    rows: list[CoverRow]
    groups: dict[str, float]
    metric: bool  # areas in m² (else in model units²)
    cell: float  # the grid cell, in the cloud's units x scale


def cloud_cell(cloud: str | Path, cell: float | None = None, scale: float = 1.0, units: str | None = None,
               top_fraction: float = OrthoConfig.top_fraction) -> tuple[float, bool, ClassTable]:
    """(cell, metric, class table) that :func:`cover_from_cloud` would use for ``cloud``, from its
    header alone: refuses (InputError) what cannot give a cover — no points, units neither stated
    nor given and no cell, a cell or scale that is not a finite positive number."""
    from .io.ply import read_header

    cloud = Path(cloud)
    _, n, info = read_header(cloud)
    if not n:
        raise InputError(f"{cloud} has no points", "map the dive again")
    if units is not None:
        if units not in ("metres", "model"):
            raise InputError(f"--units {units}: unknown", "give --units metres or --units model")
        if info["units_stated"] and (info["units"] == "metres") != (units == "metres"):
            raise InputError(f"--units {units}, but {cloud.name} says it is in {info['units']}",
                             "leave --units out for a cloud whose header states its units")
        info["units"] = "metres" if units == "metres" else "model units"
    ScaleConfig(factor=scale)  # a finite positive number
    metric = info["units"] == "metres" or scale != 1.0
    if cell is None:
        if not metric and not info["units_stated"]:
            raise InputError(f"{cloud.name} does not say its units (saved again by another program?)",
                             "give --units metres if reeffield map wrote it in metres, or --cell")
        if not metric:
            raise InputError("the cloud is in model units", "give --cell (model units) or --scale to metres")
        cell = OrthoConfig.cell_m
    OrthoConfig(cell_m=cell, top_fraction=top_fraction)  # a cell that is a size, a share of points
    table = ClassTable.from_metadata(info["classes"]) if info["classes"] else CORALSCAPES
    return cell, metric, table


def cover_from_cloud(cloud: str | Path, cell: float | None = None, ignore: tuple[int, ...] = (), scale: float = 1.0,
                     units: str | None = None, top_fraction: float = OrthoConfig.top_fraction) -> CloudCover:
    """The cover of a reeffield PLY (also one saved again by CloudCompare), streamed from disk.

    ``cell`` in the cloud's units x ``scale`` (default 5 cm when the cloud is metric); ``ignore``
    class ids left out; ``units`` ("metres" or "model") for a cloud whose header does not say
    (:func:`cloud_cell` refuses what cannot give a cover)."""
    from .io.ply import ply_points

    cell, metric, table = cloud_cell(cloud, cell, scale, units, top_fraction)
    grid = ortho_grid_chunked(ply_points(Path(cloud), lambda xyz: xyz * scale), cell, top_fraction)
    rows = cover(grid, table, tuple(ignore))
    return CloudCover(rows, group_cover(rows), metric, cell)
