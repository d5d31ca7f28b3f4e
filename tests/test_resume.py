"""A long map resumes (issue 36, item 2): killed after a checkpoint and run again with --resume, it
makes the map an uninterrupted run makes; each stateful step's state round-trips; a checkpoint of
another map is refused."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from bench.same_map import CLOCK_KEYS, comparable_outputs
from reeffield.checkpoint import Checkpoints, pack, unpack
from reeffield.cli import app
from reeffield.tsdf import TsdfVolume
from reeffield.video import Dive

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()


def test_a_checkpoint_tree_round_trips_without_pickle(tmp_path):
    tree = {"a": np.arange(5, dtype=np.int16), "b": [1, 2.5, None, "x", [np.eye(2), None]], "c": {"d": True},
            "rng": np.random.default_rng(3).bit_generator.state}
    skeleton, arrays = pack(tree)
    json.dumps(skeleton)  # the skeleton is plain JSON
    back = unpack(skeleton, arrays)
    assert back["a"].dtype == np.int16 and np.array_equal(back["a"], tree["a"])
    assert back["b"][:4] == [1, 2.5, None, "x"] and np.array_equal(back["b"][4][0], np.eye(2))
    assert back["rng"] == tree["rng"] and back["c"] == {"d": True}
    ck = Checkpoints(tmp_path / "r", key="k1")
    ck.save(tree)
    assert np.array_equal(ck.load()["a"], tree["a"])
    with pytest.raises(Exception, match="another map"):
        Checkpoints(tmp_path / "r", key="k2").load()
    with pytest.raises(TypeError):
        pack({"x": object()})


def test_a_restored_volume_integrates_as_the_original(tmp_path):
    rng = np.random.default_rng(0)
    H, W = 24, 32
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])

    def frame(k):
        T = np.eye(4)
        T[0, 3] = 0.05 * k
        depth = (2.0 + 0.1 * rng.random((H, W))).astype(np.float32)
        return (depth, rng.integers(0, 255, (H, W, 3), dtype=np.uint8), np.full((H, W), 5, np.uint8),
                np.full((H, W), 0.9, np.float32), np.full((H, W), 0.01, np.float32), K, T)

    frames = [frame(k) for k in range(30)]
    a = TsdfVolume(0.05, capacity=64)  # small: the pool grows, and finalize frees slots to hand out again
    for k, f in enumerate(frames[:15]):
        a.integrate(*f)
        if k % 5 == 4:
            a.finalize(3)
    skeleton, arrays = pack(a.state())
    b = TsdfVolume.from_state(unpack(json.loads(json.dumps(skeleton)), arrays))
    for k, f in enumerate(frames[15:], 15):
        for vol in (a, b):
            vol.integrate(*f)
            if k % 5 == 4:
                vol.finalize(3)
    pa, pb = a.extract(), b.extract()
    assert len(pa) > 100 and np.array_equal(pa.xyz, pb.xyz) and np.array_equal(pa.rgb, pb.rgb)


@pytest.mark.parametrize("decoder", ["pyav", "opencv"])
def test_frames_after_an_index_are_the_tail_of_the_whole_read(tmp_path, decoder):
    a = write_clip(tmp_path / "GX010001.MP4", frames=200, seed=1)
    b = write_clip(tmp_path / "GX020001.MP4", frames=90, seed=2)
    dive = Dive.open([a, b], start=0.2)
    whole = [(f.index, f.rgb) for f in dive.frames(3, decoder=decoder)]
    stats = dict(dive.stats)
    for cut in (whole[10][0], whole[60][0], whole[75][0]):  # before and after the seek threshold, chapter 2
        dive.stats = {"chapter_frames": stats["chapter_frames"][:1] if cut >= 200 else []}
        tail = [(f.index, f.rgb) for f in dive.frames(3, decoder=decoder, after=cut)]
        expected = [w for w in whole if w[0] > cut]
        assert [i for i, _ in tail] == [i for i, _ in expected]
        assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(tail, expected))


@pytest.fixture(scope="module")
def dive(tmp_path_factory):
    """A synthetic dive mapped by the shipped models, once without checkpoints."""
    d = tmp_path_factory.mktemp("resume")
    r = runner.invoke(app, ["synth", "--out", str(d / "dive"), "--seed", "61", "--size", "320x180", "--duration", "7",
                            "--gt-every", "30"])
    assert r.exit_code == 0, r.output
    video = d / "dive" / "dive.mp4"
    r = runner.invoke(app, ["map", str(video), "--out", str(d / "whole" / "reef.ply"), "--threads", "2"])
    assert r.exit_code == 0, r.output
    return d, video


def test_a_killed_map_resumes_to_the_uninterrupted_map(dive, tmp_path):
    d, video = dive
    out = tmp_path / "killed" / "reef.ply"
    cmd = [sys.executable, "-m", "reeffield.cli", "-v", "map", str(video), "--out", str(out), "--threads", "2",
           "--resume", "--checkpoint-every", "2"]
    state = out.parent / "reef.resume" / "state.npz"
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not state.exists() and proc.poll() is None and time.monotonic() - t0 < 300:
            time.sleep(0.05)
    finally:
        proc.kill()  # SIGKILL: nothing of the run's own clean-up runs
        proc.wait()
    assert state.exists() and not out.exists()  # killed after a checkpoint, before the end
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "resuming at 2." in r.stderr
    assert not (out.parent / "reef.resume").exists()  # a finished map leaves no checkpoint
    for folder in (d / "whole", out.parent):  # the clocks left out of the comparison are there
        assert set(CLOCK_KEYS) <= set(json.loads((folder / "reef.run.json").read_text()))
    whole, resumed = comparable_outputs(d / "whole", relocated=True), comparable_outputs(out.parent, relocated=True)
    assert sorted(whole) == sorted(resumed)
    assert [k for k in whole if whole[k] != resumed[k]] == []


def test_a_checkpoint_of_another_map_is_refused_and_force_starts_over(tmp_path):
    W, H = 32, 24
    args = ["--camera", str(pinhole_json(tmp_path / "cam.json")), "--depth-model",
            str(depthpose_graph(tmp_path / "dp.onnx", N=3, W=W, H=H)), "--segment-model",
            str(segment_graph(tmp_path / "seg.onnx", W=W, H=H)), "--threads", "1"]
    video = write_clip(tmp_path / "clip.mp4", frames=90)
    out = tmp_path / "m" / "reef.ply"
    Checkpoints(out.parent / "reef.resume", key="another map").save({"x": 1})
    r = runner.invoke(app, ["map", str(video), "--out", str(out), "--resume", *args])
    assert r.exit_code == 1 and "another map" in r.output and not out.exists()
    r = runner.invoke(app, ["map", str(video), "--out", str(out), "--resume", "--force", "--checkpoint-every", "0.5",
                            *args])
    assert r.exit_code == 0, r.output
    assert out.exists() and not (out.parent / "reef.resume").exists()
    r = runner.invoke(app, ["map", str(video), "--out", str(tmp_path / "n" / "reef.ply"), "--resume",
                            "--checkpoint-every", "0", *args])
    assert r.exit_code == 1 and "error" in r.output and "--checkpoint-every" in r.output
