"""The bad-input and fault catalogue (docs/reliability.md lists every case and what the tool does).

Each case makes its bad input here and checks what a user sees: the exit code, exactly one
``error:`` line (or the documented warning and the map it still makes), no traceback, nothing left
behind, and earlier results untouched. tests/test_errors.py holds the older cases of the same kind
(missing, empty and truncated videos, broken models, Ctrl-C and SIGTERM mid-map).
"""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from reeffield.cli import app

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()
OUTPUTS = ("reef.ply", "reef.trajectory.txt", "reef.cover.csv", "reef.ortho.png", "reef.report.html", "reef.run.json",
           "reef.laz", "reef.class.tif", "reef.dem.tif", "reef.ortho.tif",
           "reef.taglab.json", "reef.taglab-dictionary.json")


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    d = tmp_path_factory.mktemp("catalogue")
    return {"dir": d, "video": write_clip(d / "clip.mp4", frames=45), "camera": pinhole_json(d / "cam.json"),
            "dp": depthpose_graph(d / "dp.onnx"), "seg": segment_graph(d / "seg.onnx")}


def _map(kit, video, out, *extra, dp=None, seg=None, camera=None):
    return runner.invoke(app, ["map", str(video), "--out", str(out), "--camera", str(camera or kit["camera"]),
                               "--depth-model", str(dp or kit["dp"]), "--segment-model", str(seg or kit["seg"]),
                               "--rate", "10", "--no-refine", *extra])


def _one_error(r, *needles, code=1):
    assert r.exit_code == code, r.output
    errs = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1 and "Traceback" not in r.output, r.output
    for n in needles:
        assert n in r.output, r.output


def _left(folder: Path, allowed=()) -> set[str]:
    """Everything in ``folder`` (hidden files included) but ``allowed``."""
    return {p.name for p in folder.iterdir()} - set(allowed)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def previous(kit, tmp_path_factory):
    """A finished map: the earlier results every failing run below must leave as they are."""
    d = tmp_path_factory.mktemp("previous")
    r = _map(kit, kit["video"], d / "reef.ply")
    assert r.exit_code == 0, r.output
    assert _left(d) == set(OUTPUTS)
    return d


def _copy_of(previous: Path, tmp_path: Path) -> tuple[Path, dict]:
    out = tmp_path / "survey"
    out.mkdir()
    for name, data in _snapshot(previous).items():
        (out / name).write_bytes(data)
    return out, _snapshot(out)


# --- options: refused at once, one line, nothing written ------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (["--rate", "0"], "--rate 0 is out of range"), (["--rate", "-1"], "--rate -1 is out of range"),
    (["--voxel", "-1"], "--voxel -1 is out of range"), (["--scale", "nan"], "--scale nan is out of range"),
    (["--scale", "0"], "--scale 0 is out of range"), (["--sweep", "nan"], "--sweep nan is out of range"),
    (["--threads", "0"], "--threads 0 is out of range"), (["--transect-length", "inf"], "--transect-length inf"),
    (["--view-points", "0"], "--view-points 0 is out of range"),
])
def test_a_bad_option_is_one_line_and_leaves_earlier_results(kit, previous, tmp_path, args, needle):
    out, before = _copy_of(previous, tmp_path)
    _one_error(_map(kit, kit["video"], out / "reef.ply", "--force", *args), needle)
    assert _snapshot(out) == before  # nothing left behind, nothing touched


def test_force_onto_a_folder(kit, tmp_path):
    (tmp_path / "reef.ply").mkdir()
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", "--force"), "reef.ply is a folder")
    assert _left(tmp_path) == {"reef.ply"}


def test_existing_results_are_not_overwritten_without_force(kit, previous, tmp_path):
    out, before = _copy_of(previous, tmp_path)
    _one_error(_map(kit, kit["video"], out / "reef.ply"), "already exists", "--force")
    assert _snapshot(out) == before


