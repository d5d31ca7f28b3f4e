"""The ortho picture and the one-file HTML report; the report renders in headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

from reeffield.cli import app

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    W, H = 32, 24
    lm = np.zeros((H, W), np.int64)
    lm[:, 16:] = 1  # right half massive coral alive, left half sand
    args = ["map", str(write_clip(d / "clip.mp4", frames=60)), "--out", str(d / "reef.ply"), "--camera",
            str(pinhole_json(d / "cam.json")), "--depth-model", str(depthpose_graph(d / "dp.onnx", uncertainty=False)),
            "--segment-model", str(segment_graph(d / "seg.onnx", class_ids=(5, 17), label_map=lm)), "--rate", "10", "--no-refine",
            "--no-flip"]  # the graph's classes are image halves, whatever the image: not mirror-consistent
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return d


def test_report_is_self_contained(mapped):
    html = (mapped / "reef.report.html").read_text()
    assert "data:image/png;base64," in html and "<svg" in html
    assert not re.search(r"(src|href)=\"(https?:)?//", html)  # nothing fetched from anywhere
    assert "sand" in html and "massive/meandering alive" in html and "hard coral alive" in html


def test_cover_command_recomputes(mapped, tmp_path):
    out = tmp_path / "c.csv"
    r = runner.invoke(app, ["cover", str(mapped / "reef.ply"), "--cell", "0.1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    lines = out.read_text().splitlines()
    assert lines[0] == "id,name,group,cells,area_units2,percent"
    pct = {ln.split(",")[1]: float(ln.split(",")[-1]) for ln in lines[1:]}
    assert abs(sum(pct.values()) - 100) < 0.01 and 30 < pct["sand"] < 70
    r = runner.invoke(app, ["cover", str(mapped / "reef.ply"), "--cell", "0.1", "--ignore", "17", "--out",
                            str(tmp_path / "c2.csv")])
    assert r.exit_code == 0 and "100.00%  sand" in r.output
    r = runner.invoke(app, ["cover", str(mapped / "reef.ply")])
    assert r.exit_code == 1 and "model units" in r.output
    r = runner.invoke(app, ["cover", str(mapped / "reef.ply"), "--cell", "0.1", "--top-fraction", "0",
                            "--out", str(tmp_path / "c3.csv")])
    assert r.exit_code == 1 and "--top-fraction" in r.output and not (tmp_path / "c3.csv").exists()


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed")
def test_report_renders_in_headless_chromium(mapped, tmp_path):
    import cv2

    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1300,2600",
                    (mapped / "reef.report.html").as_uri()], check=True, capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] >= 1000
    # not a blank page: the charts and maps (below the 3D view) put colour on it
    colourful = (img.max(axis=2).astype(int) - img.min(axis=2)) > 40
    assert colourful.mean() > 0.01


def _chromium(args: list[str], tmp_path, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                           "--disable-background-networking", "--disable-component-update", "--disable-sync",
                           f"--user-data-dir={tmp_path / 'profile'}", *args], check=True, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed")
def test_the_3d_view_draws_the_cloud_in_headless_chromium(mapped, tmp_path):
    """The report's WebGL view draws its points (the page says how many it drew) and the canvas
    is not blank: inside the dark canvas, points of other colours."""
    import cv2

    report = (mapped / "reef.report.html").as_uri()
    dom = _chromium(["--virtual-time-budget=5000", "--dump-dom", report], tmp_path).stdout
    drawn = re.search(r'id="view3d" data-drawn="(\d+)"', dom)
    assert drawn and int(drawn.group(1)) > 100, dom[:500]
    shot = tmp_path / "view.png"
    _chromium([f"--screenshot={shot}", "--window-size=1300,1000", report], tmp_path)
    img = cv2.imread(str(shot))[:, :, ::-1].astype(int)
    canvas = np.abs(img - np.array([16, 32, 42])).sum(2) < 12  # the view's background colour
    ys, xs = np.nonzero(canvas)
    assert len(ys) > 10_000, "no 3D view on the first screen"
    box = img[ys.min():ys.max(), xs.min():xs.max()]
    points = np.abs(box - np.array([16, 32, 42])).sum(2) > 60
    assert points.mean() > 0.02, points.mean()


def test_the_report_names_the_dive_its_date_models_and_units(mapped):
    html = (mapped / "reef.report.html").read_text()
    assert "<title>reeffield report: clip" in html
    assert re.search(r"<th>date</th><td>\d{4}-\d{2}-\d{2} \(", html)
    assert "<th>segmentation</th>" in html and "<th>depth-pose</th>" in html
    # a map in model units says so in its warnings, not "none"
    assert "no metric scale" in html and "<li>none</li>" not in html


def test_without_a_mosaic_taglab_gets_the_grid_maps(mapped):
    import json

    project = json.loads((mapped / "reef.taglab.json").read_text())
    kinds = {c["type"]: c["filename"] for c in project["images"][0]["channels"]}
    assert kinds == {"RGB": str((mapped / "reef.ortho.tif").resolve()), "DEM": str((mapped / "reef.dem.tif").resolve())}
    assert not (mapped / "reef.mosaic.tif").exists()  # the mosaic is asked for (--mosaic), not made by default


def test_reeffield_view_writes_the_clouds_3d_page(mapped, tmp_path):
    page = tmp_path / "v.html"
    r = runner.invoke(app, ["view", str(mapped / "reef.ply"), "--out", str(page), "--points", "500"])
    assert r.exit_code == 0, r.output
    text = page.read_text()
    assert 'id="view3d"' in text and "massive/meandering alive" in text
    shown = re.search(r"([\d,]+) points\s+\(a uniform sample", text)
    assert shown and 0 < int(shown.group(1).replace(",", "")) <= 500
    assert not re.search(r"(src|href)=\"(https?:)?//", text)  # offline
    r = runner.invoke(app, ["view", str(mapped / "reef.ply"), "--out", str(page)])
    assert r.exit_code == 1 and "--force" in r.output  # nothing overwritten unasked
    if CHROMIUM:
        dom = _chromium(["--virtual-time-budget=5000", "--dump-dom", page.as_uri()], tmp_path).stdout
        assert re.search(r'data-drawn="([1-9]\d*)"', dom)


def test_view_points_thins_the_reports_3d_view(mapped, tmp_path):
    def shown(html: str) -> int:
        m = re.search(r"([\d,]+) points\s+\(a uniform sample", html)
        assert m, "the report's 3D view names its points"
        return int(m.group(1).replace(",", ""))

    full = shown((mapped / "reef.report.html").read_text())
    r = runner.invoke(app, ["map", str(mapped / "clip.mp4"), "--out", str(tmp_path / "reef.ply"), "--camera",
                            str(mapped / "cam.json"), "--depth-model", str(mapped / "dp.onnx"), "--segment-model",
                            str(mapped / "seg.onnx"), "--rate", "10", "--no-refine", "--no-flip", "--view-points", "50"])
    assert r.exit_code == 0, r.output
    assert full > 50 and 0 < shown((tmp_path / "reef.report.html").read_text()) <= 50
