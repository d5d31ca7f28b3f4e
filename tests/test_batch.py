"""A survey (issue 36, local engine): chapters grouped into recordings, every dive mapped into its
folder, the survey's tables; a re-run redoes nothing; a failed dive does not stop the others; a
dives table names the dives."""

from __future__ import annotations

import csv
import json
from contextlib import contextmanager
from pathlib import Path

import pytest
from typer.testing import CliRunner

from reeffield import cli
from reeffield.cli import app
from reeffield.errors import InputError
from reeffield.survey import group_recordings, read_dives_table

from .graphs import depthpose_graph, pinhole_json, segment_graph, write_clip

runner = CliRunner()


def test_gopro_chapters_group_into_recordings(tmp_path):
    names = ["GX010042.MP4", "GX020042.MP4", "GX010043.MP4", "GOPR0007.MP4", "GP010007.MP4", "reef_a.mp4"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    dives = {d.name: [f.name for f in d.files] for d in group_recordings(sorted(tmp_path.iterdir()))}
    assert dives == {"GX0042": ["GX010042.MP4", "GX020042.MP4"], "GX0043": ["GX010043.MP4"],
                     "GOPR0007": ["GOPR0007.MP4", "GP010007.MP4"], "reef_a": ["reef_a.mp4"]}


def _timed_clip(path: Path, created: str, frames: int = 30, fps: int = 30) -> Path:
    """A clip whose container says when it was made (as a camera's clock writes it)."""
    import av
    import numpy as np

    with av.open(str(path), "w") as c:
        c.metadata["creation_time"] = created
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for k in range(frames):
            img = np.full((48, 64, 3), 8 * k, np.uint8)
            for packet in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)
    return path


def test_files_named_otherwise_are_chained_by_their_creation_times(tmp_path):
    # one recording split in two (the second starts as the first's 1 s ends), another 10 min later,
    # one without a creation time
    a = _timed_clip(tmp_path / "dive_a.mp4", "2026-11-02T09:00:00.000000Z")
    b = _timed_clip(tmp_path / "dive_a_part2.mp4", "2026-11-02T09:00:01.000000Z")
    c = _timed_clip(tmp_path / "later.mp4", "2026-11-02T09:10:00.000000Z")
    d = write_clip(tmp_path / "untimed.mp4", frames=10)
    dives = {s.name: [f.name for f in s.files] for s in group_recordings([c, b, d, a])}
    assert dives == {"dive_a": ["dive_a.mp4", "dive_a_part2.mp4"], "later": ["later.mp4"], "untimed": ["untimed.mp4"]}


def test_a_creation_time_is_read_once_for_dates_and_chains():
    """The container's creation_time tag: zone kept (UTC where none is named); an unset clock (the
    MP4 or Unix epoch), nothing, or garbage gives None, so no date and no chaining rest on it."""
    from reeffield.video import creation_time

    assert creation_time("2026-11-02T09:00:00.000000Z").isoformat() == "2026-11-02T09:00:00+00:00"
    assert creation_time("2026-11-02 09:00:00").isoformat() == "2026-11-02T09:00:00+00:00"
    assert creation_time("2026-03-01T10:00:00+03:00").utcoffset().total_seconds() == 3 * 3600
    for unset in ("1904-01-01T00:00:00.000000Z", "1970-01-01T00:00:00Z", "", None, "yesterday"):
        assert creation_time(unset) is None, unset


def test_a_dives_table_is_checked(tmp_path):
    (tmp_path / "d.csv").write_text("dive,files,site,scale\nT1,a.mp4;b.mp4,North,0.9\nT2,c.mp4,South,\n")
    t1, t2 = read_dives_table(tmp_path / "d.csv")
    assert [f.name for f in t1.files] == ["a.mp4", "b.mp4"] and t1.site == "North" and t1.scale == 0.9
    assert t2.scale is None
    (tmp_path / "bad.csv").write_text("dive,files\nT1,a.mp4\nT1,b.mp4\n")
    with pytest.raises(InputError, match="repeated"):
        read_dives_table(tmp_path / "bad.csv")


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    videos = d / "videos"
    videos.mkdir()
    write_clip(videos / "GX010042.MP4", frames=30, seed=1)
    write_clip(videos / "GX020042.MP4", frames=30, seed=2)  # chapter 2 of the same recording
    write_clip(videos / "GX010043.MP4", frames=45, seed=3)
    (videos / "GX010044.MP4").write_bytes(b"not a video")  # a broken recording
    args = ["--camera", str(pinhole_json(d / "cam.json")), "--depth-model", str(depthpose_graph(d / "dp.onnx")),
            "--segment-model", str(segment_graph(d / "seg.onnx"))]
    return d, videos, args


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open()))


