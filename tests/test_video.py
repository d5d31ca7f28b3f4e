"""The decoder thread: frames arrive in order, its errors reach the caller, and it stops when the
map stops early."""

from __future__ import annotations

import threading
from pathlib import Path
import time

import pytest

from reeffield.errors import InputError
from reeffield.video import prefetch


def test_prefetch_keeps_order_and_ends():
    assert list(prefetch(iter(range(100)), depth=3)) == list(range(100))


def test_prefetch_raises_the_producers_error_after_its_items():
    def items():
        yield 1
        yield 2
        raise InputError("video ends mid-frame", "re-copy the file")

    got = []
    with pytest.raises(InputError, match="mid-frame"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_closing_stops_the_producer_and_closes_its_source():
    produced, closed = [], threading.Event()

    def items():
        try:
            for k in range(10_000):
                produced.append(k)
                yield k
        finally:
            closed.set()

    it = prefetch(items(), depth=2)
    assert next(it) == 0
    it.close()
    assert closed.wait(5)
    n = len(produced)
    time.sleep(0.2)
    assert len(produced) == n < 10  # bounded read-ahead, and nothing after the close


# --- the two decoders ------------------------------------------------------------------------

def _h264_clip(path, frames: int = 90, seed: int = 0, W: int = 128, H: int = 96, faststart: bool = False):
    """An H.264 clip with B-frames (libx264's default), as re-exported dives are; moving content so
    that frames differ. Skips the test without Debian's ffmpeg."""
    import shutil
    import subprocess

    import numpy as np

    if shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg (Debian) is needed to write H.264 with B-frames")
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (H, 2 * W, 3), dtype=np.uint8)
    raw = b"".join(np.ascontiguousarray(base[:, k % W:k % W + W]).tobytes() for k in range(frames))
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{W}x{H}", "-r", "30",
                    "-i", "-", "-c:v", "libx264", "-bf", "3", "-g", "30", "-pix_fmt", "yuv420p",
                    *(["-movflags", "+faststart"] if faststart else []), str(path)],
                   input=raw, check=True)
    return path


def _frames(paths, step, decoder, start=None, end=None):
    from reeffield.video import Dive

    dive = Dive.open(paths, start, end)
    return [(f.index, f.t, f.rgb) for f in dive.frames(step, decoder)], dive.stats


@pytest.mark.parametrize("step,start,end", [(1, None, None), (4, None, None), (3, "0.4", "2.5"), (4, "1.2", None)])
def test_pyav_gives_the_frames_opencv_gives_bit_for_bit(tmp_path, step, start, end):
    pytest.importorskip("av")
    import numpy as np

    clips = [_h264_clip(tmp_path / "GX01.mp4", 90, 0), _h264_clip(tmp_path / "GX02.mp4", 60, 1)]
    ref, _ = _frames(clips, step, "opencv", start, end)
    got, stats = _frames(clips, step, "pyav", start, end)
    assert [f[0] for f in got] == [f[0] for f in ref] and len(ref) > 5
    assert [f[1] for f in got] == [f[1] for f in ref]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(got, ref))
    assert stats["decoder"] == "pyav" and stats["decoded"] == len(ref)


def test_pyav_leaves_unwanted_b_frames_undecoded(tmp_path):
    """Every 4th frame of a clip with B-frames: what nothing references is never decoded, so fewer
    frames come out of the decoder than a full decode gives (the saving)."""
    pytest.importorskip("av")
    clip = _h264_clip(tmp_path / "b.mp4", 120)
    got, stats = _frames([clip], 4, "pyav")
    assert len(got) == 30
    assert stats["decoded"] + stats["passed"] < 120  # the rest were skipped inside FFmpeg


def test_a_truncated_video_ends_early_with_both_decoders(tmp_path):
    pytest.importorskip("av")
    """The index sits before the media (as cameras write it), so the cut leaves a readable header and
    frames that end mid-way: the frames that are there come out, then the chapter ends."""
    clip = _h264_clip(tmp_path / "full.mp4", 90, faststart=True)
    data = clip.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    counts = {}
    for decoder in ("opencv", "pyav"):
        got, _ = _frames([cut], 2, decoder)
        counts[decoder] = len(got)
        assert 0 < len(got) < 45
    assert abs(counts["pyav"] - counts["opencv"]) <= 2


def test_an_unknown_decoder_is_one_clear_error(tmp_path):
    clip = _h264_clip(tmp_path / "c.mp4", 10)
    with pytest.raises(InputError, match="unknown decoder"):
        _frames([clip], 1, "gstreamer")


REAL = [Path(__file__).resolve().parents[2] / "shared/data" / p for p in ("reef/demo_input.mp4", "gopro/max-heromode.mp4")]


@pytest.mark.parametrize("clip", REAL, ids=lambda p: p.name)
def test_pyav_matches_opencv_on_real_camera_files(clip):
    """The real reef transect (re-encoded, with B-frames) and a GoPro MAX file (no B-frames)."""
    pytest.importorskip("av")
    if not clip.exists():
        pytest.skip(f"{clip} is not here")
    import numpy as np

    ref, _ = _frames([clip], 4, "opencv")
    got, _ = _frames([clip], 4, "pyav")
    assert [f[0] for f in got] == [f[0] for f in ref] and len(ref) > 50
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(got, ref))


def test_without_pyav_auto_falls_back_to_opencv_and_pyav_is_one_clear_error(tmp_path, monkeypatch):
    import reeffield.video as video

    clip = _h264_clip(tmp_path / "c.mp4", 20)
    monkeypatch.setattr(video, "av", None)
    got, stats = _frames([clip], 2, "auto")
    assert len(got) == 10 and stats["decoder"] == "opencv"
    with pytest.raises(InputError, match="PyAV decoder was asked for but is not installed"):
        _frames([clip], 2, "pyav")