def test_a_missing_output_folder_is_created_and_removed_again_if_the_run_fails(kit, tmp_path):
    r = _map(kit, kit["video"], tmp_path / "new" / "deeper" / "reef.ply")
    assert r.exit_code == 0, r.output
    assert _left(tmp_path / "new" / "deeper") == set(OUTPUTS)
    _one_error(_map(kit, kit["video"], tmp_path / "other" / "reef.ply", "--start", "99"), "outside the video")
    assert not (tmp_path / "other").exists()


# --- inputs that are not what they claim -------------------------------------------------------

def _pyav_clip(path: Path, W: int = 96, H: int = 64, frames: int = 45, codec: str = "libx264",
               times_s=None, fps: int = 30) -> Path:
    """A clip written by PyAV: ``codec`` video, frames at ``times_s`` (default every 1/fps)."""
    import av

    rng = np.random.default_rng(0)
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = s.time_base = Fraction(1, 90000)
        for i in range(frames):
            f = av.VideoFrame.from_ndarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), format="rgb24")
            t = times_s[i] if times_s is not None else i / fps
            f.pts, f.time_base = int(round(t * 90000)), Fraction(1, 90000)
            c.mux(s.encode(f))
        c.mux(s.encode(None))
    return path


def test_a_still_image_renamed_mp4(kit, tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "photo.jpg"), np.full((64, 96, 3), 90, np.uint8))
    (tmp_path / "photo.mp4").write_bytes((tmp_path / "photo.jpg").read_bytes())
    _one_error(_map(kit, tmp_path / "photo.mp4", tmp_path / "reef.ply"), "is a still image (JPEG)")
    _one_error(runner.invoke(app, ["info", str(tmp_path / "photo.mp4")]), "is a still image (JPEG)")
    assert _left(tmp_path) == {"photo.jpg", "photo.mp4"}


def test_an_audio_only_file(kit, tmp_path):
    import av

    path = tmp_path / "voice.m4a"
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("aac", rate=44100)
        for k in range(20):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 44100, k * 1024
            c.mux(s.encode(frame))
        c.mux(s.encode(None))
    _one_error(_map(kit, path, tmp_path / "reef.ply"), "voice.m4a")
    assert _left(tmp_path) == {"voice.m4a"}


def test_a_one_frame_video(kit, tmp_path):
    one = _pyav_clip(tmp_path / "one.mp4", frames=1)
    _one_error(_map(kit, one, tmp_path / "reef.ply"), "too short to map")
    assert _left(tmp_path) == {"one.mp4"}


def test_hevc_and_odd_sizes_map(kit, tmp_path):
    """H.265 (newer GoPros record it) and a size no camera uses both map like any other clip."""
    hevc = _pyav_clip(tmp_path / "hevc.mp4", codec="libx265")
    r = _map(kit, hevc, tmp_path / "a" / "reef.ply")
    assert r.exit_code == 0, r.output
    odd = write_clip(tmp_path / "odd.mp4", W=99, H=67, frames=45)
    r = _map(kit, odd, tmp_path / "b" / "reef.ply", camera=pinhole_json(tmp_path / "odd.json", W=99, H=67))
    assert r.exit_code == 0, r.output


def test_variable_frame_rate_is_said_not_silent(kit, tmp_path):
    """Frames closer than the nominal rate share a slot: the first keeps it, the map warns."""
    times = np.cumsum(np.where(np.arange(60) % 3 == 0, 1 / 90, 1 / 30))
    vfr = _pyav_clip(tmp_path / "vfr.mp4", frames=60, times_s=times - times[0])
    r = _map(kit, vfr, tmp_path / "reef.ply")
    assert r.exit_code == 0, r.output
    assert "frame rate varies" in r.output, r.output
    record = json.loads((tmp_path / "reef.run.json").read_text())
    assert any("frame rate varies" in w for w in record["warnings"])


