"""The int8 copy of a shipped segmentation net: the CPU runs it where the manifest keeps one, checked
like the model; --fp32, a GPU, or a model given by a path outside a models folder run the float graph."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from reeffield.cli import app
from reeffield.config import preset
from reeffield.errors import ModelError
from reeffield.models import create_session, int8_copy, resolve, session_graph, sha256

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()


@pytest.fixture()
def shipped(tmp_path, monkeypatch):
    """A models folder whose segment net's int8 copy answers differently from its float graph (every
    pixel class 6 against class 5), so which graph ran shows in the answers."""
    folder = tmp_path / "models"
    folder.mkdir()
    depthpose_graph(folder / "depthpose.onnx")
    segment_graph(folder / "segment.onnx", class_ids=(5, 6))
    segment_graph(folder / "segment.int8.onnx", class_ids=(5, 6), label_map=np.ones((24, 32), np.int64))
    manifest = {"schema": 1, "models": {
        "depthpose": {"file": "depthpose.onnx", "sha256": sha256(folder / "depthpose.onnx"), "kind": "depthpose",
                      "int8": {"file": None, "kept": False, "sha256": None}},
        "segment": {"file": "segment.onnx", "sha256": sha256(folder / "segment.onnx"), "kind": "segment",
                    "int8": {"file": "segment.int8.onnx", "kept": True, "sha256": sha256(folder / "segment.int8.onnx")}}}}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("REEFFIELD_MODELS", str(folder))
    monkeypatch.setenv("REEFFIELD_USER_MODELS", str(tmp_path / "user"))
    return folder


def _label(sess) -> int:
    probs = sess.run(None, {"image": np.zeros((1, 24, 32, 3), np.uint8)})[0]
    return int(probs[0].argmax(0).mean().round())


def test_the_cpu_runs_the_kept_int8_copy(shipped):
    info = resolve("segment", "segment")
    assert int8_copy(info) == shipped / "segment.int8.onnx"
    assert session_graph(info, "cpu", int8=True) == (shipped / "segment.int8.onnx", "int8")
    assert session_graph(info, "cpu", int8=False) == (info.path, "fp32")
    assert _label(create_session(info, "cpu", int8=True)) == 1
    assert _label(create_session(info, "cpu")) == 0  # without asking: the model's own graph


def test_no_copy_where_none_is_kept_or_the_model_is_given_by_path(shipped, tmp_path):
    dp = resolve("depthpose", "depthpose")
    assert int8_copy(dp) is None and session_graph(dp, "cpu", int8=True)[1] == "fp32"
    elsewhere = shutil.copy(shipped / "segment.onnx", tmp_path / "mine.onnx")
    assert session_graph(resolve(str(elsewhere), "segment"), "cpu", int8=True)[1] == "fp32"
    # the shipped file given by its path is the shipped model, copy and all
    assert session_graph(resolve(str(shipped / "segment.onnx"), "segment"), "cpu", int8=True)[1] == "int8"


def test_a_changed_or_missing_copy_is_refused(shipped):
    info = resolve("segment", "segment")
    segment_graph(shipped / "segment.int8.onnx", class_ids=(5, 6), label_map=np.zeros((24, 32), np.int64))
    with pytest.raises(ModelError, match="fails its sha256 check"):
        create_session(info, "cpu", int8=True)
    assert _label(create_session(info, "cpu", int8=False)) == 0  # --fp32 still works
    (shipped / "segment.int8.onnx").unlink()
    with pytest.raises(ModelError, match="is missing"):
        session_graph(info, "cpu", int8=True)


def test_models_lists_the_copy(shipped):
    r = runner.invoke(app, ["models"])
    assert r.exit_code == 0, r.output
    assert "int8" in r.output and "refused" not in r.output


def test_map_records_which_graph_ran(shipped, tmp_path):
    video, cam = write_clip(tmp_path / "clip.mp4", frames=45), pinhole_json(tmp_path / "cam.json")
    cover = {}
    for flag, precision in (([], "int8"), (["--fp32"], "fp32")):
        out = tmp_path / precision / "reef.ply"
        r = runner.invoke(app, ["map", str(video), "--out", str(out), "--camera", str(cam), *flag])
        assert r.exit_code == 0, r.output
        record = json.loads(out.with_name("reef.run.json").read_text())
        assert record["models"]["segment"]["precision"] == precision
        assert record["models"]["depthpose"]["precision"] == "fp32"
        assert record["config"]["segment"]["int8"] is (precision == "int8")
        assert f"footage, {precision})" in " ".join(r.output.split())  # the terminal summary says it too
        cover[precision] = out.with_name("reef.cover.csv").read_text()
    assert cover["int8"] != cover["fp32"]  # the copy's answers, not the float graph's


def test_point_scores_use_the_graph_a_map_would(shipped, tmp_path):
    from reeffield import points as P

    video, cam = write_clip(tmp_path / "clip.mp4", frames=5), pinhole_json(tmp_path / "cam.json")
    pts = [P.PointLabel(source=2, x=40.0, y=30.0, label="sand")]
    cfg = preset("balanced").segment
    said = {}
    for int8 in (True, False):
        scored = P.predict_points(pts, "segment", replace(cfg, int8=int8), str(cam), video)[0]
        said[int8] = scored[0].predicted
    assert said[False] != said[True]


def test_a_gpu_runs_the_float_graph(shipped, monkeypatch):
    import reeffield.models as M

    info = resolve("segment", "segment")
    monkeypatch.setattr(M, "available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert session_graph(info, "auto", int8=True) == (info.path, "fp32")
    assert session_graph(info, "cpu", int8=True)[1] == "int8"  # --device cpu on that machine: the copy


def test_models_add_installs_an_int8_copy_only_of_the_same_model(shipped, tmp_path):
    from reeffield.models import add_model

    src = shutil.copy(shipped / "segment.onnx", tmp_path / "site.onnx")
    assert "int8" not in add_model(src, "plain")  # nothing beside it: nothing more installed
    shutil.copy(shipped / "segment.int8.onnx", tmp_path / "site.int8.onnx")
    entry = add_model(src, "site")
    assert entry["int8"]["sha256"] == sha256(tmp_path / "site.int8.onnx")
    assert session_graph(resolve("site", "segment"), "cpu", int8=True)[1] == "int8"
    # a copy of another model (other metadata) beside it is refused, and nothing is installed
    segment_graph(tmp_path / "other.onnx", class_ids=(5, 6), metadata={"reeffield.trained_on": "another site"})
    shutil.copy(shipped / "segment.int8.onnx", tmp_path / "other.int8.onnx")
    with pytest.raises(ModelError, match="is not its int8 copy"):
        add_model(tmp_path / "other.onnx", "other")
    assert not (tmp_path / "user" / "other.onnx").exists() and not (tmp_path / "user" / "other.int8.onnx").exists()


def test_a_changed_copy_stops_a_map_with_one_error_line(shipped, tmp_path):
    video, cam = write_clip(tmp_path / "clip.mp4", frames=45), pinhole_json(tmp_path / "cam.json")
    segment_graph(shipped / "segment.int8.onnx", class_ids=(5, 6), label_map=np.zeros((24, 32), np.int64))
    r = runner.invoke(app, ["map", str(video), "--out", str(tmp_path / "m" / "reef.ply"), "--camera", str(cam)])
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(errors) == 1 and "Traceback" not in r.output, r.output
    assert "segment.int8.onnx fails its sha256 check" in r.output and "--fp32" in r.output
    assert not (tmp_path / "m").exists() or not any((tmp_path / "m").iterdir())
    r = runner.invoke(app, ["map", str(video), "--out", str(tmp_path / "m" / "reef.ply"), "--camera", str(cam), "--fp32"])
    assert r.exit_code == 0, r.output


def test_eval_points_judges_the_graph_a_map_runs_unless_fp32(shipped, tmp_path):
    video, cam = write_clip(tmp_path / "clip.mp4", frames=5), pinhole_json(tmp_path / "cam.json")
    pts = tmp_path / "pts.csv"
    pts.write_text("frame,x,y,label\n2,40,30,sand\n2,60,20,sand\n")
    said = {}
    for flag in ([], ["--fp32"]):
        out = tmp_path / f"eval{len(flag)}.json"
        r = runner.invoke(app, ["eval", "--points", str(pts), str(video), "--camera", str(cam), "--json", str(out), *flag])
        assert r.exit_code == 0, r.output
        said[bool(flag)] = json.loads(out.read_text())["points"]
    assert said[False]["precision"] == "int8" and said[True]["precision"] == "fp32"
    # the float graph reads sand (channel 0) everywhere, the copy class 6: the copy's answers were scored
    assert said[True]["sand_vs_hard"]["sand_recall"] == 1.0 and said[False]["sand_vs_hard"]["sand_recall"] == 0.0
