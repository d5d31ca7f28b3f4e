"""Reading clouds back: reeffield's own PLY, and the same cloud saved again by CloudCompare.

A scientist crops the reef in CloudCompare and asks `reeffield cover` for the cover of the crop.
CloudCompare 2.11.3 (the files in tests/data, made by tests/data/make_cloudcompare_fixtures.py) keeps
the points and their scalar fields but writes scalar_class as float and drops reeffield's header
comments (units, class table); before 2026-12-18 reeffield read such a file with its own record
layout, silently wrong, and crashed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from typer.testing import CliRunner

from reeffield.cli import app
from reeffield.errors import InputError
from reeffield.io.cover_csv import read_cover
from reeffield.io.ply import ply_chunks, read_header, read_ply

DATA = Path(__file__).parent / "data"
ORIGINAL = DATA / "grid.reeffield.ply"
SAVED_AGAIN = [DATA / "grid.cloudcompare.ply", DATA / "grid.cloudcompare_ascii.ply"]
runner = CliRunner()


def _cover(path: Path, out: Path, *extra: str) -> dict[str, float]:
    r = runner.invoke(app, ["cover", str(path), "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    rows, metric = read_cover(out)
    assert metric
    return {row.name: row.percent for row in rows}


@pytest.mark.parametrize("path", SAVED_AGAIN, ids=["binary", "ascii"])
def test_a_cloud_saved_again_by_cloudcompare_reads_as_the_original(path):
    want, info0 = read_ply(ORIGINAL)
    got, info = read_ply(path)
    assert info0["units"] == "metres" and info0["units_stated"]
    assert not info["units_stated"] and not info["classes"]  # CloudCompare dropped the comments
    for k in ("x", "y", "z", "scalar_confidence"):
        assert np.allclose(got[k], want[k], atol=1e-5), k  # ASCII keeps 6 significant digits
    for k in ("red", "green", "blue", "scalar_class"):
        assert np.array_equal(got[k], want[k]), k
    # chunked reading (the ortho path) gives the same records
    assert np.array_equal(np.concatenate(list(ply_chunks(path, chunk=37))), got)


@pytest.mark.parametrize("path", SAVED_AGAIN, ids=["binary", "ascii"])
def test_cover_of_a_cloud_saved_again_asks_for_its_units_then_matches(path, tmp_path):
    assert _cover(ORIGINAL, tmp_path / "a.csv") == {"sand": 50.0, "branching alive": 25.0, "rubble": 25.0}
    r = runner.invoke(app, ["cover", str(path), "--out", str(tmp_path / "b.csv")])
    assert r.exit_code == 1 and "does not say its units" in r.output and "--units metres" in r.output
    assert _cover(path, tmp_path / "b.csv", "--units", "metres") == _cover(ORIGINAL, tmp_path / "c.csv")


def test_units_that_contradict_the_header_are_refused(tmp_path):
    r = runner.invoke(app, ["cover", str(ORIGINAL), "--units", "model", "--out", str(tmp_path / "a.csv")])
    assert r.exit_code == 1 and "says it is in metres" in r.output


def _write(tmp_path: Path, fields: list[tuple[str, str]], values: dict, text: bool = False, byte_order: str = "<"):
    rec = np.empty(len(next(iter(values.values()))), fields)
    for k, v in values.items():
        rec[k] = v
    path = tmp_path / "other.ply"
    PlyData([PlyElement.describe(rec, "vertex")], text=text, byte_order=byte_order).write(str(path))
    return path


def test_any_layout_with_coordinates_and_classes_reads(tmp_path):
    # doubles, big-endian, normals in between, a class named "class" and no colour or confidence
    xyz = np.random.default_rng(0).random((50, 3))
    path = _write(tmp_path, [("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("nx", ">f4"), ("ny", ">f4"), ("nz", ">f4"),
                             ("class", ">i4")],
                  {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "nx": 0, "ny": 0, "nz": 1, "class": 17},
                  byte_order=">")
    v, _ = read_ply(path)
    assert np.allclose(v["x"], xyz[:, 0], atol=1e-6) and (v["scalar_class"] == 17).all()
    assert (v["red"] == 128).all() and (v["scalar_confidence"] == 1.0).all()


@pytest.mark.parametrize("fields, values, needle", [
    ([("x", "f4"), ("y", "f4"), ("z", "f4")], {"x": 0, "y": 0, "z": 0}, "no class field"),
    ([("x", "f4"), ("y", "f4"), ("scalar_class", "u1")], {"x": 0, "y": 0, "scalar_class": 5}, "no x, y, z"),
    ([("x", "f4"), ("y", "f4"), ("z", "f4"), ("scalar_class", "f4")], {"x": 0, "y": 0, "z": 0, "scalar_class": 2.5},
     "not class ids"),
])
def test_a_cloud_without_what_cover_needs_gets_one_clear_error(tmp_path, fields, values, needle):
    path = _write(tmp_path, fields, {k: np.full(10, v) for k, v in values.items()})
    with pytest.raises(InputError, match=needle):
        read_ply(path)


@pytest.mark.parametrize("cut_bytes", [500, 5])  # whole points missing; the last point cut mid-line
def test_a_truncated_cloud_saved_again_is_refused(tmp_path, cut_bytes):
    for src in SAVED_AGAIN:
        data = src.read_bytes()
        cut = tmp_path / src.name
        cut.write_bytes(data[: len(data) - cut_bytes])
        with pytest.raises(InputError, match="truncated"):
            read_header(cut) if "ascii" not in src.name else read_ply(cut)