def test_a_batch_maps_every_dive_and_writes_the_survey_tables(kit, tmp_path):
    d, videos, args = kit
    survey = tmp_path / "survey"
    r = runner.invoke(app, ["batch", str(videos), "--out", str(survey), "--preset", "fast", *args])
    assert r.exit_code == 1, r.output  # one dive failed: the batch says so in its exit status
    status = {row["dive"]: row["status"] for row in _rows(survey / "survey.dives.csv")}
    assert status == {"GX0042": "done", "GX0043": "done", "GX0044": "failed"}
    dives = {row["dive"]: row for row in _rows(survey / "survey.dives.csv")}
    assert dives["GX0042"]["files"] == "GX010042.MP4;GX020042.MP4" and dives["GX0044"]["error"]
    assert float(dives["GX0042"]["video_s"]) == pytest.approx(2.0, abs=0.05)  # both chapters, back to back
    cover = _rows(survey / "survey.cover.csv")
    for dive in ("GX0042", "GX0043"):
        pct = [float(row["percent"]) for row in cover if row["dive"] == dive]
        assert pct and abs(sum(pct) - 100) < 0.01
        assert (survey / dive / "reef.ply").exists() and (survey / dive / "reef.report.html").exists()
    html = (survey / "survey.report.html").read_text()
    assert 'href="GX0042/reef.report.html"' in html and "failed" in html

    # a re-run redoes nothing that is done; the broken dive fails again
    before = (survey / "GX0042" / "reef.ply").stat().st_mtime_ns
    r = runner.invoke(app, ["batch", str(videos), "--out", str(survey), "--preset", "fast", *args])
    assert r.exit_code == 1
    status = {row["dive"]: row["status"] for row in _rows(survey / "survey.dives.csv")}
    assert status == {"GX0042": "skipped", "GX0043": "skipped", "GX0044": "failed"}
    assert (survey / "GX0042" / "reef.ply").stat().st_mtime_ns == before
    assert len(_rows(survey / "survey.cover.csv")) == len(cover)  # the skipped dives' cover is still there

    # other settings: the existing maps are not replaced without --force
    r = runner.invoke(app, ["batch", str(videos / "GX010043.MP4"), "--out", str(survey), "--preset", "balanced", *args])
    assert r.exit_code == 1 and "--force" in r.output


def test_a_dive_started_and_not_finished_is_mapped_again(kit, tmp_path):
    """A batch killed mid-dive leaves its marker at 'started': the next run maps that dive again
    (without --force: it is the batch's own unfinished work) and every dive ends mapped once."""
    d, videos, args = kit
    survey = tmp_path / "survey"
    r = runner.invoke(app, ["batch", str(videos / "GX010043.MP4"), "--out", str(survey), "--preset", "fast", *args])
    assert r.exit_code == 0, r.output
    marker = survey / "GX0043" / "reef.batch.json"
    m = json.loads(marker.read_text())
    marker.write_text(json.dumps({**m, "status": "started"}))  # as if killed after the map, before the marker
    r = runner.invoke(app, ["batch", str(videos / "GX010043.MP4"), "--out", str(survey), "--preset", "fast", *args])
    assert r.exit_code == 0, r.output
    assert [row["status"] for row in _rows(survey / "survey.dives.csv")] == ["done"]
    assert json.loads(marker.read_text())["status"] == "done"