# --- models whose metadata would break an output ------------------------------------------------

@pytest.mark.parametrize("meta, needle", [
    ({"reeffield.classes": [{"id": 5, "name": "sänd", "color": [1, 2, 3]}, {"id": 9, "name": "fish",
                                                                             "color": [1, 2, 3]}]}, "not printable ASCII"),
    ({"reeffield.classes": [{"id": 5, "name": "sand\nend_header", "color": [1, 2, 3]},
                            {"id": 9, "name": "fish", "color": [1, 2, 3]}]}, "not printable ASCII"),
    ({"reeffield.classes": [{"id": 5, "name": "sand", "color": [1, 2, 300]}, {"id": 9, "name": "fish",
                                                                              "color": [1, 2, 3]}]}, "colour"),
    ({"reeffield.classes": [{"id": 5, "name": "sand", "color": [1, 2, 3]}, {"id": 5, "name": "fish",
                                                                            "color": [1, 2, 3]}]}, "duplicate class ids"),
    ({"reeffield.input_size": "32x24"}, "input_size"), ({"reeffield.patch": [0, 10]}, "patch"),
    ({"reeffield.overlap": 1.5}, "overlap"),
])
def test_a_model_whose_metadata_would_break_an_output(kit, tmp_path, meta, needle):
    bad = segment_graph(tmp_path / "bad.onnx", metadata=meta)
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", seg=bad), "breaks the reeffield model contract", needle)
    assert _left(tmp_path) == {"bad.onnx"}


