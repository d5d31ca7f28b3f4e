"""Every bad input to `reeffield map` is one clear error line, a non-zero exit and nothing written."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from reeffield.cli import app
from reeffield.config import preset, with_overrides
from reeffield.models import sha256

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    d = tmp_path_factory.mktemp("errors")
    return {"dir": d, "video": write_clip(d / "clip.mp4", frames=45), "camera": pinhole_json(d / "cam.json"),
            "dp": depthpose_graph(d / "dp.onnx"), "seg": segment_graph(d / "seg.onnx")}


def _map(kit, video, out, *extra, dp=None, seg=None):
    return runner.invoke(app, ["map", str(video), "--out", str(out), "--camera", str(kit["camera"]),
                               "--depth-model", str(dp or kit["dp"]), "--segment-model", str(seg or kit["seg"]),
                               *extra])


def _one_error(r, *needles):
    assert r.exit_code == 1, r.output
    errs = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1 and "Traceback" not in r.output, r.output
    # the one line is all there is: no empty progress bar of a map that never started
    assert [ln for ln in r.output.splitlines() if ln.strip()] == errs, r.output
    for n in needles:
        assert n in r.output, r.output


def _nothing_written(folder, allowed):
    left = {p.name for p in folder.iterdir()} - set(allowed)
    assert not left, left


def test_missing_video(kit, tmp_path):
    _one_error(_map(kit, tmp_path / "nope.mp4", tmp_path / "reef.ply"), "video not found")
    _nothing_written(tmp_path, [])


def test_zero_length_video(kit, tmp_path):
    v = tmp_path / "empty.mp4"
    v.write_bytes(b"")
    _one_error(_map(kit, v, tmp_path / "reef.ply"), "is empty")
    _nothing_written(tmp_path, ["empty.mp4"])


def test_not_a_video(kit, tmp_path):
    v = tmp_path / "notes.mp4"
    v.write_text("dive log: saw a turtle\n" * 50)
    _one_error(_map(kit, v, tmp_path / "reef.ply"), "not a readable video")
    _nothing_written(tmp_path, ["notes.mp4"])


def test_recording_cut_off_before_its_index(kit, tmp_path):
    # a flat battery mid-dive: the frames (mdat) are on the card, the index (moov) never got written
    data = kit["video"].read_bytes()
    v = tmp_path / "GX030042.MP4"
    v.write_bytes(data[: data.index(b"moov") - 4])
    _one_error(_map(kit, v, tmp_path / "reef.ply"), "cut off while recording", "repair")
    _nothing_written(tmp_path, ["GX030042.MP4"])


@pytest.mark.parametrize("content", ["text", "cut off"])
def test_a_bad_video_prints_one_line_on_the_terminal(kit, tmp_path, content):
    """FFmpeg's own complaints ("moov atom not found") go to the process's stderr, below what the
    CliRunner sees: a real process shows the user the one error line and nothing else."""
    v = tmp_path / "bad.mp4"
    data = kit["video"].read_bytes()
    v.write_bytes(b"dive log: saw a turtle\n" * 50 if content == "text" else data[: data.index(b"moov") - 4])
    r = subprocess.run([sys.executable, "-m", "reeffield.cli", "map", str(v), "--out", str(tmp_path / "reef.ply"),
                        "--camera", str(kit["camera"]), "--depth-model", str(kit["dp"]),
                        "--segment-model", str(kit["seg"])], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("error:"), lines


def test_folder_instead_of_video(kit, tmp_path):
    _one_error(_map(kit, tmp_path, tmp_path / "reef.ply"), "is a folder")


@pytest.mark.parametrize("args, needle", [(["--start", "10"], "--start 10 s is outside"),
                                          (["--start", "0:01", "--end", "0:00.5"], "--end"),
                                          (["--end", "99"], "outside the window"),
                                          (["--start", "abc"], "cannot read the time")])
def test_window_outside_the_video(kit, tmp_path, args, needle):
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", *args), needle)
    _nothing_written(tmp_path, [])


def test_broken_model_file(kit, tmp_path):
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"\x00\x01garbage" * 100)
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", dp=bad), "not a loadable ONNX model")
    _nothing_written(tmp_path, ["broken.onnx"])


def test_model_of_the_wrong_kind(kit, tmp_path):
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", dp=kit["seg"]), "is a segment model, not a depthpose")


@pytest.mark.parametrize("meta, needle", [({"reeffield.window": None}, "lacks reeffield.window"),
                                          ({"reeffield.schema": 2}, "schema 2"),
                                          ({"reeffield.kind": "flow"}, "unknown kind")])
def test_model_breaking_the_contract(kit, tmp_path, meta, needle):
    bad = depthpose_graph(tmp_path / "bad.onnx", metadata=meta)
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", dp=bad), needle)


def test_segment_with_wrong_channel_count(kit, tmp_path):
    bad = segment_graph(tmp_path / "seg3.onnx", class_ids=(5, 9), channels=3)
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", seg=bad), "3 channels but the class table has 2")


def test_checksum_mismatch(kit, tmp_path, monkeypatch):
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(kit["dp"], folder / "depthpose.onnx")
    shutil.copy(kit["seg"], folder / "segment.onnx")
    manifest = {"schema": 1, "models": {
        "depthpose": {"file": "depthpose.onnx", "sha256": "0" * 64, "kind": "depthpose"},
        "segment": {"file": "segment.onnx", "sha256": sha256(folder / "segment.onnx"), "kind": "segment"}}}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("REEFFIELD_MODELS", str(folder))
    r = runner.invoke(app, ["map", str(kit["video"]), "--out", str(tmp_path / "reef.ply"), "--camera",
                            str(kit["camera"])])
    _one_error(r, "fails its sha256 check")
    r = runner.invoke(app, ["models"])
    assert r.exit_code == 0 and "fails its sha256" in r.output and "segment" in r.output


def test_unknown_model_name(kit, tmp_path):
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", dp="no-such-model"), "no model named 'no-such-model'")


def test_unwritable_output(kit, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _one_error(_map(kit, kit["video"], f / "reef.ply"), "is a file, not a folder")


def test_bad_preset_and_camera(kit, tmp_path):
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", "--preset", "turbo"), "unknown preset")
    r = runner.invoke(app, ["map", str(kit["video"]), "--out", str(tmp_path / "reef.ply"), "--camera", "gopro-13",
                            "--depth-model", str(kit["dp"]), "--segment-model", str(kit["seg"])])
    _one_error(r, "unknown camera profile")
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", "--seg-zoom", "0.5"), "zoom 0.5 is below 1")
    assert not list(tmp_path.glob("reef.*"))


def test_interrupt_leaves_no_partial_outputs(kit, tmp_path):
    from reeffield import pipeline

    cfg = with_overrides(preset("balanced"), **{"video.camera": str(kit["camera"]), "depth.model": str(kit["dp"]),
                                                "segment.model": str(kit["seg"]), "depth.rate_fps": 10.0,
                                                "depth.refine": False})
    calls = []

    def progress(stage, k, n):
        calls.append(k)
        if k == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pipeline.run(cfg, [kit["video"]], tmp_path / "reef.ply", progress=progress)
    _nothing_written(tmp_path, [])


def test_a_failing_segmentation_worker_stops_the_map_cleanly(kit, tmp_path, monkeypatch):
    """Keyframes are segmented in a worker thread: its error reaches the caller, nothing is
    written, and neither the worker nor the decoder thread outlives the map."""
    import threading

    from reeffield import pipeline
    from reeffield.segment import Segmenter

    real = Segmenter.__call__
    calls = []

    def failing(self, canvas, out_size):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("segmentation broke")
        return real(self, canvas, out_size)

    monkeypatch.setattr(Segmenter, "__call__", failing)
    cfg = with_overrides(preset("balanced"), **{"video.camera": str(kit["camera"]), "depth.model": str(kit["dp"]),
                                                "segment.model": str(kit["seg"]), "depth.rate_fps": 10.0,
                                                "depth.refine": False})
    with pytest.raises(RuntimeError, match="segmentation broke"):
        pipeline.run(cfg, [kit["video"]], tmp_path / "reef.ply")
    _nothing_written(tmp_path, [])
    alive = [t.name for t in threading.enumerate() if t.name.startswith(("reeffield-segment", "reeffield-decode"))]
    assert alive == [], alive


@pytest.mark.parametrize("signame, code, line", [("SIGTERM", 143, "terminated (SIGTERM) — nothing was written"),
                                                 ("SIGINT", 130, "interrupted — nothing was written")])
def test_a_signal_during_a_map_unwinds_it(kit, tmp_path, monkeypatch, signame, code, line):
    """kill (SIGTERM) or Ctrl-C (SIGINT) arriving mid-map, here from the segmentation worker
    thread: the right exit code, one line, no partial output, no thread left, and the handler the
    process had is back. Ctrl-C raises wherever the main thread happens to be (often inside the
    depth/pose estimator, whose generator then ends without closing the frames it reads)."""
    import os
    import signal
    import threading

    from reeffield.segment import Segmenter

    sig = getattr(signal, signame)
    real = Segmenter.__call__
    calls = []

    def killed(self, canvas, out_size):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), sig)
        return real(self, canvas, out_size)

    monkeypatch.setattr(Segmenter, "__call__", killed)
    # the handler of an interactive shell's process, whatever this test run was started with (a
    # background job starts with SIGINT ignored, and a map leaves an ignored signal ignored)
    before = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
    started_with = signal.signal(sig, before)
    try:
        r = _map(kit, kit["video"], tmp_path / "reef.ply", "--rate", "10", "--no-refine")
        assert signal.getsignal(sig) == before
    finally:
        signal.signal(sig, started_with)
    assert r.exit_code == code, r.output
    assert line in r.output and "Traceback" not in r.output, r.output
    _nothing_written(tmp_path, [])
    alive = [t.name for t in threading.enumerate() if t.name.startswith(("reeffield-segment", "reeffield-decode"))]
    assert alive == [], alive


def test_sigterm_to_synth_leaves_no_partial_folder(tmp_path):
    """A real process killed while it renders: its .partial folder goes with it."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "dive"
    proc = subprocess.Popen([sys.executable, "-m", "reeffield.cli", "synth", "--out", str(out), "--size", "64x48",
                             "--duration", "600", "--codec", "mp4v"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".dive.*.partial")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert list(tmp_path.glob(".dive.*.partial")), "synth never started writing"
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "terminated (SIGTERM)" in err, err
    _nothing_written(tmp_path, [])


def test_chapters_play_as_one_dive(kit, tmp_path):
    r = runner.invoke(app, ["map", str(kit["video"]), str(kit["video"]), "--out", str(tmp_path / "reef.ply"),
                            "--camera", str(kit["camera"]), "--depth-model", str(kit["dp"]),
                            "--segment-model", str(kit["seg"]), "--rate", "10", "--no-refine"])
    assert r.exit_code == 0, r.output
    run = json.loads((tmp_path / "reef.run.json").read_text())
    assert run["frames"]["with_pose"] == 30 and len(run["inputs"]) == 2  # 2 x 1.5 s at 10 fps
    t = np.loadtxt(tmp_path / "reef.trajectory.txt")[:, 0]
    assert np.allclose(np.diff(t), 0.1, atol=1e-6)


def test_chapters_of_different_recordings_are_refused(kit, tmp_path):
    other = write_clip(tmp_path / "other.mp4", W=64, H=48, frames=10)
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", str(other)), "same recording")
