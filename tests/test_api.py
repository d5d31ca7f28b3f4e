"""The Python API in ``reeffield/__init__``: map a dive and recompute its cover without the CLI."""

from __future__ import annotations

import subprocess
import sys

import reeffield

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip


def test_map_video_and_cover_from_cloud(tmp_path):
    video = write_clip(tmp_path / "clip.mp4", frames=45)
    cfg = reeffield.with_overrides(reeffield.preset("balanced"), **{
        "video.camera": str(pinhole_json(tmp_path / "cam.json")), "depth.model": str(depthpose_graph(tmp_path / "dp.onnx")),
        "segment.model": str(segment_graph(tmp_path / "seg.onnx")), "depth.rate_fps": 10.0, "depth.refine": False})
    stages = []
    result = reeffield.map_video(video, tmp_path / "out" / "reef.ply", cfg, progress=lambda s, k, n: stages.append(s))
    assert result.paths["ply"].exists() and result.record.points > 0
    import json

    written = json.loads(result.paths["run"].read_text())
    assert reeffield.RunRecord.from_dict(written) == result.record  # the record returned is the one written
    assert "frames" in stages and stages[-1] == "writing"
    cover = reeffield.cover_from_cloud(result.paths["ply"], cell=0.1)
    assert abs(sum(r.percent for r in cover.rows) - 100) < 1e-6 and not cover.metric
    try:
        reeffield.map_video(video, tmp_path / "out" / "reef.ply", cfg)
    except reeffield.ReeffieldError as e:
        assert "already exists" in str(e)
    else:
        raise AssertionError("an existing map was overwritten without force")


def test_importing_the_package_stays_light():
    code = "import sys, reeffield; print('numba' in sys.modules, 'onnxruntime' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False"], out


def test_same_map_digests_leave_out_only_the_wall_clock(tmp_path):
    import json

    from bench.same_map import digests

    record = {"points": 5, "timings_s": {"fusion": 1.0}, "wall_s": 2.0, "realtime_factor": 3.0, "memory_mb": {}}
    (tmp_path / "reef.run.json").write_text(json.dumps(record))
    (tmp_path / "reef.report.html").write_text("<tr><th>wall time</th><td>2.0 s</td></tr><p>cover</p>")
    a = digests(tmp_path)
    (tmp_path / "reef.run.json").write_text(json.dumps({**record, "wall_s": 9.0, "timings_s": {"fusion": 7.0}}))
    (tmp_path / "reef.report.html").write_text("<tr><th>wall time</th><td>9.1 s</td></tr><p>cover</p>")
    assert digests(tmp_path) == a
    (tmp_path / "reef.run.json").write_text(json.dumps({**record, "points": 6}))
    assert digests(tmp_path)["reef.run.json"] != a["reef.run.json"]
