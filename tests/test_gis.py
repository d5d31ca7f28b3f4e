"""Outputs that open where reef scientists work (issue 38): the cloud as LAZ, the ortho grid as
GeoTIFFs, a TagLab project — read back with laspy and tifffile, and by GDAL/PDAL where installed."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import subprocess

import numpy as np
import pytest

import reeffield
from reeffield.io.geotiff import NODATA, read_geotiff
from reeffield.io.laz import QUANTUM, read_laz
from reeffield.io.ply import ply_points, read_ply
from reeffield.ortho import ortho_grid_chunked

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

# the constructor parameters TagLab's loader passes a project's JSON to (cnr-isti-vclab/TagLab,
# source/Project.py, Image.py, Channel.py, Label.py): a key outside these makes Project(**data) raise
TAGLAB_PROJECT = {"filename", "labels", "images", "correspondences", "spatial_reference_system", "metadata",
                  "image_metadata_template", "genet", "dictionary_name", "dictionary_description", "working_area",
                  "region_attributes", "markers"}
TAGLAB_IMAGE = {"rect", "map_px_to_mm_factor", "width", "height", "channels", "id", "name", "georef_filename",
                "workspace", "metadata", "annotations", "working_area", "layers", "export_dataset_area",
                "acquisition_date", "grid"}
TAGLAB_LABEL = {"id", "name", "description", "fill", "border", "visible"}


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    d = tmp_path_factory.mktemp("gis")
    video = write_clip(d / "clip.mp4", frames=45)
    cfg = reeffield.with_overrides(reeffield.preset("balanced"), **{
        "video.camera": str(pinhole_json(d / "cam.json")), "depth.model": str(depthpose_graph(d / "dp.onnx")),
        "segment.model": str(segment_graph(d / "seg.onnx")), "depth.rate_fps": 10.0, "depth.refine": False,
        "ortho.mosaic": True})
    return reeffield.map_video(video, d / "out" / "reef.ply", cfg)


def test_the_laz_holds_the_ply_within_its_quantum(mapped):
    v, info = read_ply(mapped.paths["ply"])
    las, wkt, names = read_laz(mapped.paths["laz"])
    assert las.header.version.major == 1 and las.header.version.minor == 4 and las.header.point_format.id == 7
    assert len(las.points) == len(v) > 0
    for axis in "xyz":
        assert np.abs(np.asarray(las[axis]) - v[axis]).max() <= QUANTUM / 2 + 1e-6
    assert (np.asarray(las.classification) == v["scalar_class"]).all()
    np.testing.assert_array_equal(np.asarray(las.confidence), v["scalar_confidence"])
    for c in ("red", "green", "blue"):
        assert (np.asarray(las[c]) == v[c].astype(np.uint16) * 257).all()
    # every class in the cloud is named in the lookup record, as in the PLY header
    assert set(np.unique(v["scalar_class"]).tolist()) <= set(names)
    assert {c["id"]: c["name"][:15] for c in info["classes"]} == names
    units = "metre" if mapped.record.units == "metres" else "model unit"
    assert wkt.startswith("LOCAL_CS[") and f'UNIT["{units}"' in wkt


def test_the_geotiffs_are_the_ortho_grid_north_up(mapped):
    grid = ortho_grid_chunked(ply_points(mapped.paths["ply"]), mapped.record.ortho.cell,
                              mapped.record.config["ortho"]["top_fraction"])
    classes, ci = read_geotiff(mapped.paths["class_tif"])
    dem, di = read_geotiff(mapped.paths["dem_tif"])
    rgba, ri = read_geotiff(mapped.paths["ortho_tif"])
    np.testing.assert_array_equal(classes, grid.label[::-1])
    np.testing.assert_array_equal(dem[::-1][grid.occupied], grid.height[grid.occupied].astype(np.float32))
    assert (dem[::-1][~grid.occupied] == NODATA).all() and di["nodata"] == NODATA
    np.testing.assert_array_equal(rgba[::-1][..., :3][grid.occupied], grid.rgb[grid.occupied])
    assert (rgba[::-1][..., 3] == np.where(grid.occupied, 255, 0)).all()
    for info in (ci, di, ri):  # top-left corner: the grid's origin x, and its top edge in y
        assert info["origin"] == pytest.approx((grid.origin[0], grid.origin[1] + grid.shape[0] * grid.cell))
        assert info["cell"] == pytest.approx(grid.cell) and "local map frame" in info["citation"]
    # the colour table is the class table's
    v, info = read_ply(mapped.paths["ply"])
    for c in info["classes"]:
        assert tuple(ci["colormap"][:, c["id"]] // 257) == tuple(c["color"])


def test_the_taglab_project_is_what_taglab_reads(mapped):
    project = json.loads(mapped.paths["taglab"].read_text())
    assert set(project) <= TAGLAB_PROJECT
    (image,) = project["images"]
    assert set(image) <= TAGLAB_IMAGE
    assert "Empty" in project["labels"] and all(set(label) <= TAGLAB_LABEL for label in project["labels"].values())
    assert isinstance(image["map_px_to_mm_factor"], str) and float(image["map_px_to_mm_factor"]) > 0
    dt.date.fromisoformat(image["acquisition_date"])
    kinds = {c["type"]: c["filename"] for c in image["channels"]}
    assert set(kinds) == {"RGB", "DEM"}
    rgb, _ = read_geotiff(kinds["RGB"])  # the final outputs, not the staged files
    assert (image["height"], image["width"]) == rgb.shape[:2] and max(rgb.shape[:2]) <= 32767
    _, ply_info = read_ply(mapped.paths["ply"])
    names = {c["name"] for c in ply_info["classes"]}
    assert names <= set(project["labels"])
    dictionary = json.loads(mapped.paths["taglab_dictionary"].read_text())
    assert {"Name", "Description", "Labels"} <= set(dictionary)
    assert {label["name"] for label in dictionary["Labels"]} == names


def test_the_mosaic_is_finer_than_the_grid_and_placed_on_it(mapped):
    rgba, mi = read_geotiff(mapped.paths["mosaic_tif"])
    height, hi = read_geotiff(mapped.paths["mosaic_dem_tif"])
    _, gi = read_geotiff(mapped.paths["ortho_tif"])
    assert rgba.shape[:2] == height.shape and rgba.shape[2] == 4 and max(rgba.shape[:2]) <= 32767
    assert mi["cell"] < gi["cell"]  # video pixels (in this small test clip, half a grid cell)
    assert mi["origin"][0] == pytest.approx(gi["origin"][0])  # the same west edge
    assert (rgba[..., 3] > 0).mean() > 0.3  # the keyframes cover most of the map
    assert hi["nodata"] == NODATA and (height[rgba[..., 3] > 0] != NODATA).all()
    project = json.loads(mapped.paths["taglab"].read_text())
    kinds = {c["type"]: c["filename"] for c in project["images"][0]["channels"]}
    assert kinds == {"RGB": str(mapped.paths["mosaic_tif"].resolve()), "DEM": str(mapped.paths["mosaic_dem_tif"].resolve())}
    # TagLab's scale is mm per pixel; a map in model units has none to give (1)
    expected = mi["cell"] * 1000 if mapped.record.units == "metres" else 1.0
    assert float(project["images"][0]["map_px_to_mm_factor"]) == pytest.approx(expected, rel=1e-5)
    # the mosaic's second pass over the video counts apart: the record's frames are the map's (45
    # frames at 30 fps, every third to depth-pose at 10 fps)
    assert mapped.record.video.frames_mapped == mapped.record.frames.with_pose == 15


@pytest.mark.skipif(shutil.which("gdalinfo") is None, reason="GDAL's gdalinfo is not installed")
def test_gdal_reads_the_geotiffs(mapped):
    for role in ("class_tif", "dem_tif", "ortho_tif"):
        out = subprocess.run(["gdalinfo", str(mapped.paths[role])], capture_output=True, text=True, check=True).stdout
        assert "Pixel Size" in out and "Origin" in out, out
        # a local engineering CRS (GDAL 3 says ENGCRS, older ones LOCAL_CS), with the map's units
        assert ("ENGCRS" in out or "LOCAL_CS" in out) and "local map frame" in out, out
        assert ('LENGTHUNIT["metre"' in out) == (mapped.record.units == "metres"), out
    assert "NoData Value=-9999" in subprocess.run(["gdalinfo", str(mapped.paths["dem_tif"])], capture_output=True,
                                                  text=True, check=True).stdout
    assert "Color Table" in subprocess.run(["gdalinfo", str(mapped.paths["class_tif"])], capture_output=True,
                                           text=True, check=True).stdout


@pytest.mark.skipif(shutil.which("pdal") is None, reason="PDAL is not installed")
def test_pdal_reads_the_laz(mapped):
    out = subprocess.run(["pdal", "info", "--summary", str(mapped.paths["laz"])], capture_output=True, text=True,
                         check=True).stdout
    assert json.loads(out)["summary"]["num_points"] == mapped.record.points