def test_a_batch_killed_mid_dive_resumes_that_dive_from_its_checkpoint(kit, tmp_path, monkeypatch, caplog):
    """With --resume, a dive interrupted after a checkpoint is continued from it by the next batch,
    and the survey comes out as an uninterrupted batch's."""
    from reeffield.checkpoint import Checkpoints

    d, videos, args = kit
    video = str(videos / "GX010043.MP4")
    common = ["--preset", "fast", "--resume", "--checkpoint-every", "0.5", *args]
    r = runner.invoke(app, ["batch", video, "--out", str(tmp_path / "whole"), *common])
    assert r.exit_code == 0, r.output
    save = Checkpoints.save

    def save_then_die(self, state):
        save(self, state)
        raise KeyboardInterrupt  # Ctrl-C (or a kill) right after the first checkpoint

    monkeypatch.setattr(Checkpoints, "save", save_then_die)
    survey = tmp_path / "survey"
    r = runner.invoke(app, ["batch", video, "--out", str(survey), *common])
    assert r.exit_code != 0 and (survey / "GX0043" / "reef.resume" / "state.npz").exists()
    assert not (survey / "GX0043" / "reef.ply").exists()
    monkeypatch.setattr(Checkpoints, "save", save)
    with caplog.at_level("INFO", logger="reeffield"):
        r = runner.invoke(app, ["batch", video, "--out", str(survey), *common])
    assert r.exit_code == 0, r.output
    assert any("resuming at" in m for m in caplog.messages)
    assert not (survey / "GX0043" / "reef.resume").exists()
    assert (survey / "survey.cover.csv").read_text() == (tmp_path / "whole" / "survey.cover.csv").read_text()


def test_a_dives_table_names_and_labels_the_dives(kit, tmp_path):
    d, videos, args = kit
    table = tmp_path / "dives.csv"
    table.write_text(f"dive,files,site,date\nnorth-1,{videos / 'GX010043.MP4'},North reef,2026-03-01\n")
    survey = tmp_path / "survey"
    r = runner.invoke(app, ["batch", "--dives", str(table), "--out", str(survey), "--preset", "fast", *args])
    assert r.exit_code == 0, r.output
    rows = _rows(survey / "survey.cover.csv")
    assert rows and {row["dive"] for row in rows} == {"north-1"} and rows[0]["site"] == "North reef"
    assert rows[0]["date"] == "2026-03-01" and (survey / "north-1" / "reef.ply").exists()


def test_the_same_batch_on_a_local_ray_cluster_gives_the_same_survey(kit, tmp_path, monkeypatch):
    """Each dive a Ray task on a local cluster of two worker processes (one CPU each): the same
    dives mapped, the same survey tables as the local engine."""
    ray = pytest.importorskip("ray")
    d, videos, args = kit
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    r = runner.invoke(app, ["batch", str(videos), "--out", str(local), "--preset", "fast", "--threads", "1", *args])
    assert r.exit_code == 1, r.output
    bars, dropped = [], []

    @contextmanager
    def recorded_bars():
        def update(stage, done, total):
            bars.append((stage, done, total))
        update.drop = dropped.append
        yield update

    monkeypatch.setattr(cli, "progress_bars", recorded_bars)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r = runner.invoke(app, ["batch", str(videos), "--out", str(on_ray), "--preset", "fast", "--engine", "ray",
                                "--cpus-per-dive", "1", *args])
    finally:
        ray.shutdown()
    assert r.exit_code == 1, r.output  # the broken recording fails there too
    # each running dive's bars come back from its task (up to the map's last stage), then go
    for dive in ("GX0042", "GX0043"):
        assert (f"{dive}: writing", 1, 1) in bars, bars
        assert max(d for s, d, t in bars if s == f"{dive}: frames") > 0
        assert f"{dive}: " in dropped
    assert ("survey: dives done", 3, 3) in bars
    assert not list(on_ray.rglob(".batch-progress.json"))
    assert (on_ray / "survey.cover.csv").read_text() == (local / "survey.cover.csv").read_text()
    keep = ("dive", "files", "status", "frames_with_pose", "video_s", "units", "scale_source", "levelling")
    rows = lambda p: [{k: row[k] for k in keep} for row in _rows(p / "survey.dives.csv")]  # noqa: E731
    assert rows(on_ray) == rows(local)


@pytest.mark.parametrize("extra, needle", [(["--cpus-per-dive", "0"], "--cpus-per-dive"),
                                           (["--engine", "spark"], "unknown engine")])
def test_bad_batch_options_get_one_error_line_and_write_nothing(kit, tmp_path, extra, needle):
    d, videos, args = kit
    survey = tmp_path / "survey"
    r = runner.invoke(app, ["batch", str(videos / "GX010043.MP4"), "--out", str(survey), *extra, *args])
    assert r.exit_code == 1 and "error:" in r.output and needle in r.output, r.output
    assert not survey.exists()
