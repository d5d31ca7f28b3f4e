"""Benthic cover tables: ``id,name,group,cells,area_<units>,percent`` — one row per class.

Percent is over the classes that count for cover (``BenthicClass.in_cover``); classes that do not
count are left out of the table. The area column's name says the units: ``area_m2`` when the map
is metric, ``area_units2`` in model units.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from ..cover import CoverRow
from ..errors import InputError
from .atomic import write_text_atomic


def format_cover(rows: list[CoverRow], metric: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "name", "group", "cells", "area_m2" if metric else "area_units2", "percent"])
    for r in rows:
        w.writerow([r.id, r.name, r.group, r.cells, f"{r.area:.4f}", f"{r.percent:.3f}"])
    return buf.getvalue()


def write_cover(path: str | Path, rows: list[CoverRow], metric: bool) -> None:
    write_text_atomic(path, format_cover(rows, metric))


def read_cover(path: str | Path) -> tuple[list[CoverRow], bool]:
    """Read a cover CSV -> (rows, metric)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            fields = reader.fieldnames or []
            metric = "area_m2" in fields
            area_key = "area_m2" if metric else "area_units2"
            rows = [CoverRow(int(r["id"]), r["name"], r["group"], int(r["cells"]), float(r[area_key]),
                             float(r["percent"])) for r in reader]
    except FileNotFoundError:
        raise InputError(f"cover table not found: {path}", "check the path") from None
    except (KeyError, ValueError) as e:
        raise InputError(f"{path} is not a reeffield cover table ({e})",
                         "expected columns id,name,group,cells,area_m2|area_units2,percent") from None
    return rows, metric