def test_a_channel_count_known_only_at_run_time(kit, tmp_path):
    """A graph whose probability channels follow its input's last axis (symbolic in the file):
    the load-time check cannot see the 3 channels against 2 classes; the first call does."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from reeffield.classes import CORALSCAPES

    from .graphs import _meta

    W, H = 32, 24
    nodes = [helper.make_node("Shape", ["image"], ["shape"]),
             helper.make_node("Slice", ["shape", "s0", "s1"], ["batch"]),
             helper.make_node("Slice", ["shape", "s3", "s4"], ["channels"]),
             helper.make_node("Concat", ["batch", "channels", "hw"], ["out_shape"], axis=0),
             helper.make_node("Expand", ["probs_const", "out_shape"], ["probs"])]
    inits = [numpy_helper.from_array(np.array([v], np.int64), n) for n, v in (("s0", 0), ("s1", 1), ("s3", 3), ("s4", 4))]
    inits += [numpy_helper.from_array(np.array([H, W], np.int64), "hw"),
              numpy_helper.from_array(np.full((1, 1, H, W), 0.5, np.float32), "probs_const")]
    graph = helper.make_graph(nodes, "symbolic_channels",
                              [helper.make_tensor_value_info("image", TensorProto.UINT8, ["B", H, W, "ch"])],
                              [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["B", "C", H, W])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    _meta(model, {"reeffield.kind": "segment", "reeffield.schema": 1, "reeffield.input_size": [W, H],
                  "reeffield.license": "test", "reeffield.trained_on": "nothing (test graph)",
                  "reeffield.classes": CORALSCAPES.subset((5, 9)).to_metadata(), "reeffield.patch": [9600, 6400],
                  "reeffield.overlap": 0.0})
    path = tmp_path / "sym.onnx"
    onnx.save(model, str(path))
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply", seg=path), "its class table has 2 classes")
    assert _left(tmp_path) == {"sym.onnx"}


# --- faults: the disk, a second run, signals, kills ----------------------------------------------

def test_a_full_disk_is_one_line_and_leaves_earlier_results(kit, previous, tmp_path, monkeypatch):
    def full(path, rgb):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr("reeffield.pipeline.write_png", full)
    out, before = _copy_of(previous, tmp_path)
    _one_error(_map(kit, kit["video"], out / "reef.ply", "--force"), "No space left on device", "nothing was written")
    assert _snapshot(out) == before


def test_a_second_run_into_the_same_output_is_refused(kit, tmp_path):
    from reeffield.io.atomic import OutputLock

    lock = OutputLock(tmp_path / "reef.ply")
    lock.acquire()
    try:
        _one_error(_map(kit, kit["video"], tmp_path / "reef.ply"), "another reeffield run is writing")
    finally:
        lock.release()
    assert _left(tmp_path) == set()
    assert _map(kit, kit["video"], tmp_path / "reef.ply").exit_code == 0  # free again


@pytest.mark.parametrize("phase", ["opening the models", "the first frame", "writing the outputs",
                                   "after the last output"])
@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_at_every_phase_stops_the_map_with_nothing_written(kit, previous, tmp_path, monkeypatch, phase,
                                                                   signame, code):
    """Before any frame (models loading), at the first frame's progress update, while the last
    outputs are written, and after the last one is written but before they are renamed into place
    (the mid-map case is tests/test_errors.py's): the signal's exit code, its one line, and the
    earlier results as they were."""
    from reeffield import pipeline

    sig = getattr(signal, signame)
    send = lambda: os.kill(os.getpid(), sig)  # noqa: E731
    if phase == "opening the models":
        real_resolve = pipeline.resolve

        def resolve(*a, **k):
            send()
            return real_resolve(*a, **k)

        monkeypatch.setattr(pipeline, "resolve", resolve)
    elif phase == "the first frame":
        real_frames = pipeline.Dive.frames

        def frames(self, *a, **k):
            for i, f in enumerate(real_frames(self, *a, **k)):
                if i == 0:
                    send()
                yield f

        monkeypatch.setattr(pipeline.Dive, "frames", frames)
    elif phase == "writing the outputs":
        real_write = pipeline.write_text_atomic

        def write(path, text):
            if ".report.html" in str(path):
                send()
            return real_write(path, text)

        monkeypatch.setattr(pipeline, "write_text_atomic", write)
    else:
        real_map = pipeline._map

        def late(*a, **k):
            record = real_map(*a, **k)
            send()
            return record

        monkeypatch.setattr(pipeline, "_map", late)
    out, before = _copy_of(previous, tmp_path)
    started_with = signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    try:
        r = _map(kit, kit["video"], out / "reef.ply", "--force")
    finally:
        signal.signal(sig, started_with)
    assert r.exit_code == code, r.output
    assert "nothing was written" in r.output and "Traceback" not in r.output, r.output
    assert _snapshot(out) == before


def test_outputs_commit_all_or_nothing_under_sigkill(tmp_path):
    """A process that commits staged outputs over and over is SIGKILLed at random moments; after
    each kill, what the next run does first (recover) leaves either the complete previous set or
    the complete new one, and no temporary file."""
    script = tmp_path / "committer.py"
    script.write_text(textwrap.dedent("""
        import sys
        from pathlib import Path
        from reeffield.io.atomic import StagedOutputs
        out = Path(sys.argv[1])
        roles = {r: out / f"reef.{r}" for r in ("ply", "csv", "png", "html", "json")}
        k = int((out / "generation").read_text()) if (out / "generation").exists() else 0
        while True:
            k += 1
            with StagedOutputs(roles, force=True) as st:
                for role in roles:
                    st[role].write_bytes((f"{k}:" + role).encode() * 20000)
                st.commit()
    """))
    rng = np.random.default_rng(0)
    outcomes = set()
    for k in range(30):
        if k >= 20 and outcomes:
            break
        proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stderr=subprocess.PIPE)
        # after twenty kills with none past a first commit (a loaded host starts Python slowly), later
        # ones wait longer
        time.sleep(0.3 + rng.uniform(0, 0.4) + 0.5 * max(0, k - 19))
        proc.kill()
        proc.wait()
        from reeffield.io.atomic import StagedOutputs

        roles = {r: tmp_path / f"reef.{r}" for r in ("ply", "csv", "png", "html", "json")}
        with StagedOutputs(roles):
            pass
        gens = {p.read_bytes().split(b":")[0] for p in roles.values() if p.exists()}
        assert len(gens) <= 1, gens  # one generation, never a mix
        if gens:
            assert all(p.exists() for p in roles.values())
            outcomes.add(gens.pop())
        hidden = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
        assert hidden == [], hidden
    assert outcomes  # the kills landed while it was committing, not only before the first commit


def test_forced_outputs_replace_the_earlier_map_whole(tmp_path):
    """With --force, an earlier map's output that the new run does not write (a mosaic, markers)
    goes with the commit: no output of one map is left beside another's. A commit killed after its
    renames is finished by the next run's recovery, removal included."""
    from reeffield.io.atomic import StagedOutputs, _journal_path

    roles = {r: tmp_path / f"reef.{r}" for r in ("ply", "markers", "mosaic")}
    for p in roles.values():
        p.write_text("old")
    with StagedOutputs(roles, force=True) as st:
        st["ply"].write_text("new")
        st.commit()
    assert roles["ply"].read_text() == "new"
    assert not roles["markers"].exists() and not roles["mosaic"].exists()
    # without force nothing of an earlier run is touched by a commit that does not write it
    roles["markers"].write_text("old")
    roles["ply"].unlink()
    with StagedOutputs(roles) as st:
        st["ply"].write_text("newer")
        st.commit()
    assert roles["markers"].read_text() == "old"
    # a journal left by a kill after the renames: the removal is redone on the next run
    _journal_path(roles["ply"]).write_text(json.dumps([["", str(roles["markers"])]]))
    with StagedOutputs(roles):
        pass
    assert not roles["markers"].exists() and roles["ply"].read_text() == "newer"


def test_cover_waits_for_no_map_writing_its_cloud(previous, tmp_path):
    """`cover` on a cloud a map is writing (its lock held) is one error line and writes nothing;
    once the map is done, it runs."""
    from reeffield.io.atomic import OutputLock

    out, before = _copy_of(previous, tmp_path)
    target = tmp_path / "cell10.csv"
    with OutputLock(out / "reef.ply"):
        r = runner.invoke(app, ["cover", str(out / "reef.ply"), "--cell", "0.1", "--out", str(target)])
        _one_error(r, "another reeffield run is writing")
    assert not target.exists() and _snapshot(out) == before
    r = runner.invoke(app, ["cover", str(out / "reef.ply"), "--cell", "0.1", "--out", str(target)])
    assert r.exit_code == 0, r.output
    assert target.exists() and not (out / ".reef.ply.lock").exists()


def _run_or_kill(cmd: list[str], seconds: float) -> float | None:
    """Run ``cmd``; SIGKILL it after ``seconds`` unless it ends first. The seconds it ran when it
    ended by itself, else None."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.perf_counter()
    try:
        proc.wait(timeout=seconds)
        return time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None


def test_a_killed_map_leaves_the_previous_or_the_new_result(kit, previous, tmp_path):
    """SIGKILL at random points of real maps (a fresh interpreter each): the outputs are the
    earlier complete set or a complete new one, once the next run has recovered what was left."""
    from reeffield.io.atomic import StagedOutputs
    from reeffield.io.ply import read_header

    out, before = _copy_of(previous, tmp_path)
    cmd = [sys.executable, "-m", "reeffield.cli", "map", str(kit["video"]), "--out", str(out / "reef.ply"),
           "--camera", str(kit["camera"]), "--depth-model", str(kit["dp"]), "--segment-model", str(kit["seg"]),
           "--rate", "10", "--no-refine", "--force"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    full = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    interrupted, extra = 0, 0
    kills = sorted(rng.uniform(0.3, 1.0, 10))
    while kills:
        ended = _run_or_kill(cmd, kills.pop(0) * full)
        if ended is not None:
            # a run that ended before its kill: the machine is quicker now than when the run was
            # timed (a shared host), so the next kills aim by this run
            full = min(full, ended)
        interrupted += any(p.name.startswith(".") for p in out.iterdir())  # it died mid-run
        if not kills and interrupted < 3 and extra < 6:
            kills.append(rng.uniform(0.3, 0.9))
            extra += 1
        with StagedOutputs({r: out / n for r, n in enumerate(OUTPUTS)}):
            pass
        names = _left(out)
        assert names == set(OUTPUTS), names
        record = json.loads((out / "reef.run.json").read_text())
        assert record["points"] == read_header(out / "reef.ply")[1]  # the cloud and its record belong together
    assert interrupted >= 3, interrupted  # kills landed inside runs, not only after them


def test_numba_caches_in_a_temporary_folder_when_neither_the_package_nor_home_is_writable(tmp_path, monkeypatch):
    from reeffield import numba_cache_dir

    pkg, home = tmp_path / "site", tmp_path / "home"
    pkg.mkdir()
    home.mkdir()
    assert numba_cache_dir(str(pkg), str(home), {}) is None  # numba's own choice works
    assert numba_cache_dir(str(pkg), str(home), {"NUMBA_CACHE_DIR": "/x"}) is None
    monkeypatch.setattr(os, "access", lambda p, mode: False)  # read-only everywhere (as root, chmod is ignored)
    chosen = numba_cache_dir(str(pkg), str(home), {})
    assert chosen and chosen.startswith(str(Path(__import__("tempfile").gettempdir())))
    monkeypatch.undo()
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["HOME"] = "/nonexistent"
    r = subprocess.run([sys.executable, "-c", "import reeffield, os; print(os.environ.get('NUMBA_CACHE_DIR'))"],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_control_bytes_in_telemetry_never_reach_the_terminal(tmp_path):
    from reeffield.synth import gpmf

    clip = _pyav_clip(tmp_path / "GX010001.MP4", frames=10)
    g = np.tile([[0.0, 1.0, 0.0]], (5, 1))
    gpmf.add_gpmf_track(clip, [gpmf.gravity_payload(g)], [0.33], gpmf.udta_gpmf("HERO\x1b[2J10", "L\x07", 87.0, "N"),
                        firmware="H21\x1b[31m.01")
    r = runner.invoke(app, ["info", str(clip)])
    assert r.exit_code == 0, r.output
    assert "\x1b" not in r.output and "\x07" not in r.output and "HERO[2J10" in r.output


# --- reeffield cover: cells, wild points, damaged headers ------------------------------------------

@pytest.mark.parametrize("cell", ["0", "-1", "nan", "inf"])
def test_cover_refuses_a_cell_that_is_not_a_size(previous, tmp_path, cell):
    r = runner.invoke(app, ["cover", str(previous / "reef.ply"), "--cell", cell, "--out", str(tmp_path / "c.csv")])
    _one_error(r, f"--cell {cell}")
    assert _left(tmp_path) == set()


def _cloud(path: Path, xyz: np.ndarray, head_edit=None) -> Path:
    from reeffield.classes import CORALSCAPES
    from reeffield.io.ply import VERTEX, header

    v = np.zeros(len(xyz), VERTEX)
    v["x"], v["y"], v["z"] = xyz.T
    v["scalar_class"], v["scalar_confidence"] = 5, 1.0
    head = header(len(v), "metres", "test", CORALSCAPES.subset([5, 12])).decode()
    if head_edit:
        head = head_edit(head)
    path.write_bytes(head.encode("utf-8") + v.tobytes())
    return path


def test_a_cloud_with_one_wild_point_is_refused_within_2_gb(tmp_path):
    xyz = np.random.default_rng(0).uniform(0, 2, (2000, 3))
    xyz[7, 0] = 1e6
    wild = _cloud(tmp_path / "wild.ply", xyz)
    r = subprocess.run([sys.executable, "-m", "reeffield.cli", "cover", str(wild)], capture_output=True, text=True)
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in r.stderr and "stray points" in r.stderr, r.stderr
    peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    assert peak_gb < 2.0, peak_gb
    assert _left(tmp_path) == {"wild.ply"}


@pytest.mark.parametrize("edit, needle", [
    (lambda h: h.replace("comment class 5 sand #", "comment class five sand #"), "class table line"),
    (lambda h: h.replace("comment class 5 sand #c2b280", "comment class 5 sand #zz"), "class table line"),
    (lambda h: h.replace("property float z\n", "property float z\nproperty float z\n"), "named twice"),
    (lambda h: h.replace("property float z\n", "property float z\nproperty\n"), "cannot read the point property"),
    (lambda h: h.replace("element vertex 50", "element vertex 5O"), "is not a whole number"),
    (lambda h: h.replace("element vertex 50", "element vertex -3"), "is not a whole number"),
])
def test_a_damaged_ply_header_is_one_line(tmp_path, edit, needle):
    bad = _cloud(tmp_path / "bad.ply", np.random.default_rng(0).uniform(0, 2, (50, 3)), edit)
    assert bad.read_bytes() != _cloud(tmp_path / "good.ply", np.random.default_rng(0).uniform(0, 2, (50, 3))).read_bytes()
    _one_error(runner.invoke(app, ["cover", str(bad), "--out", str(tmp_path / "c.csv")]), needle)
    assert not (tmp_path / "c.csv").exists()


@pytest.mark.parametrize("value", [np.inf, np.nan])
def test_a_cloud_with_undefined_positions_is_one_line(tmp_path, value):
    xyz = np.random.default_rng(0).uniform(0, 2, (50, 3))
    xyz[3, 1] = value
    bad = _cloud(tmp_path / "bad.ply", xyz)
    _one_error(runner.invoke(app, ["cover", str(bad), "--out", str(tmp_path / "c.csv")]), "infinite or undefined")


# --- the fuzzers' short run (bench.fuzz has the long one) -------------------------------------------

@pytest.mark.parametrize("name", ["fuzz_payloads", "fuzz_mp4", "fuzz_ply"])
def test_fuzzed_readers_raise_only_the_projects_errors(name):
    from bench import fuzz

    result = getattr(fuzz, name)(1500, seed=7)
    assert result["findings"] == [], result["findings"][:5]


@pytest.mark.parametrize("size", [b"\xff\xff\xff\xf0", b"\x00\x00\x00\x01"])
def test_a_telemetry_box_claiming_more_than_the_file_is_a_warning(tmp_path, size):
    """Found by bench.fuzz: a udta GPMF box whose size (32-bit, or 64-bit after size 1) claims
    exabytes made the reader ask the file for them (MemoryError)."""
    from bench.fuzz import seed_mp4
    from reeffield.telemetry import read_telemetry

    data = bytearray(seed_mp4(tmp_path).read_bytes())
    at = data.rfind(b"GPMF")
    data[at - 4:at] = size
    if size == b"\x00\x00\x00\x01":  # the 64-bit size follows the type
        data[at + 4:at + 12] = (2**62).to_bytes(8, "big")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(data))
    tel = read_telemetry([bad])
    assert tel.warnings, tel


def test_an_unwritable_output_folder_is_one_line(kit, tmp_path, monkeypatch):
    """(Tests run as root here, where chmod does not stop writes: the permission check is what is
    tested, with os.access saying no for the output folder.)"""
    import reeffield.io.atomic as atomic

    real = os.access
    monkeypatch.setattr(atomic.os, "access", lambda p, m: False if Path(p) == tmp_path else real(p, m))
    _one_error(_map(kit, kit["video"], tmp_path / "reef.ply"), f"cannot write into {tmp_path}")
    assert _left(tmp_path) == set()
