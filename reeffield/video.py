"""Video input: probing, time windows, processing rate, several chapter files as one dive.

Frames are streamed, never all in memory, and never subsampled by seeking (a seek costs
0.3–1 s). Frames leave this module as RGB uint8 ``(H, W, 3)``.

Two decoders, the same frames bit for bit (tests/test_video.py):
- PyAV (the default): FFmpeg's decoder driven packet by packet. A frame that is not wanted and that
  no other frame references (most B-frames) is not decoded at all; everything a wanted frame
  depends on still is, so what comes out is exactly what a full decode gives. At camera bitrates
  decoding is the largest single cost of a map on 2 cores, and taking every 4th frame this cuts
  it on streams with B-frames (docs/decisions.md, "Code comments' figures"). Streams without
  B-frames (the GoPro HERO5 and MAX samples in ../shared/data) decode as before: every frame is a
  reference.
- OpenCV (``REEFFIELD_DECODER=opencv``, or where PyAV is missing): unwanted frames pass with
  ``grab()``, decoded but not converted.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generator, Iterable, Iterator, TypeVar

import cv2
import numpy as np

from .errors import InputError
from .telemetry import top_level_boxes

try:
    import av
except ImportError:  # pragma: no cover - a dependency; OpenCV's decoder is the fallback
    av = None

log = logging.getLogger("reeffield")
DECODERS = ("auto", "pyav", "opencv")


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width: int
    height: int
    fps: float
    frames: int
    codec: str

    @property
    def duration_s(self) -> float:
        return self.frames / self.fps if self.fps > 0 else 0.0


def probe(path: str | Path) -> VideoInfo:
    """Size, rate, frame count and codec of a video; one clear error for anything unusable."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"video not found: {path}", "check the path")
    if path.is_dir():
        raise InputError(f"{path} is a folder, not a video", "give the video file (e.g. GX010001.MP4)")
    if path.stat().st_size == 0:
        raise InputError(f"{path} is empty (0 bytes)", "copy the video from the camera again")
    with open(path, "rb") as f:
        head = f.read(8)
    for magic, kind in _STILL_IMAGES:
        if head.startswith(magic):
            raise InputError(f"{path} is a still image ({kind}), not a video", "give the dive's video file (MP4/MOV)")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise unreadable(path)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC) or 0)
        codec = "".join(chr((fourcc >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ") or "unknown"
        ok = cap.grab()
    finally:
        cap.release()
    if not ok or width <= 0 or height <= 0:
        raise InputError(f"{path} has no decodable video frames", "is it a video? try playing it")
    if fps <= 0 or not math.isfinite(fps):
        raise InputError(f"{path} does not say its frame rate", "re-export it with a constant frame rate")
    if frames <= 0 or frames > _MAX_FRAMES:
        raise InputError(f"{path} does not say how many frames it holds", "re-export it as MP4 (e.g. with ffmpeg -c copy)")
    return VideoInfo(path, width, height, fps, frames, codec)


# first bytes of still-image files FFmpeg would open as one-frame "videos"
_STILL_IMAGES = ((b"\xff\xd8\xff", "JPEG"), (b"\x89PNG", "PNG"), (b"GIF8", "GIF"), (b"BM", "BMP"),
                 (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"))
_MAX_FRAMES = 10**9  # more than a year at 30 fps: a container's "unknown" read as a count


def unreadable(path: Path) -> InputError:
    """The error for a file no decoder opens. A recording cut off by a flat battery or a pulled card
    holds its frames (``mdat``) but not the index written when recording stops (``moov``): that one
    can be repaired, which is worth saying."""
    boxes = top_level_boxes(path)
    if b"mdat" in boxes and b"moov" not in boxes:
        return InputError(f"{path} was cut off while recording (the MP4 index, 'moov', is missing)",
                          "let the GoPro repair it (card back in the camera, switch it on) or use an MP4 "
                          "repair tool such as untrunc; or leave that file out")
    return InputError(f"{path} is not a readable video", "give an MP4/MOV file as written by the camera")


def parse_time(text: str | float | None) -> float | None:
    """'90', '90.5', '1:30', '1:02:03' -> seconds."""
    if text is None or text == "":
        return None
    if isinstance(text, (int, float)):
        return float(text)
    m = re.fullmatch(r"\s*(?:(\d+):)?(?:(\d+):)?(\d+(?:\.\d*)?)\s*", str(text))
    if not m:
        raise InputError(f"cannot read the time '{text}'", "give seconds (95) or m:ss (1:35)")
    parts = [p for p in m.groups() if p is not None]
    seconds = 0.0
    for p in parts:
        seconds = seconds * 60 + float(p)
    return seconds


def creation_time(stamp: str | None):
    """The container's ``creation_time`` tag as an aware datetime (UTC where it names no zone);
    None where it is missing, unreadable or an unset clock (1904/1970: MP4's and Unix's epochs)."""
    import datetime as dt

    try:
        when = dt.datetime.fromisoformat((stamp or "").strip().replace("Z", "+00:00"))
    except ValueError:
        return None
    if when.year in (1904, 1970):
        return None
    return when if when.tzinfo else when.replace(tzinfo=dt.timezone.utc)


def recording_date(path: str | Path) -> tuple[str, str]:
    """(YYYY-MM-DD, where it came from) of a recording: the container's creation time (a GoPro
    writes its clock there), else the file's modification time. Camera clocks are often unset or
    in local time: the date is a label for the map, not a measurement."""
    import datetime as dt

    stamp = None
    if av is not None:
        try:
            with av.open(str(path)) as c:
                stamp = c.metadata.get("creation_time")
        except (av.FFmpegError, OSError, ValueError):
            stamp = None
    when = creation_time(stamp)
    if when is not None:
        return when.date().isoformat(), "the video's creation time"
    try:
        mtime = os.stat(path).st_mtime
    except OSError:
        return "", "unknown"
    return dt.datetime.fromtimestamp(mtime).date().isoformat(), "the file's modification time"


@dataclass(frozen=True)
class Frame:
    """One decoded frame: index in the whole dive, time in seconds from the dive's start, RGB."""

    index: int
    t: float
    rgb: np.ndarray


@dataclass
class Dive:
    """One or more chapter files of the same recording, played back to back."""

    chapters: list[VideoInfo]
    start_s: float = 0.0
    end_s: float | None = None
    stats: dict = field(default_factory=dict)

    @classmethod
    def open(cls, paths, start=None, end=None) -> Dive:
        paths = [Path(p) for p in paths]
        if not paths:
            raise InputError("no video given", "reeffield map GX010001.MP4 --out reef.ply")
        chapters = [probe(p) for p in paths]
        first = chapters[0]
        for c in chapters[1:]:
            if (c.width, c.height) != (first.width, first.height) or abs(c.fps - first.fps) > 0.01:
                raise InputError(f"{c.path.name} is {c.width}x{c.height} at {c.fps:g} fps but {first.path.name} is "
                                 f"{first.width}x{first.height} at {first.fps:g} fps",
                                 "chapters of one dive must come from the same recording")
        dive = cls(chapters)
        total = dive.duration_s
        s = parse_time(start) or 0.0
        e = parse_time(end)
        if s < 0 or s >= total:
            raise InputError(f"--start {s:g} s is outside the video ({total:.1f} s long)", "choose a start inside it")
        if e is not None and (e <= s or e > total + 1e-6):
            raise InputError(f"--end {e:g} s is outside the window [{s:g}, {total:.1f}] s",
                             "choose an end after the start and inside the video")
        dive.start_s, dive.end_s = s, e
        return dive

    @property
    def fps(self) -> float:
        return self.chapters[0].fps

    @property
    def width(self) -> int:
        return self.chapters[0].width

    @property
    def height(self) -> int:
        return self.chapters[0].height

    @property
    def duration_s(self) -> float:
        return sum(c.duration_s for c in self.chapters)

    @property
    def window_s(self) -> float:
        return (self.end_s if self.end_s is not None else self.duration_s) - self.start_s

    def expected_frames(self, step: int) -> int:
        return int(math.ceil(self.window_s * self.fps / step))

    def frames(self, step: int = 1, decoder: str | None = None, after: int | None = None,
               stats: dict | None = None) -> Iterator[Frame]:
        """Every ``step``-th frame inside [start, end), across chapters; frames in between are
        passed over without being converted to RGB (or, by PyAV, decoded where nothing refers to
        them), and never reached by seeking. decoder: auto (PyAV when installed), pyav or
        opencv; None reads REEFFIELD_DECODER (default auto). after: only the frames after this
        index of the whole dive (a resumed map: one seek to where it stopped, the same frames on
        the same grid; the chapters before it count the frames an earlier read of them found,
        ``stats["chapter_frames"]``, where the dive's stats hold them). stats: where the read is
        counted (default the dive's own ``stats``, which the run record reports)."""
        decoder = decoder or os.environ.get("REEFFIELD_DECODER", "auto")
        if decoder not in DECODERS:
            raise InputError(f"unknown decoder '{decoder}'", f"use one of: {', '.join(DECODERS)}")
        use_pyav = av is not None and decoder != "opencv"
        if decoder == "pyav" and av is None:
            raise InputError("the PyAV decoder was asked for but is not installed", "pip install av")
        first = int(round(self.start_s * self.fps))
        last = int(round(self.end_s * self.fps)) if self.end_s is not None else None
        stats = self.stats if stats is None else stats
        begin = first if after is None else max(first, after + 1)  # where reading starts
        known = list(stats.get("chapter_frames", [])) if after is not None else []
        k = 0  # frame index in the whole dive
        if after is None:
            stats.update(decoded=0, passed=0, same_slot=0)
        for key in ("decoded", "passed", "same_slot"):
            stats.setdefault(key, 0)
        stats["decoder"] = "pyav" if use_pyav else "opencv"
        stats["chapter_frames"] = []  # frames each chapter was read to hold, in order
        for n, chapter in enumerate(self.chapters):
            length = known[n] if n < len(known) else chapter.frames
            if k + length <= begin:
                k += length  # the window (or the resumed part) starts in a later chapter
                stats["chapter_frames"].append(length)
                continue
            read = _chapter_pyav if use_pyav else _chapter_opencv
            # the chapter's length as read from the stream, not trusted from the container's header
            held = yield from read(chapter, k, first, last, step, self.fps, stats, begin)
            stats["chapter_frames"].append(held)
            k += held
            if last is not None and k >= last:
                return


# a chapter's wanted frames, then (as the generator's value) how many frames it was read to hold
Chapter = Generator[Frame, None, int]


def _wanted(g: int, first: int, last: int | None, step: int, begin: int | None = None) -> bool:
    """Frame g is on the step's grid from ``first``, before ``last`` and not before ``begin``."""
    return g >= max(first, begin or first) and (last is None or g < last) and (g - first) % step == 0


def _chapter_opencv(chapter: VideoInfo, k: int, first: int, last: int | None, step: int, fps: float,
                    stats: dict, begin: int | None = None) -> Chapter:
    """Wanted frames of one chapter whose first frame is frame k of the dive: index g = k + i in
    [max(first, begin), last) on the step's grid from ``first``."""
    cap = cv2.VideoCapture(str(chapter.path))
    i = 0
    begin = first if begin is None else begin
    if begin - k > 150:
        # one seek to the start of the window (skipping by seeking is what we never do)
        cap.set(cv2.CAP_PROP_POS_FRAMES, begin - k)
        i = int(cap.get(cv2.CAP_PROP_POS_FRAMES))
    try:
        while last is None or k + i < last:
            if not cap.grab():
                break
            if _wanted(k + i, first, last, step, begin):
                ok, bgr = cap.retrieve()
                if not ok:
                    break
                stats["decoded"] += 1
                yield Frame(k + i, (k + i) / fps, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            elif k + i >= begin or begin == first:  # a resumed read counts only what is new
                stats["passed"] += 1
            i += 1
    finally:
        cap.release()
    return i


# B-frames reorder at most a few frames (H.264 and HEVC allow 16): packets this far past the
# window's end cannot hold a frame inside it
_REORDER = 32


def _chapter_pyav(chapter: VideoInfo, k: int, first: int, last: int | None, step: int, fps: float,
                  stats: dict, begin: int | None = None) -> Chapter:
    """:func:`_chapter_opencv` by PyAV: frames are placed by their timestamps."""
    container = av.open(str(chapter.path))
    seen = -1  # highest frame index met in the chapter
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"  # frame threads (single-threaded decoding starves the pipeline at 1080p)
        tb = float(stream.time_base)
        t0 = stream.start_time or 0
        cc = stream.codec_context

        def index(pts):
            return int(round((pts - t0) * tb * chapter.fps))

        begin = first if begin is None else begin
        if begin - k > 150:
            # one seek, to the keyframe before the window (frames are placed by their timestamps,
            # so the seek's landing point does not shift any index)
            container.seek(int(t0 + (begin - k) / chapter.fps / tb), stream=stream, backward=True, any_frame=False)
        n_out = 0
        last_out = -1  # index of the last frame given out
        try:
            for packet in container.demux(stream):
                if packet.pts is not None:
                    i = index(packet.pts)
                    seen = max(seen, i)
                    if last is not None and k + i >= last + _REORDER:
                        break
                    # a frame nobody wants and nothing references is not decoded at all
                    cc.skip_frame = "DEFAULT" if _wanted(k + i, first, last, step, begin) else "NONREF"
                for frame in packet.decode():
                    i = index(frame.pts) if frame.pts is not None else n_out
                    n_out += 1
                    if i <= last_out:
                        # variable frame rate: a second frame in one slot of the nominal rate would
                        # repeat a time; the first one keeps it (counted, so the map can warn)
                        if k + i >= begin or begin == first:
                            stats["same_slot"] += 1
                        continue
                    last_out = i
                    seen = max(seen, i)
                    if last is not None and k + i >= last:
                        return seen + 1
                    if _wanted(k + i, first, last, step, begin):
                        stats["decoded"] += 1
                        yield Frame(k + i, (k + i) / fps, frame.to_ndarray(format="rgb24"))
                    elif k + i >= begin or begin == first:  # a resumed read counts only what is new
                        stats["passed"] += 1
        except av.FFmpegError as e:
            # a damaged or truncated file ends where it can no longer be read, as with OpenCV
            log.warning("%s: video unreadable after frame %d (%s)", chapter.path.name, k + seen, e)
    finally:
        container.close()
    return seen + 1


T = TypeVar("T")


def prefetch(items: Iterable[T], depth: int = 4) -> Iterator[T]:
    """``items`` produced by a background thread, at most ``depth`` ahead, in order.

    OpenCV's decoding, colour conversion and resizing release the GIL, so the next frames are read
    while this one is in inference (decoding 1080p is the largest single cost of a map on 2 cores).
    An exception in the producer is raised here; closing this generator stops the producer."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        it = iter(items)
        try:
            for x in it:
                if not put((True, x)):
                    return
            put((True, end))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, which raises it
            put((False, e))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=work, name="reeffield-decode", daemon=True)
    worker.start()
    try:
        while True:
            ok, x = q.get()
            if not ok:
                raise x
            if x is end:
                return
            yield x
    finally:
        stop.set()
        worker.join(timeout=5)
