"""The only module that knows the order of the stages.

    video ─► rectify + resize ─► depth/pose windows ─► depth sweep ─► (keyframes) segmentation ─► mask ─► TSDF
                                        │                                                               │
                                        └────────────── trajectory                           finalised points ─► PLY

Three threads: the decoder (video.prefetch), the segmentation of keyframes (a worker thread, fed
as frames are decoded) and this one (depth/pose, masks, fusion, outputs). Each network session gets
half the CPU threads, one each on 2 cores: on 2 cores the stages running side by side on one
thread each use less CPU than each network in turn on both (docs/decisions.md, "Speed on two
cores"). Masks are joined to their frames in order,
so the map is the one a serial run makes.

Outputs (all next to ``out``, written atomically; existing ones are refused without ``force``):
:func:`output_paths`. A resumable map keeps its checkpoints in reef.resume/ beside them
(reeffield.checkpoint); stage 2 is one loop over frames so that its whole state can be saved
between two of them.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from . import __version__
from .camera import Camera, FrameAdapter, profile
from .classes import TRANSECT_LINE, ClassTable
from .config import MapConfig
from .cover import cover, group_cover
from .checkpoint import Checkpoints, content_key
from .depthpose import DepthFrame, DepthPoseEstimator
from .errors import InputError
from .gravity import Levelling, from_gravity, from_plane, heading, view_elevation_deg
from .io.atomic import StagedOutputs, check_writable, output_folder, write_text_atomic
from .io.cover_csv import write_cover
from .io.geotiff import (NODATA, scratch_array, write_class_tiff, write_dem_tiff, write_height_tiff, write_rgb_tiff,
                         write_rgba_tiff)
from .io.laz import write_laz
from .io.ply import PlyStreamWriter, ply_points
from .io.report import ortho_panels, report_html, write_png
from .io.taglab import project_text, taglab_dictionary, taglab_project
from .io.trajectory import format_tum
from .io.viewer import cloud_sample, viewer_html, viewer_payload
from .models import create_session, resolve, session_graph
from .mosaic import (MosaicBuilder, MosaicGrid, dem_block, filled_heights, footprint_tiles, ground_sample_distance,
                     mosaic_grid, occupied_mask)
from .record import (FramesRecord, LevellingRecord, MemoryRecord, ModelRecord, OrthoRecord, RunRecord, ScaleRecord,
                     TelemetryRecord, VideoRecord)
from .mvs import DepthSweep, neighbour_offsets
from .fusion import CloudSamples, Fuser, fusion_pixels
from .ortho import enclosed_holes, ortho_grid_chunked
from .scale import MarkerDetector, MarkerObservations, scale_from_markers, scale_from_transect
from .segment import Segmentation, Segmenter, map_segmenter
from .telemetry import read_telemetry
from .timing import StageTimer
from .tsdf import TsdfVolume
from .video import Dive, prefetch, recording_date

log = logging.getLogger("reeffield")

# progress(stage, done, total) — total may be None when unknown
Progress = Callable[[str, int, "int | None"], None]


def output_paths(out: Path) -> dict[str, Path]:
    """Every artifact of a run, keyed by role (one table, as Open3D's pipeline keeps)."""
    out = Path(out)
    stem = out.with_suffix("")
    return {"ply": out, "trajectory": Path(f"{stem}.trajectory.txt"), "cover": Path(f"{stem}.cover.csv"),
            "ortho": Path(f"{stem}.ortho.png"), "report": Path(f"{stem}.report.html"),
            "markers": Path(f"{stem}.markers.json"), "run": Path(f"{stem}.run.json"),
            # where reef scientists take a map next: Potree/PDAL/QGIS (LAZ), QGIS/GDAL/TagLab (GeoTIFF)
            "laz": Path(f"{stem}.laz"), "class_tif": Path(f"{stem}.class.tif"), "dem_tif": Path(f"{stem}.dem.tif"),
            "ortho_tif": Path(f"{stem}.ortho.tif"), "mosaic_tif": Path(f"{stem}.mosaic.tif"),
            "mosaic_dem_tif": Path(f"{stem}.mosaic-dem.tif"), "taglab": Path(f"{stem}.taglab.json"),
            "taglab_dictionary": Path(f"{stem}.taglab-dictionary.json")}


def load_camera(spec: str, width: int, height: int, warnings_: list[str] | None = None) -> Camera:
    """The camera of the video: a profile or JSON, scaled to the video size. A different aspect
    ratio is taken as a resize of the camera's frame (non-square pixels), with a warning: a cropped
    video mode needs its own --camera."""
    cam = Camera.from_json(spec) if spec.endswith(".json") else profile(spec)
    if (cam.width, cam.height) != (width, height):
        if abs(cam.width / cam.height - width / height) > 0.02 and warnings_ is not None:
            warnings_.append(f"the video is {width}x{height} but camera '{spec}' is {cam.width}x{cam.height}: "
                             "assuming a resize of the whole frame; give --camera FILE.json for a cropped mode")
        cam = cam.scaled(width, height)
    return cam


@dataclass
class RunResult:
    """A finished map: ``paths`` (role -> file, :func:`output_paths`) and its ``record`` (what
    ``reef.run.json`` holds)."""

    paths: dict
    record: RunRecord


def resume_folder(out: Path) -> Path:
    """Where ``reeffield map --resume`` keeps the checkpoints of the map into ``out`` (reef.resume/)."""
    return Path(f"{Path(out).with_suffix('')}.resume")


def model_digests(cfg: MapConfig) -> list[str]:
    """The sha256 of the map's depth-pose and segmentation models (what a map key names them by)."""
    return [resolve(cfg.depth.model, "depthpose").sha256, resolve(cfg.segment.model, "segment").sha256]


def map_key(cfg: MapConfig, videos: list[Path], models: list[str] | None = None) -> str:
    """The key a map is known by (reeffield.checkpoint.content_key): its videos' content, its models'
    sha256 (``models``: :func:`model_digests`, computed when not given), its settings; threads and
    device change how fast, not what, and view_points only how much of the cloud the report shows."""
    models = model_digests(cfg) if models is None else models
    settings = {k: v for k, v in cfg.to_dict().items() if k not in ("threads", "device", "view_points")}
    return content_key([Path(v) for v in videos], models, settings)


def run(cfg: MapConfig, videos: list[Path], out: Path, force: bool = False,
        progress: Progress | None = None, checkpoint_every_s: float | None = None) -> RunResult:
    """Map ``videos`` into the outputs next to ``out`` (:func:`output_paths`). Every output is
    staged and renamed into place together at the end: a run that fails or is stopped before that
    leaves the earlier results as they were, and a second run into the same ``out`` is refused
    while this one holds it. A missing output folder is created (and removed again on failure).

    ``checkpoint_every_s``: a resumable map — its state is saved every that many seconds of video
    in :func:`resume_folder`, a checkpoint left there by an earlier run of the same map (inputs,
    models, settings) is continued from, and the map is the one an uninterrupted run makes. A
    checkpoint of another map is refused unless ``force`` (which starts over)."""
    progress = progress or (lambda *a: None)
    paths = output_paths(out)
    with output_folder(paths["ply"].parent), StagedOutputs(paths, force) as staged:
        for p in paths.values():
            check_writable(p, force)
        resume = None
        if checkpoint_every_s is not None:
            if not checkpoint_every_s > 0:
                raise InputError(f"a checkpoint every {checkpoint_every_s:g} s of video is not a period",
                                 "give a positive interval")
            checkpoints = Checkpoints(resume_folder(out), map_key(cfg, videos))
            if force and checkpoints.exists() and checkpoints.saved_key() != checkpoints.key:
                checkpoints.remove()  # --force: a checkpoint of another map is started over
            resume = Resume(checkpoints, float(checkpoint_every_s), checkpoints.load())
            checkpoints.folder.mkdir(exist_ok=True)
        elif resume_folder(out).is_dir():
            log.warning("%s holds a checkpoint of an interrupted map; this run starts over (pass --resume to "
                        "continue it)", resume_folder(out))
        record = _map(cfg, videos, staged, progress, resume)
        # the last safe point: a signal that arrived after the last frame stops the run here,
        # before anything is renamed into place
        progress("writing", 1, 1)
        staged.commit()
    if resume is not None:
        resume.checkpoints.remove()
    return RunResult(paths, record)


def _map(cfg: MapConfig, videos: list[Path], paths: StagedOutputs, progress: Progress,
         resume: Resume | None = None) -> RunRecord:
    """The map itself, stage by stage, writing each output to its staged path ``paths[role]``;
    returns the run record. The stages, in order (each a function a harness can call):

    1. :func:`open_inputs` — the video, camera, models and their sessions, telemetry;
    2. :func:`track_and_fuse` — every frame through depth-pose; keyframes segmented, masked and
       fused; finished blocks streamed to the cloud on disk (with ``resume``, checkpointed);
    3. :func:`place` — levelled along gravity (or the dominant plane), scaled; the cloud and
       trajectory written in that frame;
    4. :func:`ortho_and_cover` — the ortho grid from the written cloud, cover, the ortho picture;
    5. :func:`write_record` — markers, the run record and the report.
    """
    inputs = open_inputs(cfg, videos)
    tracked = track_and_fuse(cfg, inputs, paths["ply"], progress, resume)
    try:
        placed = place(cfg, inputs, tracked, paths["trajectory"], paths["laz"])
    except BaseException:
        tracked.writer.abort()
        raise
    ortho = ortho_and_cover(cfg, inputs, tracked, placed, paths)
    mosaic = make_mosaic(cfg, inputs, tracked, placed, ortho, paths, progress) if cfg.ortho.mosaic else None
    return write_record(cfg, inputs, tracked, placed, ortho, paths, mosaic)


@dataclass
class Inputs:
    """What stage 1 opens: the dive, its camera and the networks' views of it, the models and
    their sessions, the telemetry, and the warnings gathered so far (the later stages add theirs)."""

    dive: Dive
    camera: Camera
    dp_info: object  # ModelInfo of the depth-pose network
    seg_info: object  # ModelInfo of the segmentation network
    depth_adapter: FrameAdapter  # video frames -> the depth-pose network's pinhole images
    seg_adapter: FrameAdapter  # video frames -> the segmenter's canvas
    segmenter: Segmenter
    estimator: DepthPoseEstimator
    telemetry: object
    markers: MarkerDetector | None
    step: int  # every step-th video frame goes to depth-pose
    n_expected: int
    timer: StageTimer
    warnings: list[str]

    @property
    def K(self) -> np.ndarray:
        return self.depth_adapter.camera.K

    @property
    def classes(self) -> ClassTable:
        return self.seg_info.classes


def open_inputs(cfg: MapConfig, videos: list[Path]) -> Inputs:
    """Stage 1: open the video (its window), camera, models and sessions; refuse what cannot map."""
    return inputs_for(cfg, Dive.open(videos, cfg.video.start, cfg.video.end))


def inputs_for(cfg: MapConfig, dive: Dive) -> Inputs:
    """Stage 1 for a dive already opened (a harness's): camera, models, sessions, telemetry."""
    warnings_: list[str] = []
    camera = load_camera(cfg.video.camera, dive.width, dive.height, warnings_)
    dp_info = resolve(cfg.depth.model, "depthpose")
    seg_info = resolve(cfg.segment.model, "segment")
    session_threads = network_threads(cfg.threads)
    dp_sess = create_session(dp_info, cfg.device, session_threads)
    seg_sess = create_session(seg_info, cfg.device, session_threads, int8=cfg.segment.int8)
    depth_adapter = FrameAdapter(camera, dp_info.input_size)
    segmenter, seg_adapter = map_segmenter(seg_info, seg_sess, camera, cfg.segment)
    estimator = DepthPoseEstimator(dp_info, dp_sess, cfg.depth.stride, K=depth_adapter.camera.K,
                                   refine=cfg.depth.refine)
    step = max(1, int(round(dive.fps / cfg.depth.rate_fps)))
    n_expected = dive.expected_frames(step)
    if n_expected < dp_info.window:
        raise InputError(f"the video is too short to map: {n_expected} frame(s) of its {dive.window_s:.2f} s reach the "
                         f"depth-pose network at {cfg.depth.rate_fps:g} fps, and it needs {dp_info.window}",
                         "give a longer video or --start/--end window, or a higher --rate")
    log.info("video: %d chapter(s), %dx%d at %.3f fps, window %.1f s; every %d-th frame to depth/pose",
             len(dive.chapters), dive.width, dive.height, dive.fps, dive.window_s, step)
    log.info("models: %s (%s, window %d), %s (%d classes); camera %s -> %s", dp_info.path.name, dp_info.depth_units,
             dp_info.window, seg_info.path.name, len(seg_info.classes), camera.name or cfg.video.camera,
             f"{depth_adapter.camera.width}x{depth_adapter.camera.height} pinhole")
    telemetry = read_telemetry([c.path for c in dive.chapters], [c.duration_s for c in dive.chapters])
    warnings_ += telemetry.warnings
    warnings_ += domain_warnings(seg_info, telemetry)
    log.info("telemetry: %s", telemetry.summary())
    markers = MarkerDetector(camera, depth_adapter.camera) if cfg.scale.marker_size_m else None
    return Inputs(dive, camera, dp_info, seg_info, depth_adapter, seg_adapter, segmenter, estimator, telemetry,
                  markers, step, n_expected, StageTimer(), warnings_)


@dataclass
class Tracked:
    """What stage 2 leaves: the camera path, the cloud writer (open: stage 3 closes it in the
    levelled frame) and what was noted of the cloud as it streamed past, the TSDF, the fused
    frames' median depths, marker sightings, and the memory timeline."""

    trajectory: list[tuple[float, np.ndarray]]  # (video seconds, T_world_cam) per frame with a pose
    writer: PlyStreamWriter
    samples: CloudSamples
    volume: TsdfVolume
    fused: int
    depths_seen: list[float]
    observations: MarkerObservations
    skipped_empty: int
    memory: list[tuple[float, float]]  # (video seconds, resident MiB) every 10 s of video


@dataclass
class StreamPosition:
    """How far stage 2 has read the dive: frames taken (``n``), the index of the last one (-1: none),
    its video seconds, and when the next memory sample is due (video seconds from the start)."""

    n: int = 0
    last_index: int = -1
    t: float = 0.0
    next_memory_sample: float = 0.0
    stats: dict | None = None  # the decoder's counts as the last frame taken left the decoder


def _frames(cfg: MapConfig, inp: Inputs, seg_worker: ThreadPoolExecutor, progress: Progress,
            memory: list[tuple[float, float]], pos: StreamPosition):
    """(index, seconds, network image, keyframe payload) of the dive's depth-pose frames after
    ``pos`` (advanced as they are taken), decoded ahead in a thread (prefetch); a keyframe's
    payload is (its segmentation as a Future of ``seg_worker``, the full frame for the marker
    detector or None)."""
    dive, timer = inp.dive, inp.timer

    def decoded():
        after = pos.last_index if pos.n else None
        for n, f in enumerate(dive.frames(inp.step, after=after), start=pos.n):
            payload = None
            if n % cfg.segment.every == 0:
                mask = seg_worker.submit(inp.segmenter, inp.seg_adapter(f.rgb), inp.dp_info.input_size)
                payload = (mask, f.rgb if inp.markers is not None else None)
            # the decoder's counts as this frame leaves it (it reads ahead of the map)
            counts = dict(dive.stats, chapter_frames=list(dive.stats["chapter_frames"]))
            yield f, inp.depth_adapter(f.rgb), payload, counts

    it = prefetch(decoded())
    try:
        while True:
            with timer("decode"):  # what the pipeline waits for the decoder thread
                item = next(it, None)
            if item is None:
                return
            f, rgb, payload, pos.stats = item
            pos.n += 1
            pos.last_index, pos.t = f.index, f.t
            progress("frames", pos.n, inp.n_expected)
            if f.t - dive.start_s >= pos.next_memory_sample:
                memory.append((round(f.t - dive.start_s, 2), _rss_mb()))
                pos.next_memory_sample += 10.0
            yield f.index, f.t, rgb, payload
    finally:
        it.close()  # stops the decoder thread when the map ends early (error, Ctrl-C)


@dataclass
class Resume:
    """A resumable map (``reeffield map --resume``): its checkpoints, how often one is written
    (seconds of video) and the state an earlier run left (None: start from the beginning)."""

    checkpoints: Checkpoints
    every_s: float
    state: dict | None = None
    saved: int = 0  # checkpoints this run wrote


class _Stage2:
    """Stage 2's state between two frames, and what it does with each frame the depth stage gives."""

    def __init__(self, cfg: MapConfig, inp: Inputs, writer: PlyStreamWriter):
        self.cfg, self.inp, self.writer = cfg, inp, writer
        self.pos = StreamPosition()
        self.memory: list[tuple[float, float]] = []
        self.observations = MarkerObservations()
        self.depths_seen: list[float] = []
        # only (time, pose) per frame: the images and depth maps are released as soon as they are
        # fused, so memory does not grow with the length of the dive
        self.trajectory: list[tuple[float, np.ndarray]] = []
        self.skipped_empty = 0
        self.samples = CloudSamples(keep_classes={TRANSECT_LINE})
        self.fuser = Fuser(cfg.fusion, self._sink, inp.timer)
        self.in_cloud = inp.classes.lut("in_point_cloud")
        self.sweep = depth_sweeper(inp.K, cfg, lambda df: df.payload is not None, inp.timer)

    def _sink(self, points) -> None:
        self.samples.add(points)
        self.writer.append(points)

    def depth_frames(self, index, t, rgb, payload) -> list:
        """The frames the depth-pose window (and the sweep after it) completes with this one."""
        with self.inp.timer("depth_pose"):
            done = self.inp.estimator.push(index, t, rgb, payload)
        return done if self.sweep is None else [d for df in done for d in self.sweep.push(df)]

    def last_frames(self) -> list:
        with self.inp.timer("depth_pose"):
            done = self.inp.estimator.finish()
        if self.sweep is None:
            return done
        return [d for df in done for d in self.sweep.push(df)] + self.sweep.finish()

    def fuse(self, df) -> None:
        """One frame out of the depth stage: its pose kept; a keyframe's pixels fused."""
        inp, timer = self.inp, self.inp.timer
        self.trajectory.append((df.t, df.T_world_cam))
        if df.payload is None:
            return
        mask, full = df.payload
        with timer("segmentation"):  # what this thread waits for the worker
            seg = mask.result()
        if inp.markers is not None:
            with timer("scale"):
                inp.markers(full, df.depth, df.T_world_cam, self.observations)
        valid, weight = fusion_pixels(df, seg.labels, self.in_cloud, self.cfg, inp.K)
        if not valid.any():
            self.skipped_empty += 1
            return
        self.fuser.add(df.depth, df.rgb, seg.labels, seg.prob, df.uncertainty, inp.K, df.T_world_cam, valid, weight)
        self.depths_seen.append(float(np.median(df.depth[valid])))

    def state(self) -> dict:
        """Everything above as a checkpoint tree (reeffield.checkpoint), the cloud's points made
        durable first; the keyframes still in the windows wait for their segmentation."""
        inp, pos = self.inp, self.pos
        keyframes = (pos.n + self.cfg.segment.every - 1) // self.cfg.segment.every
        return {"position": {k: v for k, v in pos.__dict__.items() if k != "stats"}, "dive_stats": pos.stats,
                "estimator": inp.estimator.state(_payload_state),
                "sweep": None if self.sweep is None else {
                    "window": [_depth_frame_state(df) for df in self.sweep.window], "n_in": self.sweep.n_in},
                "fuser": self.fuser.state(), "points": self.writer.sync(), "samples": self.samples.state(),
                "times": np.array([t for t, _ in self.trajectory], np.float64),
                "poses": np.array([T for _, T in self.trajectory], np.float64).reshape(-1, 4, 4),
                "depths_seen": np.array(self.depths_seen, np.float64), "skipped_empty": self.skipped_empty,
                "memory": [list(m) for m in self.memory], "observations": self.observations.state(),
                "timer": dict(inp.timer.seconds), "cpu_s": time.process_time() - inp.timer.cpu_start,
                "segmenter": {"calls": keyframes * inp.segmenter.calls_per_frame, "seconds": inp.segmenter.seconds}}

    def restore(self, st: dict) -> None:
        """Continue from :meth:`state` (the writer already holds its points)."""
        inp = self.inp
        self.pos = StreamPosition(**st["position"], stats=st["dive_stats"])
        inp.dive.stats.update(st["dive_stats"])
        inp.estimator.restore(st["estimator"], _payload_from_state)
        if self.sweep is not None:
            self.sweep.restore([_depth_frame_from_state(d) for d in st["sweep"]["window"]], st["sweep"]["n_in"])
        self.fuser.restore(st["fuser"])
        self.samples.restore(st["samples"])
        self.trajectory = list(zip(st["times"].tolist(), list(st["poses"])))
        self.depths_seen = st["depths_seen"].tolist()
        self.skipped_empty = int(st["skipped_empty"])
        self.memory = [tuple(m) for m in st["memory"]]
        self.observations = MarkerObservations.from_state(st["observations"])
        inp.timer.seconds.update(st["timer"])
        inp.timer.cpu_start -= float(st["cpu_s"])  # the record's CPU time counts the earlier run's too
        inp.segmenter.calls, inp.segmenter.seconds = int(st["segmenter"]["calls"]), float(st["segmenter"]["seconds"])


def _payload_state(payload):
    """A keyframe's payload (segmentation Future, full frame) as a checkpoint tree."""
    if payload is None:
        return None
    mask, full = payload
    seg = mask.result()
    return {"labels": seg.labels, "prob": seg.prob, "full": full}


def _payload_from_state(tree):
    if tree is None:
        return None
    done: Future = Future()
    done.set_result(Segmentation(tree["labels"], tree["prob"]))
    return done, tree["full"]


def _depth_frame_state(df: DepthFrame) -> dict:
    return {"index": df.index, "t": df.t, "rgb": df.rgb, "depth": df.depth, "uncertainty": df.uncertainty,
            "T": df.T_world_cam, "payload": _payload_state(df.payload)}


def _depth_frame_from_state(d: dict) -> DepthFrame:
    return DepthFrame(int(d["index"]), float(d["t"]), d["rgb"], d["depth"], d["uncertainty"], d["T"],
                      _payload_from_state(d["payload"]))


def track_and_fuse(cfg: MapConfig, inp: Inputs, ply_path: Path, progress: Progress,
                   resume: Resume | None = None) -> Tracked:
    """Stage 2: every frame through depth-pose (keyframes segmented in a worker thread meanwhile);
    each keyframe's fusable pixels into the TSDF, whose finished blocks stream to ``ply_path``.
    With ``resume``, a checkpoint every ``resume.every_s`` of video, and a start from the one an
    earlier run left. On failure the cloud's temporary files are removed and the threads stopped."""
    units = "metres" if inp.dp_info.depth_units == "metres" else "model units"
    seg_worker = ThreadPoolExecutor(1, thread_name_prefix="reeffield-segment")
    writer = frame_stream = None
    try:
        st = resume.state if resume is not None else None
        writer = PlyStreamWriter(ply_path, units, __version__, inp.classes,
                                 body=resume.checkpoints.body_path if resume is not None else None,
                                 resume_count=int(st["points"]) if st is not None else None)
        s2 = _Stage2(cfg, inp, writer)
        if st is not None:
            s2.restore(st)
            log.info("resuming at %.1f s of the dive (%d frames mapped before)", s2.pos.t - inp.dive.start_s, s2.pos.n)
        next_checkpoint = s2.pos.t - inp.dive.start_s + resume.every_s if resume is not None else None
        frame_stream = _frames(cfg, inp, seg_worker, progress, s2.memory, s2.pos)
        for index, t, rgb, payload in frame_stream:
            for df in s2.depth_frames(index, t, rgb, payload):
                s2.fuse(df)
            if next_checkpoint is not None and t - inp.dive.start_s >= next_checkpoint:
                with inp.timer("writing"):
                    size = resume.checkpoints.save(s2.state())
                resume.saved += 1
                log.info("checkpoint at %.1f s of the dive (%.1f MiB)", t - inp.dive.start_s, size / 2**20)
                next_checkpoint += resume.every_s
        for df in s2.last_frames():
            s2.fuse(df)
        if s2.fuser.volume is None:
            raise InputError("no frame could be fused (every pixel was masked or had no depth)",
                             "check that the video shows the reef; try --start/--end on the survey part")
        s2.fuser.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        # stop the decoder first, so nothing is submitted to the worker while it shuts down (Ctrl-C
        # raises wherever the main thread is: test_a_signal_during_a_map_unwinds_it)
        if frame_stream is not None:
            frame_stream.close()
        seg_worker.shutdown(wait=True, cancel_futures=True)
    return Tracked(s2.trajectory, writer, s2.samples, s2.fuser.volume, s2.fuser.fused, s2.depths_seen,
                   s2.observations, s2.skipped_empty, s2.memory)


@dataclass
class Placed:
    """What stage 3 decides: the levelling rotation R (+z up), the scale, the units, and the cloud
    as written (its point count)."""

    level: Levelling
    elevation: float  # median view elevation, degrees (negative: looking down)
    scale: float
    scale_source: str | None
    metric: bool
    points: int
    times: np.ndarray  # (n,) video seconds of the frames with a pose
    poses: np.ndarray  # (n, 4, 4) T_world_cam in the levelled, scaled map frame

    @property
    def R(self) -> np.ndarray:
        return self.level.R

    @property
    def units(self) -> str:
        return "metres" if self.metric else "model units"


def place(cfg: MapConfig, inp: Inputs, tracked: Tracked, trajectory_path: Path, laz_path: Path | None = None) -> Placed:
    """Stage 3: level along gravity (or the dominant plane), scale (markers, transect, factor),
    then write the cloud (closing stage 2's writer; also as LAZ at ``laz_path``) and the trajectory
    in that frame."""
    timer, writer, samples = inp.timer, tracked.writer, tracked.samples
    poses = np.stack([T for _, T in tracked.trajectory])
    times = np.array([t for t, _ in tracked.trajectory])
    with timer("levelling"):
        level = level_map(poses, times, inp.telemetry, samples.positions)
        log.info("levelled by %s", level.source)
        R = level.R
        elevation = float(np.median(view_elevation_deg(poses, R)))
        if elevation > -cfg.ortho.oblique_deg:
            inp.warnings.append(f"the camera looked {-elevation:.0f}° below the horizon (median): cover from such "
                                f"oblique views over-counts tall colonies; film at least {cfg.ortho.oblique_deg:.0f}° "
                                "down for cover")
        scale, scale_source = find_scale(cfg, samples.class_points(TRANSECT_LINE) @ R.T, tracked.observations)
        metric = inp.dp_info.depth_units == "metres" or scale_source is not None
        if not metric:
            inp.warnings.append("the map has no metric scale (the depth network gives relative depth): lengths and "
                                "areas are in model units; give --markers SIZE, --transect-length M or --scale F "
                                "for metres (percent cover does not depend on it)")
        log.info("scale %.6g (%s)", scale, scale_source or "none: model units")
        units = "metres" if metric else "model units"
        writer.units = units
    with timer("writing"):
        drop = cfg.fusion.drop_uncertain_points
        kept = writer.close(samples.drop_threshold(drop),
                            [f"voxel {tracked.volume.voxel * scale:.6g} {units}", f"up +z ({level.source})",
                             f"scale {scale:.6g} ({scale_source or 'none: relative units'})",
                             f"dropped the {100 * drop:.0f}% most uncertain points"],
                            transform=(scale * R, np.zeros(3)))
        poses_out = poses.copy()
        poses_out[:, :3, :3] = R @ poses[:, :3, :3]
        poses_out[:, :3, 3] = scale * poses[:, :3, 3] @ R.T
        write_text_atomic(trajectory_path, format_tum(times, poses_out))
        if laz_path is not None:
            write_laz(laz_path, writer.path, inp.classes, metric, __version__, lower=writer.lower)
    return Placed(level, elevation, scale, scale_source, metric, kept, times, poses_out)


@dataclass
class Ortho:
    cell: float
    grid: object  # OrthoGrid
    holes: np.ndarray
    rows: list
    panels: np.ndarray


def ortho_and_cover(cfg: MapConfig, inp: Inputs, tracked: Tracked, placed: Placed, paths) -> Ortho:
    """Stage 4: the ortho grid streamed from the written cloud (memory follows the map's area, not
    its point count), the cover table and the ortho picture."""
    with inp.timer("ortho"):
        cell = cfg.ortho.cell_m if placed.metric else float(np.median(tracked.depths_seen)) * cfg.ortho.cell_per_depth
        grid = ortho_grid_chunked(ply_points(paths["ply"]), cell, cfg.ortho.top_fraction)
        holes = enclosed_holes(grid.occupied)
        rows = cover(grid, inp.classes)
        write_cover(paths["cover"], rows, placed.metric)
        panels = ortho_panels(grid, inp.classes, placed.units)
        write_png(paths["ortho"], panels)
        write_class_tiff(paths["class_tif"], grid, inp.classes, placed.metric)
        write_dem_tiff(paths["dem_tif"], grid, placed.metric)
        write_rgb_tiff(paths["ortho_tif"], grid, placed.metric)
    return Ortho(cell, grid, holes, rows, panels)


def make_mosaic(cfg: MapConfig, inp: Inputs, tracked: Tracked, placed: Placed, ortho: Ortho, paths,
                progress: Progress) -> MosaicGrid:
    """Stage 4b: the orthomosaic (reeffield.mosaic) — a second pass over the video's keyframes,
    each rectified at full size and projected onto the DEM; written as an RGBA GeoTIFF
    (``mosaic_tif``) and the DEM at the same pixels (``mosaic_dem_tif``, for TagLab)."""
    dive, grid = inp.dive, ortho.grid
    with inp.timer("mosaic"):
        adapter = FrameAdapter(inp.camera, (dive.width, dive.height))
        K = adapter.camera.K
        px = cfg.ortho.mosaic_px or ground_sample_distance(np.asarray(tracked.depths_seen) * placed.scale, K[0, 0])
        mg = mosaic_grid(grid, px, cfg.ortho.mosaic_max_side)
        pose_at = dict(zip(placed.times.tolist(), placed.poses))
        dem = filled_heights(grid)
        # every k-th depth-pose frame: a subset of the frames with a pose, decoded again on their grid
        every = max(1, int(round(cfg.ortho.mosaic_every_s * dive.fps / inp.step)))
        decoded = dive.frames(inp.step * every, stats={})  # its own count: the record's is the map's
        first = min(pose_at) if pose_at else 0.0
        keys = [t for t in sorted(pose_at) if int(round((t - first) * dive.fps / inp.step)) % every == 0]
        tiles = {t: footprint_tiles(mg, dem, K, pose_at[t], (dive.width, dive.height)) for t in keys}
        last_use: dict = {}
        for k, t in enumerate(keys):
            for tile in tiles[t]:
                last_use[tile] = k
        log.info("mosaic: %dx%d pixels of %.3g %s from %d keyframes", mg.shape[1], mg.shape[0], mg.px, placed.units,
                 len(keys))
        wanted = set(keys)
        with scratch_array(paths["mosaic_tif"], (*mg.shape, 4), np.uint8) as rgba:
            builder = MosaicBuilder(mg, grid, dem, rgba, last_use)
            k = 0
            for f in decoded:
                if f.t not in wanted:
                    continue
                builder.add(k, adapter(f.rgb), K, pose_at[f.t], tiles[f.t])
                k += 1
                progress("mosaic", k, len(keys))
            builder.close()
            write_rgba_tiff(paths["mosaic_tif"], rgba, (mg.origin, mg.px), placed.metric,
                            "orthomosaic: the keyframes' pixels on the DEM")
        with scratch_array(paths["mosaic_dem_tif"], mg.shape, np.float32) as height:
            for r0 in range(0, mg.shape[0], 1024):
                r1 = min(mg.shape[0], r0 + 1024)
                block = dem_block(dem, grid, mg, r0, r1)
                block[~occupied_mask(builder.footprint, grid, mg, r0, 0, r1 - r0, mg.shape[1])] = NODATA
                height[mg.shape[0] - r1:mg.shape[0] - r0] = block[::-1]
            write_height_tiff(paths["mosaic_dem_tif"], height, (mg.origin, mg.px), placed.metric)
    return mg


def write_record(cfg: MapConfig, inp: Inputs, tracked: Tracked, placed: Placed, ortho: Ortho, paths,
                 mosaic: MosaicGrid | None = None) -> RunRecord:
    """Stage 5: the markers' positions (with --markers), the run record and the report; returns the
    record."""
    if inp.markers is not None:
        centres = {int(i): (placed.scale * placed.R @ c).tolist() for i, c in tracked.observations.centres().items()}
        write_text_atomic(paths["markers"], json.dumps({"units": placed.units, "markers": centres,
                                                        "detections": len(tracked.observations)}, indent=2))
    label = dive_label(inp.dive)
    finals = paths.finals
    # TagLab: the mosaic and its DEM where there is one (a map's channels must have one size)
    if mosaic is not None:
        rgb_dem, shape, px = (finals["mosaic_tif"], finals["mosaic_dem_tif"]), mosaic.shape, mosaic.px
    else:
        rgb_dem, shape, px = (finals["ortho_tif"], finals["dem_tif"]), ortho.grid.shape, ortho.cell
    write_text_atomic(paths["taglab"], project_text(taglab_project(
        label[0], label[1], *rgb_dem, shape, px, placed.metric, inp.classes)))
    write_text_atomic(paths["taglab_dictionary"], json.dumps(taglab_dictionary(inp.classes), indent=1) + "\n")
    inp.warnings.extend(_late_warnings(inp, tracked))
    record = run_record(cfg, inp, tracked, placed, ortho)
    write_text_atomic(paths["run"], json.dumps(record.to_dict(), indent=2) + "\n")
    area_units = "m²" if placed.metric else "model units²"
    ok, png = cv2.imencode(".png", cv2.cvtColor(ortho.panels, cv2.COLOR_RGB2BGR))
    view = viewer_html(viewer_payload(cloud_sample(paths["ply"], cfg.view_points), inp.classes, placed.units))
    write_text_atomic(paths["report"], report_html(png.tobytes(), ortho.rows, inp.classes,
                                                   report_facts(cfg, inp, tracked, placed, ortho, record),
                                                   inp.warnings, area_units, report_heading(inp, placed, label), view))
    return record


def dive_label(dive: Dive) -> tuple[str, str, str]:
    """(name, date YYYY-MM-DD, where the date came from) of a dive: its first chapter's name, and
    the recording's date (:func:`reeffield.video.recording_date`)."""
    first = dive.chapters[0].path
    date, source = recording_date(first)
    return first.stem, date, source


def report_heading(inp: Inputs, placed: Placed, label: tuple[str, str, str]) -> dict:
    """What the top of the report says the map is: the dive and its date (``label``, from
    :func:`dive_label`), the models, the units."""
    name, date, source = label
    return {"dive": name, "date": f"{date} ({source})" if date else "unknown",
            "segmentation": f"{inp.seg_info.name} ({inp.seg_info.domain} footage)",
            "depth-pose": f"{inp.dp_info.name} ({inp.dp_info.domain} footage)",
            "units": placed.units + ("" if placed.metric else ": areas and lengths are relative, not m² or m")}


def _late_warnings(inp: Inputs, tracked: Tracked) -> list[str]:
    """What only the finished run can say: frames that shared a time slot, keyframes with nothing
    to fuse, frames without a pose."""
    out = []
    dive = inp.dive
    if dive.stats.get("same_slot"):
        out.append(f"the video's frame rate varies: {dive.stats['same_slot']} frames fell in a time slot of the "
                   f"nominal {dive.fps:g} fps another frame already held and were left out; re-export it "
                   "at a constant frame rate for every frame to count")
    if tracked.skipped_empty:
        out.append(f"{tracked.skipped_empty} keyframes had nothing to fuse (all masked)")
    if len(tracked.trajectory) < inp.n_expected - 1:
        out.append(f"only {len(tracked.trajectory)} of {inp.n_expected} frames got a pose")
    return out


def run_record(cfg: MapConfig, inp: Inputs, tracked: Tracked, placed: Placed, ortho: Ortho) -> RunRecord:
    """What ``reef.run.json`` holds (:class:`reeffield.record.RunRecord`)."""
    dive, tel, timer = inp.dive, inp.telemetry, inp.timer
    wall = sum(timer.seconds.values())
    return RunRecord(
        reeffield_version=__version__, inputs=[str(c.path) for c in dive.chapters],
        video=VideoRecord(dive.width, dive.height, dive.fps, dive.window_s, dive.start_s, dive.end_s,
                          dive.stats.get("decoder"), dive.stats.get("decoded"), dive.stats.get("passed")),
        config=cfg.to_dict(), camera=inp.camera.to_dict(), model_camera=inp.depth_adapter.camera.to_dict(),
        models={kind: ModelRecord(str(info.path), info.sha256, info.trained_on, info.domain,
                                  info.metadata.get("reeffield.license"), session_graph(info, cfg.device, int8)[1])
                for kind, info, int8 in (("depthpose", inp.dp_info, False), ("segment", inp.seg_info, cfg.segment.int8))},
        units=placed.units, voxel=tracked.volume.voxel * placed.scale, frame_step=inp.step,
        levelling=LevellingRecord(placed.level.source, placed.level.spread_deg, placed.R.tolist(), placed.elevation),
        scale=ScaleRecord(placed.scale, placed.scale_source),
        telemetry=TelemetryRecord(tel.camera, tel.firmware, tel.lens, tel.stabilization, tel.summary()),
        ortho=OrthoRecord(ortho.cell, list(ortho.grid.shape), list(ortho.grid.origin),
                          int(ortho.grid.occupied.sum()), int(ortho.holes.sum())),
        cover=[dict(r.__dict__) for r in ortho.rows], cover_groups=group_cover(ortho.rows),
        frames=FramesRecord(inp.n_expected, len(tracked.trajectory), tracked.fused, inp.estimator.windows_run,
                            inp.segmenter.calls),
        points=placed.points, timings_s=dict(timer.seconds),
        worker_s={"segmentation": round(inp.segmenter.seconds, 4)}, wall_s=wall,
        cpu_s=round(time.process_time() - timer.cpu_start, 3),
        realtime_factor=dive.window_s / wall if wall > 0 else None,
        warnings=list(inp.warnings), machine=f"{platform.machine()} {platform.system()}",
        memory_mb=MemoryRecord([list(m) for m in tracked.memory], _peak_rss_mb()),
    )


def report_facts(cfg: MapConfig, inp: Inputs, tracked: Tracked, placed: Placed, ortho: Ortho,
                 record: RunRecord) -> dict:
    """The report's table of run facts."""
    dive, units = inp.dive, placed.units
    return {"video": ", ".join(c.path.name for c in dive.chapters),
            "window": f"{dive.start_s:.1f}–{dive.start_s + dive.window_s:.1f} s",
            "preset": cfg.preset, "frames with a pose": len(tracked.trajectory), "frames fused": tracked.fused,
            "points": placed.points, "units": units, "levelled by": placed.level.source,
            "scale": f"{placed.scale:.4g} ({placed.scale_source or 'none'})", "ortho cell": f"{ortho.cell:.3g} {units}",
            "holes (cells)": int(ortho.holes.sum()),
            "wall time": f"{record.wall_s:.1f} s ({record.realtime_factor:.2f}x real time)",
            "segmentation model": f"{inp.seg_info.name} ({inp.seg_info.domain} footage; "
                                  f"{record.models['segment'].precision}): {inp.seg_info.trained_on}",
            "depth-pose model": f"{inp.dp_info.name} ({inp.dp_info.domain} footage): {inp.dp_info.trained_on}",
            "reeffield": __version__}


def is_synthetic_video(telemetry) -> bool:
    """A dive rendered by ``reeffield synth`` (its GPMF names the renderer)."""
    return "reeffield synth" in (telemetry.camera or "")


def domain_warnings(seg_info, telemetry) -> list[str]:
    """A segmentation model that has only seen the synthetic world, run on a real video, is
    unreliable there: say so where the user looks (terminal, report, run.json)."""
    if seg_info.domain != "synthetic" or is_synthetic_video(telemetry):
        return []
    return [f"the segmentation model '{seg_info.name}' was trained on synthetic dives only: on real reef video its "
            "classes, and so the cover, are unreliable; use a model trained on real footage (reeffield models add) or "
            "adapt it to your site from point labels (python -m export.adapt)"]


def network_threads(threads: int | None) -> int:
    """Intra-op threads of each network session: half the CPU threads (all cores when None), at
    least one — the depth-pose and segmentation networks run at the same time."""
    return max(1, (threads or os.cpu_count() or 1) // 2)


def _rss_mb() -> float:
    return memory_mb("VmRSS")


def _peak_rss_mb() -> float:
    return memory_mb("VmHWM")


def memory_mb(key: str) -> float:
    """A /proc/self/status memory line in MiB (0 where /proc does not exist, e.g. macOS)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def level_map(poses: np.ndarray, times: np.ndarray, telemetry, sample_xyz: np.ndarray) -> Levelling:
    """+z up: GoPro gravity through the poses, else the dominant plane; then the path along +x."""
    if telemetry.has_gravity:
        lev = from_gravity(poses, telemetry.gravity_at(times), times)
    else:
        lev = from_plane(sample_xyz.astype(np.float64), poses[:, :3, 3])
    return Levelling(heading(lev.R, poses[:, :3, 3]) @ lev.R, lev.source, lev.spread_deg)


def find_scale(cfg: MapConfig, transect_points: np.ndarray, observations: MarkerObservations):
    """(factor, source) — markers beat a transect length beats a given factor; (1, None) if none."""
    sc = cfg.scale
    if sc.marker_size_m:
        return scale_from_markers(observations, sc.marker_size_m), f"ArUco markers ({sc.marker_size_m} m)"
    if sc.transect_length_m:
        return scale_from_transect(transect_points, sc.transect_length_m), f"transect length ({sc.transect_length_m} m)"
    if sc.factor:
        return float(sc.factor), "given factor (--scale)"
    return 1.0, None


def depth_sweeper(K: np.ndarray, cfg: MapConfig, wanted, timer=None) -> DepthSweep | None:
    """The depth sweep of the map's settings (None where ``depth.sweep_baseline_s`` is 0)."""
    if cfg.depth.sweep_baseline_s <= 0:
        return None
    return DepthSweep(K, neighbour_offsets(cfg.depth.rate_fps, cfg.depth.sweep_baseline_s), wanted, timer=timer)


def depth_stream(frames, K: np.ndarray, cfg: MapConfig, wanted, timer=None):
    """The depth-pose network's frames, the ``wanted`` ones (those to fuse) with their depth
    refined against their neighbours (reeffield.mvs) unless ``depth.sweep_baseline_s`` is 0."""
    sweep = depth_sweeper(K, cfg, wanted, timer)
    return frames if sweep is None else sweep.run(frames)
