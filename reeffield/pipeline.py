"""The only module that knows the order of the stages.

    video ─► rectify + resize ─► depth/pose windows ─► (keyframes) segmentation ─► mask ─► TSDF
                                        │                                                  │
                                        └────────────── trajectory              finalised points ─► PLY

Outputs (all next to ``out``, written atomically; existing ones are refused without ``force``):
reef.ply, reef.trajectory.txt, reef.run.json.
"""

from __future__ import annotations

import json
import logging
import math
import platform
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .camera import Camera, FrameAdapter, profile
from .classes import ClassTable
from .config import MapConfig
from .depthpose import DepthFrame, DepthPoseEstimator
from .errors import InputError, OutputError
from .io.atomic import check_writable, write_text_atomic
from .io.ply import PlyStreamWriter
from .io.trajectory import format_tum
from .models import create_session, resolve
from .segment import Segmenter
from .tsdf import TsdfVolume
from .video import Dive

log = logging.getLogger("reeffield")

# progress(stage, done, total) — total may be None when unknown
Progress = Callable[[str, int, "int | None"], None]


def output_paths(out: Path) -> dict[str, Path]:
    """Every artifact of a run, keyed by role (one table, as Open3D's pipeline keeps)."""
    out = Path(out)
    stem = out.with_suffix("")
    return {"ply": out, "trajectory": Path(f"{stem}.trajectory.txt"), "run": Path(f"{stem}.run.json")}


@dataclass
class StageTimer:
    seconds: dict = field(default_factory=lambda: {k: 0.0 for k in
                                                   ("decode", "depth_pose", "segmentation", "fusion", "writing")})

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - t


def load_camera(spec: str, width: int, height: int) -> Camera:
    cam = Camera.from_json(spec) if spec.endswith(".json") else profile(spec)
    if (cam.width, cam.height) != (width, height):
        if abs(cam.width / cam.height - width / height) > 0.02:
            raise InputError(f"camera '{spec}' is {cam.width}x{cam.height} but the video is {width}x{height} "
                             "(another aspect ratio)", "give --camera FILE.json for this video mode")
        cam = cam.scaled(width, height)
    return cam


@dataclass
class RunResult:
    paths: dict
    record: dict


