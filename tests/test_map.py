"""`reeffield map` end to end on tiny graphs with known outputs (no torch, no network)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from plyfile import PlyData
from typer.testing import CliRunner

from reeffield.cli import app
from reeffield.io.ply import ply_chunks, ply_points, read_ply
from reeffield.io.trajectory import read_tum

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()
D = 2.0  # depth of the plane
STEP = 0.1  # sideways step of the camera per depth frame


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("map")
    W, H = 32, 24
    lm = np.zeros((H, W), np.int64)
    lm[:, :4] = 1  # the leftmost columns are "fish": masked out of the cloud
    return {
        "dir": d,
        "video": write_clip(d / "clip.mp4", frames=60),  # 2 s at 30 fps
        "camera": pinhole_json(d / "cam.json"),
        "dp": depthpose_graph(d / "dp.onnx", N=3, W=W, H=H, depth=D, step=(STEP, 0.0, 0.0), uncertainty=False),
        "dp_unc": depthpose_graph(d / "dp_unc.onnx", N=3, W=W, H=H, depth=D, step=(STEP, 0.0, 0.0)),
        "seg": segment_graph(d / "seg.onnx", W=W, H=H, class_ids=(5, 9), label_map=lm),
    }


def _map(s, out, *extra):
    return runner.invoke(app, ["map", str(s["video"]), "--out", str(out), "--camera", str(s["camera"]),
                               "--depth-model", str(s["dp"]), "--segment-model", str(s["seg"]), "--rate", "10", "--no-refine",
                               # the test graph's fish are its 4 leftmost columns, wherever the image
                               # is: averaging with the mirror would put half a fish on the right too
                               "--no-flip", *extra])


def test_plane_and_straight_line(setup):
    out = setup["dir"] / "reef.ply"
    r = _map(setup, out)
    assert r.exit_code == 0, r.output
    # trajectory: 20 frames at 10 fps, each a STEP further along the camera's x axis
    times, poses = read_tum(out.with_suffix(".trajectory.txt"))
    assert len(times) == 20
    assert np.allclose(np.diff(times), 0.1, atol=1e-6)
    assert np.allclose(poses[:, :3, 3], np.stack([STEP * np.arange(20), 0 * times, 0 * times], 1), atol=1e-5)
    # levelled by the cloud's plane (no telemetry): the cameras look straight down, +z up
    assert np.allclose(poses[:, :3, :3], poses[0, :3, :3], atol=1e-6)
    assert np.allclose(poses[0, :3, 2], [0, 0, -1], atol=1e-6)
    # the cloud is the plane D below the cameras, spanning what they saw (less masked columns)
    v, info = read_ply(out)
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    assert len(xyz) > 500
    assert np.abs(xyz[:, 2] + D).max() < 0.01
    assert set(np.unique(v["scalar_class"])) == {5}  # sand only: fish masked out
    run = json.loads(out.with_suffix(".run.json").read_text())
    fx = run["model_camera"]["fx"]
    cx = run["model_camera"]["cx"]
    # every 2nd depth frame is fused (x = 0, 0.2, ..., 1.8) and a surface needs two observations, so
    # the cloud starts where the 2nd fused view's first kept column (4 fish columns masked) looks,
    # and ends where the last-but-one fused view's last column looks
    x_left_masked = 2 * STEP + (4 - 0.5 - cx) / fx * D
    x_right = 16 * STEP + (32 - 0.5 - cx) / fx * D
    voxel = run["voxel"]
    assert xyz[:, 0].min() > x_left_masked - 2 * voxel and xyz[:, 0].min() < x_left_masked + 3 * voxel
    assert xyz[:, 0].max() < x_right + 2 * voxel and xyz[:, 0].max() > x_right - 4 * voxel
    assert run["frames"]["with_pose"] == 20 and run["frames"]["fused"] == 10
    # the segmentation worker's own seconds, beside the main thread's wait for it
    assert run["worker_s"]["segmentation"] > 0 and run["timings_s"]["segmentation"] >= 0
    assert run["video"]["decoder"] in ("pyav", "opencv") and run["video"]["frames_mapped"] == 20
    assert run["config"]["segment"]["flip"] is False
    assert info["units"] == "model units"
    assert run["levelling"]["source"] == "dominant plane of the cloud"
    # the ortho map and cover: all sand
    assert run["cover"][0]["name"] == "sand" and abs(run["cover"][0]["percent"] - 100) < 1e-6
    # ... and on the terminal, as a table of the mapped area's cover with its group roll-up
    assert "cover of the mapped area" in r.output and re.search(r"sand\s+.\s*abiotic\s+.\s*100\.0", r.output)
    assert "by group: abiotic 100.0%" in r.output
    for key in ("cover.csv", "ortho.png", "report.html"):
        assert out.with_suffix("." + key).exists()


def test_the_depth_sweep_runs_on_the_fused_frames_and_can_be_turned_off(setup):
    """Each fused frame's depth is swept against its neighbours (its own stage in run.json); the
    test graph's depth is exact, so the plane stays where it is; --sweep 0 skips the stage."""
    times = {}
    for sweep in ("0.2", "0"):
        out = setup["dir"] / f"sweep{sweep}.ply"
        r = _map(setup, out, "--sweep", sweep)
        assert r.exit_code == 0, r.output
        run = json.loads(out.with_suffix(".run.json").read_text())
        assert run["config"]["depth"]["sweep_baseline_s"] == float(sweep)
        times[sweep] = run["timings_s"]["depth_sweep"]
        v, _ = read_ply(out)
        assert np.abs(v["z"] + D).max() < 0.01
    assert times["0.2"] > 0 and times["0"] == 0
    # a negative baseline is one clear error line, and nothing is written
    out = setup["dir"] / "sweep_bad.ply"
    r = _map(setup, out, "--sweep", "-1")
    assert r.exit_code != 0 and "--sweep -1 is not a time" in r.output
    assert not out.exists()


