"""Point labels on real footage (reeffield eval --points): formats, label vocabularies, the scores,
and, on a synthetic dive, that points sampled from its truth give the pixel metric's accuracy."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from reeffield import points as P
from reeffield.cli import app
from reeffield.errors import InputError
from reeffield.models import read_manifest

runner = CliRunner()
DEMO = Path(__file__).resolve().parents[2] / "shared/data/reef"


def _write(path: Path, header: list[str], rows: list[list]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_both_point_formats_are_read(tmp_path):
    video = P.read_points(_write(tmp_path / "v.csv", ["frame", "x", "y", "label", "confidence"],
                                 [[10, 5, 6, "sand", 3], [41, 7.5, 8, "live_coral", ""]]))
    assert video == [P.PointLabel(10, 5.0, 6.0, "sand", 3), P.PointLabel(41, 7.5, 8.0, "live_coral", 0)]
    coralnet = P.read_points(_write(tmp_path / "c.csv", ["Name", "Row", "Column", "Label"], [["a.jpg", 20, 30, "Sand"]]))
    assert coralnet == [P.PointLabel(str(tmp_path / "a.jpg"), 30.0, 20.0, "Sand", 0)]  # Row is y, Column is x


@pytest.mark.parametrize("header,rows,says", [
    (["a", "b"], [[1, 2]], "neither"),
    (["frame", "x", "y", "label"], [["ten", 1, 2, "sand"]], "line 2"),
    (["frame", "x", "y", "label"], [[1, "nan", 2, "sand"]], "not a number"),
    (["frame", "x", "y", "label"], [], "no labelled points"),
])
def test_a_broken_points_file_is_one_clear_error(tmp_path, header, rows, says):
    with pytest.raises(InputError, match=says):
        P.read_points(_write(tmp_path / "p.csv", header, rows))


def test_labels_resolve_to_groups_and_classes():
    assert P.resolve_label("sand", {}) == P.Target(P.SAND, None)
    assert P.resolve_label("Sand", {}) == P.Target(P.SAND, None)  # a group word stays a group, in any case
    assert P.resolve_label("branching dead", {}) == P.Target(P.HARD_OTHER, "branching dead")
    assert P.resolve_label("22", {}) == P.Target(P.LIVE, "branching alive")
    assert P.resolve_label("rock", {}) == P.Target(P.HARD_OTHER)
    assert P.resolve_label("unsure", {}).coarse == P.UNSURE
    assert P.resolve_label("CCA", {}) is None
    assert P.resolve_label("CCA", {"cca": "hard_other"}) == P.Target(P.HARD_OTHER)
    # every class of the default table has a group; bleached coral counts as live
    assert P.coarse_of_class("branching bleached") == P.LIVE
    assert P.coarse_of_class("transect line") == P.TAPE


def test_sand_vs_hard_counts_a_third_answer_as_wrong():
    def sp(truth, pred_class):
        return P.ScoredPoint(P.PointLabel(0, 0, 0, truth), P.resolve_label(truth, {}), pred_class,
                             P.coarse_of_class(pred_class))

    scored = [sp("sand", "sand"), sp("sand", "rubble"), sp("live_coral", "rubble"), sp("hard_other", "branching alive"),
              sp("hard_other", "fish"), sp("tape", "transect line")]
    s = P.score(scored, ["sand", "rubble"]).summary()
    sh = s["sand_vs_hard"]
    assert sh["points"] == 5 and sh["accuracy"] == pytest.approx(3 / 5)  # the fish answer is wrong
    assert sh["sand_recall"] == pytest.approx(0.5) and sh["sand_precision"] == pytest.approx(1.0)
    assert s["live_vs_other_hard"]["points"] == 2 and s["live_vs_other_hard"]["accuracy"] == 0.0
    assert s["coarse_accuracy"] == pytest.approx(2 / 6)


needs_models = pytest.mark.skipif("segment" not in read_manifest()["models"], reason="no shipped segment model")


@pytest.fixture(scope="module")
def lens_dive(tmp_path_factory):
    d = tmp_path_factory.mktemp("points") / "dive"
    r = runner.invoke(app, ["synth", "--out", str(d), "--seed", "4343", "--size", "640x360", "--duration", "2",
                            "--gt-every", "15", "--lens", "hero10"])
    assert r.exit_code == 0, r.output
    return d


@needs_models
def test_points_sampled_from_the_truth_give_the_pixel_accuracy(lens_dive, tmp_path):
    from reeffield.evaluate import evaluate_segmentation

    rng = np.random.default_rng(0)
    rows = []
    names = {c.id: c.name for c in __import__("reeffield.classes", fromlist=["CORALSCAPES"]).CORALSCAPES}
    for png in sorted((lens_dive / "gt/labels").glob("*.png")):
        lab = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        H, W = lab.shape
        # inside the part of the distorted frame the rectified view keeps
        xs, ys = rng.integers(int(0.1 * W), int(0.9 * W), 150), rng.integers(int(0.1 * H), int(0.9 * H), 150)
        # confidence 3 and 1 in turn: the report splits by it
        rows += [[int(png.stem), int(x), int(y), names[int(lab[y, x])], 3 - 2 * (i % 2)]
                 for i, (x, y) in enumerate(zip(xs, ys)) if lab[y, x]]
    pts = _write(tmp_path / "pts.csv", ["frame", "x", "y", "label", "confidence"], rows)
    out = tmp_path / "eval.json"
    r = runner.invoke(app, ["eval", "--points", str(pts), str(lens_dive / "dive.mp4"), "--json", str(out),
                            "--overlay", str(tmp_path / "ov")])
    assert r.exit_code == 0, r.output
    assert "sand vs hard benthos" in r.output
    summary = json.loads(out.read_text())["points"]
    pixels = evaluate_segmentation("segment", [lens_dive], every=1, flip=True)
    # the same frames, the same path: within the sampling error of ~500 points (and the lens' border)
    assert summary["fine_points"] > 400
    assert abs(summary["fine_accuracy"] - pixels["pixel_accuracy"]) < 0.05, (summary["fine_accuracy"], pixels)
    assert len(list((tmp_path / "ov").glob("frame*.png"))) == len({r[0] for r in rows})
    sure = summary["by_label_confidence"]["3"]["sand_vs_hard"]["points"]
    assert 0 < sure < summary["sand_vs_hard"]["points"] and "labels of confidence >= 3" in r.output


def test_points_on_frames_the_video_does_not_have_are_refused(lens_dive, tmp_path):
    pts = _write(tmp_path / "p.csv", ["frame", "x", "y", "label"], [[5000, 10, 10, "sand"]])
    r = runner.invoke(app, ["eval", "--points", str(pts), str(lens_dive / "dive.mp4")])
    assert r.exit_code == 1 and "not in" in r.output and "Traceback" not in r.output


def test_unknown_labels_are_named_not_dropped(lens_dive, tmp_path):
    pts = _write(tmp_path / "p.csv", ["frame", "x", "y", "label"], [[0, 10, 10, "sand"], [0, 11, 10, "Porites?"]])
    r = runner.invoke(app, ["eval", "--points", str(pts), str(lens_dive / "dive.mp4")])
    assert r.exit_code == 1 and "'Porites?'" in r.output and "--mapping" in r.output


@needs_models
@pytest.mark.skipif(not (DEMO / "demo_points.csv").exists(), reason="../shared/data/reef is not here")
def test_the_real_clip_is_scored_on_its_points(tmp_path):
    out = tmp_path / "real.json"
    r = runner.invoke(app, ["eval", "--points", str(DEMO / "demo_points.csv"), str(DEMO / "demo_input.mp4"),
                            "--frames", "41,103", "--json", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())["points"]
    assert s["frames"] == [41, 103]
    assert s["points"] + s["skipped"] == 60  # 30 points a frame
    assert set(s["by_label_confidence"]) == {"2", "3"}  # the file has a confidence column


@needs_models
def test_coralnet_points_on_still_images_are_scored(lens_dive, tmp_path):
    """CoralNet's export on stills: Name,Row,Column,Label with --images; the images go through the same
    lens rectification as a video of that size."""
    import av

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    with av.open(str(lens_dive / "dive.mp4")) as c:
        for k, frame in enumerate(c.decode(video=0)):
            if k in (0, 15):
                cv2.imwrite(str(imgs / f"img{k}.png"), cv2.cvtColor(frame.to_ndarray(format="rgb24"), cv2.COLOR_RGB2BGR))
            if k > 15:
                break
    rows = []
    for k in (0, 15):
        lab = cv2.imread(str(lens_dive / f"gt/labels/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        names = {c.id: c.name for c in __import__("reeffield.classes", fromlist=["CORALSCAPES"]).CORALSCAPES}
        for y, x in ((100, 200), (200, 300), (250, 400), (150, 500)):
            rows.append([f"img{k}.png", y, x, names[int(lab[y, x])]])
    pts = _write(tmp_path / "coralnet.csv", ["Name", "Row", "Column", "Label"], rows)
    out = tmp_path / "c.json"
    r = runner.invoke(app, ["eval", "--points", str(pts), "--images", str(imgs), "--json", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())["points"]
    assert s["points"] == 8 and s["frames"] == [str(imgs / "img0.png"), str(imgs / "img15.png")]
    r = runner.invoke(app, ["eval", "--points", str(pts), str(lens_dive / "dive.mp4")])
    assert r.exit_code == 1 and "CoralNet image points" in r.output


def test_bad_frames_and_a_missing_video_are_one_clear_error(lens_dive, tmp_path):
    pts = _write(tmp_path / "p.csv", ["frame", "x", "y", "label"], [[0, 10, 10, "sand"]])
    for args, says in ((["--frames", "ten"], "not a list of frame numbers"), (["--frames", "7"], "no labelled point"),
                       ([], "needs the video")):
        video = [] if not args else [str(lens_dive / "dive.mp4")]
        r = runner.invoke(app, ["eval", "--points", str(pts), *video, *args])
        assert r.exit_code == 1 and says in r.output and "Traceback" not in r.output, r.output


def test_scores_split_by_label_confidence():
    by_confidence = P.by_confidence

    def point(label, conf, said):
        return P.ScoredPoint(P.PointLabel(0, 1, 1, label, conf), P.resolve_label(label, {}), said, P.coarse_of_class(said))

    scored = [point("sand", 1, "rubble"), point("sand", 2, "sand"), point("sand", 3, "sand"),
              point("hard_other", 2, "rubble"), point("hard_other", 3, "sand")]
    got = by_confidence(scored, ["sand", "rubble"])
    assert got[2]["sand_vs_hard"]["points"] == 4 and got[2]["sand_vs_hard"]["sand_recall"] == 1.0
    assert got[3]["sand_vs_hard"]["points"] == 2 and got[3]["sand_vs_hard"]["accuracy"] == 0.5
    assert by_confidence([P.ScoredPoint(P.PointLabel(0, 1, 1, "sand"), P.resolve_label("sand", {}), "sand", "sand")],
                         ["sand"]) == {}  # no confidence column: no split