def run(cfg: MapConfig, videos: list[Path], out: Path, force: bool = False,
        progress: Progress | None = None) -> RunResult:
    progress = progress or (lambda *a: None)
    paths = output_paths(out)
    for p in paths.values():
        check_writable(p, force)
    dive = Dive.open(videos, cfg.video.start, cfg.video.end)
    camera = load_camera(cfg.video.camera, dive.width, dive.height)
    dp_info = resolve(cfg.depth.model, "depthpose")
    seg_info = resolve(cfg.segment.model, "segment")
    timer = StageTimer()
    dp_sess = create_session(dp_info, cfg.device, cfg.threads)
    seg_sess = create_session(seg_info, cfg.device, cfg.threads)
    depth_adapter = FrameAdapter(camera, dp_info.input_size)
    K = depth_adapter.camera.K
    segmenter = Segmenter(seg_info, seg_sess, (dive.width, dive.height), cfg.segment.patch, cfg.segment.overlap)
    seg_adapter = FrameAdapter(camera, segmenter.canvas_size)
    estimator = DepthPoseEstimator(dp_info, dp_sess, cfg.depth.stride)
    classes: ClassTable = seg_info.classes
    in_cloud = classes.lut("in_point_cloud")
    metric = dp_info.depth_units == "metres"
    units = "metres" if metric else "model units"
    step = max(1, int(round(dive.fps / cfg.depth.rate_fps)))
    n_expected = dive.expected_frames(step)
    warnings_: list[str] = []

    def frames():
        it = dive.frames(step)
        n = 0
        while True:
            with timer("decode"):
                f = next(it, None)
                if f is None:
                    return
                rgb = depth_adapter(f.rgb)
                keyframe = n % cfg.segment.every == 0
                canvas = seg_adapter(f.rgb) if keyframe else None
            n += 1
            progress("frames", n, n_expected)
            yield f.index, f.t, rgb, canvas

    writer = PlyStreamWriter(paths["ply"], units, __version__, classes, cfg.fusion.drop_uncertain_points)
    volume: TsdfVolume | None = None
    trajectory: list[DepthFrame] = []
    fused = skipped_empty = 0
    try:
        stream = estimator.run(frames())
        while True:
            with timer("depth_pose"):
                df = next(stream, None)
            if df is None:
                break
            trajectory.append(df)
            if df.payload is None:
                continue
            with timer("segmentation"):
                seg = segmenter(df.payload, dp_info.input_size)
            pts = None
            with timer("fusion"):
                valid = fusion_mask(df, seg.labels, in_cloud, cfg)
                if not valid.any():
                    skipped_empty += 1
                    continue
                if volume is None:
                    voxel = cfg.fusion.voxel or float(np.median(df.depth[valid])) * cfg.fusion.voxel_per_depth
                    volume = TsdfVolume(voxel, cfg.fusion.trunc_voxels * voxel)
                volume.integrate(df.depth, df.rgb, seg.labels, seg.prob, df.uncertainty, K, df.T_world_cam, valid)
                fused += 1
                if fused % 10 == 0:
                    pts = volume.finalize(cfg.fusion.idle_frames)
            if pts is not None:
                with timer("writing"):
                    writer.append(pts)
        if volume is None:
            raise InputError("no frame could be fused (every pixel was masked or had no depth)",
                             "check that the video shows the reef; try --start/--end on the survey part")
        with timer("fusion"):
            rest = volume.extract()
        with timer("writing"):
            writer.append(rest)
            kept = writer.close([f"voxel {volume.voxel:.6g} {units}"])
            times = [d.t for d in trajectory]
            write_text_atomic(paths["trajectory"], format_tum(times, [d.T_world_cam for d in trajectory]))
    except BaseException:
        writer.abort()
        raise
    if skipped_empty:
        warnings_.append(f"{skipped_empty} keyframes had nothing to fuse (all masked)")
    if len(trajectory) < n_expected - 1:
        warnings_.append(f"only {len(trajectory)} of {n_expected} frames got a pose")
    wall = sum(timer.seconds.values())
    record = {
        "reeffield_version": __version__, "inputs": [str(c.path) for c in dive.chapters],
        "video": {"width": dive.width, "height": dive.height, "fps": dive.fps, "window_s": dive.window_s,
                  "start_s": dive.start_s, "end_s": dive.end_s},
        "config": cfg.to_dict(), "camera": camera.to_dict(), "model_camera": depth_adapter.camera.to_dict(),
        "models": {"depthpose": {"path": str(dp_info.path), "sha256": dp_info.sha256},
                   "segment": {"path": str(seg_info.path), "sha256": seg_info.sha256}},
        "units": units, "voxel": volume.voxel, "frame_step": step,
        "frames": {"expected": n_expected, "with_pose": len(trajectory), "fused": fused,
                   "depth_windows": estimator.windows_run, "segmentation_calls": segmenter.calls},
        "points": kept, "timings_s": timer.seconds, "wall_s": wall,
        "realtime_factor": dive.window_s / wall if wall > 0 else None,
        "warnings": warnings_, "machine": f"{platform.machine()} {platform.system()}",
    }
    write_text_atomic(paths["run"], json.dumps(record, indent=2) + "\n")
    return RunResult(paths, record)


def fusion_mask(df: DepthFrame, labels: np.ndarray, in_cloud: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """Pixels to fuse: a depth, a class that belongs in the cloud, not among the most uncertain
    ``drop_uncertain`` of the frame, and not farther than ``max_depth_factor`` x the median depth."""
    valid = (df.depth > 0) & in_cloud[labels]
    if not valid.any():
        return valid
    med = float(np.median(df.depth[valid]))
    valid &= df.depth < cfg.depth.max_depth_factor * med
    if cfg.depth.drop_uncertain > 0 and valid.sum() > 10:
        thr = np.quantile(df.uncertainty[valid], 1.0 - cfg.depth.drop_uncertain)
        valid &= df.uncertainty <= thr
    return valid