def test_most_uncertain_pixels_are_not_fused(setup):
    """The graph's uncertainty grows with the column: the right 35% of every frame stay out."""
    out = setup["dir"] / "unc.ply"
    r = runner.invoke(app, ["map", str(setup["video"]), "--out", str(out), "--camera", str(setup["camera"]),
                            "--depth-model", str(setup["dp_unc"]), "--segment-model", str(setup["seg"]),
                            "--rate", "10", "--no-refine", "--no-flip"])
    assert r.exit_code == 0, r.output
    v, _ = read_ply(out)
    run = json.loads(out.with_suffix(".run.json").read_text())
    assert run["config"]["segment"]["flip"] is False
    fx, cx = run["model_camera"]["fx"], run["model_camera"]["cx"]
    last_kept = 18 * STEP + (0.65 * 32 - 0.5 - cx) / fx * D
    assert v["x"].max() < last_kept + 2 * run["voxel"]
    assert np.abs(v["z"] + D).max() < 0.01


def test_ply_reads_in_plyfile(setup):
    out = setup["dir"] / "reef2.ply"
    assert _map(setup, out).exit_code == 0
    ply = PlyData.read(str(out))
    names = [p.name for p in ply["vertex"].properties]
    assert names == ["x", "y", "z", "red", "green", "blue", "scalar_class", "scalar_confidence"]
    assert any("class 5 sand" in c for c in ply.comments)
    assert any(c.startswith("units") for c in ply.comments)
    conf = np.asarray(ply["vertex"]["scalar_confidence"])
    assert np.all((conf > 0.5) & (conf <= 1.0))


def test_ply_streams_in_chunks(setup):
    out = setup["dir"] / "reef2.ply"
    if not out.exists():
        assert _map(setup, out).exit_code == 0
    whole, _ = read_ply(out)
    assert len(whole) > 100
    parts = list(ply_chunks(out, chunk=37))
    assert max(len(p) for p in parts) == 37
    assert np.array_equal(np.concatenate(parts), whole)
    xyz = np.concatenate([c[0] for c in ply_points(out, lambda p: p * 2.0, chunk=50)()])
    assert np.allclose(xyz, 2.0 * np.stack([whole["x"], whole["y"], whole["z"]], 1))


