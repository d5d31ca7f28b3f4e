"""The shipped models end to end on a synthetic dive they never saw: every frame gets a pose, the
cloud lies on the true seabed, the trajectory follows the truth."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from reeffield.cli import app
from reeffield.models import read_manifest

runner = CliRunner()
CODEC = "h264"  # PyAV's own libx264: no system ffmpeg needed
pytestmark = pytest.mark.skipif(not {"depthpose", "segment"} <= set(read_manifest()["models"]),
                                reason="the default models are not installed")


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    d = tmp_path_factory.mktemp("shipped")
    r = runner.invoke(app, ["synth", "--out", str(d / "dive"), "--seed", "4242", "--size", "640x360",
                            "--duration", "6", "--gt-every", "15", "--codec", CODEC])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["map", str(d / "dive/dive.mp4"), "--out", str(d / "reef.ply")])
    assert r.exit_code == 0, r.output
    return d


def test_every_frame_contributes(mapped):
    run = json.loads((mapped / "reef.run.json").read_text())
    f = run["frames"]
    assert f["with_pose"] == f["expected"] == 45  # 6 s at 7.5 fps
    assert f["fused"] >= f["expected"] // 2 - 1  # every second depth frame is fused
    assert run["levelling"]["source"].startswith("gravity")  # the dive carries GRAV
    assert not [w for w in run["warnings"] if "frames got a pose" in w]


def test_every_point_has_a_class_the_header_names(mapped):
    """A TSDF crossing that no frame saw near its surface has no colour or class: it is not a point
    (it used to be written as black class 0, named nowhere; issue 38)."""
    import numpy as np

    from reeffield.io.ply import read_ply

    v, info = read_ply(mapped / "reef.ply")
    named = {c["id"] for c in info["classes"]}
    assert len(v) and set(np.unique(v["scalar_class"]).tolist()) <= named and 0 not in named
    assert v["scalar_confidence"].min() > 0


def test_cloud_on_the_true_seabed(mapped):
    r = runner.invoke(app, ["eval", "--gt", str(mapped / "dive"), "--map", str(mapped / "reef.ply"), "--json",
                            str(mapped / "eval.json")])
    assert r.exit_code == 0, r.output
    ev = json.loads((mapped / "eval.json").read_text())["map"]
    # median distance to the true surface after Sim(3) alignment of the trajectory: the bound leaves
    # room for the shipped model's depth being a few percent out of scale with its refined poses; a
    # wrong frame, axis or scale in the pipeline puts the cloud metres away
    assert ev["cloud"]["median_m"] < 0.40
    assert ev["trajectory"]["ate_percent"] < 3.0  # the accuracy goal is 2% of the path on test dives
    # the cloud's registration weighted the views at the dive's median true depth (default dive:
    # 2.5 m up, 30 degrees down)
    assert 2.0 < ev["alignment"]["viewing_distance_m"] < 8.0


def test_eval_without_true_depth_maps_says_so(mapped, tmp_path):
    dive = tmp_path / "dive"
    shutil.copytree(mapped / "dive", dive)
    shutil.rmtree(dive / "gt" / "depth")
    r = runner.invoke(app, ["eval", "--gt", str(dive), "--map", str(mapped / "reef.ply")])
    assert r.exit_code == 1, r.output
    errs = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1 and "no ground-truth depth maps" in errs[0] and "Traceback" not in r.output, r.output


REEF = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "data" / "reef" / "demo_input.mp4"


@pytest.mark.skipif(not REEF.exists(), reason="../shared/data/reef is not here")
def test_real_reef_clip_maps_end_to_end(tmp_path):
    """The real Red Sea transect (HERO10 Linear, re-encoded, no telemetry): every frame gets a pose,
    the cloud is levelled by its dominant plane, a cover table and report are written. (This checks the
    runtime on real video, not accuracy: that is bench.real_points.)"""
    r = runner.invoke(app, ["map", str(REEF), "--out", str(tmp_path / "reef.ply")])
    assert r.exit_code == 0, r.output
    run = json.loads((tmp_path / "reef.run.json").read_text())
    assert run["frames"]["with_pose"] == run["frames"]["expected"] == 75
    assert run["levelling"]["source"] == "dominant plane of the cloud"
    assert any("no GoPro telemetry" in w for w in run["warnings"])
    assert run["points"] > 10_000
    assert (tmp_path / "reef.cover.csv").read_text().startswith("id,name,group,cells,area_units2,percent")


def test_eval_votes_cover_with_the_maps_own_fraction(mapped, tmp_path):
    """`reeffield eval` re-votes the ortho grid with the fraction the map was made with (run.json)."""
    from reeffield.evaluate import evaluate_map

    for suffix in (".ply", ".trajectory.txt", ".run.json"):
        shutil.copy(mapped / f"reef{suffix}", tmp_path / f"reef{suffix}")
    run_path = tmp_path / "reef.run.json"
    run = json.loads(run_path.read_text())
    assert run["config"]["ortho"]["top_fraction"] == 1.0  # the default preset
    run["config"]["ortho"]["top_fraction"] = 0.3  # as if mapped with --preset paper
    run_path.write_text(json.dumps(run))
    cover = lambda **kw: evaluate_map(tmp_path / "reef.ply", mapped / "dive", **kw)["cover"]["estimate"]  # noqa: E731
    own = cover()
    assert own == cover(top_fraction=0.3)
    assert own != cover(top_fraction=1.0)
