"""What stage 2 notes of the cloud as it streams (fusion.CloudSamples), the PLY writer's threshold,
and the run record's types (record.RunRecord) read back from their JSON."""

from __future__ import annotations

import json

import numpy as np

from reeffield.classes import CORALSCAPES, TRANSECT_LINE
from reeffield.fusion import CloudSamples
from reeffield.io.ply import PlyStreamWriter, read_ply
from reeffield.record import (FramesRecord, LevellingRecord, MemoryRecord, ModelRecord, OrthoRecord, RunRecord,
                              ScaleRecord, TelemetryRecord, VideoRecord)
from reeffield.tsdf import Points


def _points(rng, n, transect_share=0.0):
    label = np.where(rng.random(n) < transect_share, TRANSECT_LINE, 1).astype(np.uint8)
    return Points(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 255, (n, 3), dtype=np.uint8), label,
                  rng.random(n).astype(np.float32), rng.random(n).astype(np.float32))


def test_cloud_samples_stay_bounded_and_keep_every_transect_point():
    rng = np.random.default_rng(1)
    samples = CloudSamples(keep_classes={TRANSECT_LINE})
    transect = 0
    for _ in range(120):  # 1.2 M points
        batch = _points(rng, 10_000, transect_share=0.01)
        transect += int((batch.label == TRANSECT_LINE).sum())
        samples.add(batch)
    assert len(samples.positions) <= 400_000
    assert len(samples.class_points(TRANSECT_LINE)) == transect  # all of them, not a sample
    assert len(samples.class_points(3)) == 0  # a class not kept
    # uncertainties are uniform on [0, 1): the 20% most uncertain start near 0.8
    assert abs(samples.drop_threshold(0.2) - 0.8) < 0.01
    assert samples.drop_threshold(0.0) == np.inf and CloudSamples().drop_threshold(0.2) == np.inf


def test_the_writer_keeps_exactly_the_points_at_or_under_the_threshold(tmp_path):
    rng = np.random.default_rng(2)
    batch = _points(rng, 1000)
    writer = PlyStreamWriter(tmp_path / "reef.ply", "metres", "test", CORALSCAPES)
    writer.append(batch)
    kept = writer.close(0.5, ["a comment"], transform=(2 * np.eye(3), np.array([1.0, 0, 0])))
    v, info = read_ply(tmp_path / "reef.ply")
    keep = batch.uncertainty <= 0.5
    assert kept == len(v) == keep.sum() and info["units"] == "metres"
    np.testing.assert_allclose(v["x"], 2 * batch.xyz[keep, 0] + 1, rtol=1e-6)
    # the lowest corner of what was written (the LAZ's offsets come from it)
    np.testing.assert_allclose(writer.lower, [v["x"].min(), v["y"].min(), v["z"].min()])
    assert not list(tmp_path.glob(".reef.ply.*"))  # no temporary file left


def _record() -> RunRecord:
    return RunRecord(
        reeffield_version="0.1.0", inputs=["dive.mp4"],
        video=VideoRecord(1920, 1080, 29.97, 12.0, 0.0, None, "pyav", 60, 300), config={"preset": "balanced"},
        camera={"name": "hero10"}, model_camera={"width": 384}, units="metres", voxel=0.01, frame_step=6,
        models={"segment": ModelRecord("segment.onnx", "ab" * 32, "synthetic dives", "synthetic", "Apache-2.0")},
        levelling=LevellingRecord("GoPro gravity", 1.5, np.eye(3).tolist(), -60.0), scale=ScaleRecord(1.0, None),
        telemetry=TelemetryRecord("HERO10 Black", "H21.01", "wide", "off", "ACCL 200 Hz"),
        ortho=OrthoRecord(0.05, [10, 20], [0.0, -0.5], 150, 3), cover=[{"id": 1, "name": "sand", "percent": 100.0}],
        cover_groups={"abiotic": 100.0}, frames=FramesRecord(60, 60, 12, 55, 24), points=1234, timings_s={"fusion": 1.0},
        worker_s={"segmentation": 0.5}, wall_s=3.0, cpu_s=5.5,
        realtime_factor=4.0, warnings=["w"], machine="x86_64 Linux", memory_mb=MemoryRecord([[0.0, 300.0]], 310.0))


def test_a_run_record_reads_back_from_its_json():
    record = _record()
    text = json.dumps(record.to_dict(), indent=2)
    back = RunRecord.from_dict(json.loads(text))
    assert json.dumps(back.to_dict(), indent=2) == text
    assert back.video.frames_mapped == 60 and back.models["segment"].domain == "synthetic"
    # a field this version does not know (a newer writer's) is ignored, not an error
    assert RunRecord.from_dict({**json.loads(text), "new_field": 1}).points == 1234