def test_ply_reads_in_open3d_when_installed(setup):
    o3d = pytest.importorskip("open3d")
    out = setup["dir"] / "reef3.ply"
    assert _map(setup, out).exit_code == 0
    pcd = o3d.t.io.read_point_cloud(str(out))
    assert pcd.point.positions.shape[0] == len(read_ply(out)[0])


def test_refuses_to_overwrite(setup):
    out = setup["dir"] / "again.ply"
    assert _map(setup, out).exit_code == 0
    before = out.read_bytes()
    r = _map(setup, out)
    assert r.exit_code == 1 and "already exists" in r.output and "--force" in r.output
    assert out.read_bytes() == before
    assert _map(setup, out, "--force").exit_code == 0


def test_no_partial_outputs_after_a_failure(setup, tmp_path):
    bad = depthpose_graph(tmp_path / "bad.onnx", frames_dtype=__import__("onnx").TensorProto.FLOAT)
    out = tmp_path / "reef.ply"
    r = runner.invoke(app, ["map", str(setup["video"]), "--out", str(out), "--camera", str(setup["camera"]),
                            "--depth-model", str(bad), "--segment-model", str(setup["seg"])])
    assert r.exit_code == 1 and "contract" in r.output
    assert list(tmp_path.iterdir()) == [bad]


@pytest.mark.parametrize("pitch, oblique", [(-12.0, True), (-35.0, False)])
def test_oblique_dives_are_warned_about_and_tiles_follow_the_zoom(setup, tmp_path, pitch, oblique):
    """A dive filmed less than 20 degrees down (levelled by its GRAV) gets the oblique-view warning;
    run.json records the camera's median elevation; --seg-zoom 3 cuts each keyframe into 3 x 3 tiles."""

    from reeffield.synth import DiveSpec, write_dive
    from reeffield.synth.path import PathParams

    dive = tmp_path / "dive"
    write_dive(DiveSpec(seed=8, width=96, height=54, duration_s=1.0, gt_every=30, lens="pinhole",
                        codec="h264",
                        path=PathParams(pitch_deg=pitch, altitude_m=2.0, pitch_wobble_deg=0.0)), dive)
    common = ["map", str(dive / "dive.mp4"), "--camera", str(dive / "gt/intrinsics.json"), "--depth-model",
              str(setup["dp"]), "--segment-model", str(setup["seg"]), "--rate", "10", "--no-refine", "--no-flip"]
    calls = {}
    for zoom in ("1", "3"):
        out = tmp_path / f"zoom{zoom}.ply"
        r = runner.invoke(app, [*common, "--out", str(out), "--seg-zoom", zoom])
        assert r.exit_code == 0, r.output
        run = json.loads(out.with_suffix(".run.json").read_text())
        assert run["frames"]["fused"] >= 4 and run["config"]["segment"]["zoom"] == float(zoom)
        assert abs(run["levelling"]["view_elevation_deg"] - pitch) < 3.0
        assert any("below the horizon" in w for w in run["warnings"]) == oblique
        assert ("below the horizon" in r.output) == oblique
        calls[zoom] = run["frames"]["segmentation_calls"]
    # 3 x 3 tiles at zoom 3 (the test graph's tiles do not overlap) go to the network in batches of
    # 4: 3 calls a keyframe instead of 1
    assert calls["3"] == 3 * calls["1"]


def test_the_two_networks_share_the_cpu_threads(monkeypatch):
    """Depth-pose and segmentation run at the same time, so each session gets half the threads."""
    from reeffield.pipeline import network_threads

    assert [network_threads(n) for n in (1, 2, 3, 8)] == [1, 1, 1, 4]
    monkeypatch.setattr("os.cpu_count", lambda: 6)
    assert network_threads(None) == 3
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert network_threads(None) == 1
