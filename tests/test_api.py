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
    assert result.paths["ply"].exists() and result.record["points"] > 0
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
