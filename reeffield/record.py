"""The run record: what ``reef.run.json`` holds, as types.

One :class:`RunRecord` per map: what went in (videos, configuration, camera, models), what was
decided (units, levelling, scale, ortho grid), what came out (cover, points, frames) and what it
cost (seconds per stage, memory). ``to_dict`` gives the JSON's layout (the fields in this order);
``from_dict`` reads a record back (e.g. to compare runs). Units: seconds, MiB, degrees; lengths in
the record's ``units`` (metres, or the model's relative units when nothing set the scale).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class VideoRecord:
    """The dive's video: size, nominal frame rate, the mapped window (seconds from the start of the
    first chapter; ``end_s`` None: to the end) and the decoder. ``frames_mapped``: frames handed to
    the map (every ``frame_step``-th of the window, converted to RGB); ``frames_skipped``: frames
    decoded (or, by OpenCV, grabbed) and passed over without conversion. Frames nothing refers to
    are not decoded at all by PyAV and are in neither count, so the two need not add up to the
    window's frames, and ``frames_skipped`` may well exceed ``frames_mapped``."""

    width: int
    height: int
    fps: float
    window_s: float
    start_s: float
    end_s: float | None
    decoder: str | None
    frames_mapped: int | None
    frames_skipped: int | None


@dataclass(frozen=True)
class ModelRecord:
    """One network: its file, sha256, what it was trained on, ``domain`` (synthetic/real), licence,
    and ``precision``: ``"int8"`` where the CPU ran the model's int8 copy, else ``"fp32"``."""

    path: str
    sha256: str
    trained_on: str
    domain: str
    license: str | None
    precision: str = "fp32"


@dataclass(frozen=True)
class LevellingRecord:
    """How +z was made up: ``source`` (GoPro gravity, or the dominant plane), the spread of the
    gravity estimates (degrees), the rotation R (3x3, fusion frame -> levelled frame) and the
    camera's median view elevation (degrees; negative looks down)."""

    source: str
    spread_deg: float | None
    R: list
    view_elevation_deg: float


@dataclass(frozen=True)
class ScaleRecord:
    """The factor from the network's units to the record's units, and what set it (None: nothing)."""

    factor: float
    source: str | None


@dataclass(frozen=True)
class TelemetryRecord:
    """The GoPro's own description of itself (None where the video has no GPMF) and its streams."""

    camera: str | None
    firmware: str | None
    lens: str | None
    stabilization: str | None
    streams: str


@dataclass(frozen=True)
class OrthoRecord:
    """The ortho grid: cell size, shape (rows, columns), origin (x, y of cell (0, 0)), cells with
    points, and empty cells enclosed by occupied ones (holes)."""

    cell: float
    shape: list
    origin: list
    occupied_cells: int
    hole_cells: int


@dataclass(frozen=True)
class FramesRecord:
    """``expected``: frames of the window at the depth-pose rate; ``with_pose``: those that got a
    camera pose; ``fused``: keyframes integrated into the TSDF; ``depth_windows``: depth-pose
    network calls; ``segmentation_calls``: segmentation network calls (patches and flips count)."""

    expected: int
    with_pose: int
    fused: int
    depth_windows: int
    segmentation_calls: int


@dataclass(frozen=True)
class MemoryRecord:
    """Resident memory (MiB): a (video seconds, MiB) sample every 10 s of video, and the peak."""

    timeline: list
    peak: float


@dataclass(frozen=True)
class RunRecord:
    """What ``reef.run.json`` holds.

    ``timings_s`` is the wall time the main thread spent per stage. The decoder and the
    segmentation run in threads of their own, beside depth-pose: their entries are what the main
    thread *waited* for them (near zero when they keep up), not their own compute time; that is
    ``worker_s`` (the segmentation worker's seconds).
    ``realtime_factor`` is video seconds per wall second (>= 1: faster than the dive)."""

    reeffield_version: str
    inputs: list
    video: VideoRecord
    config: dict
    camera: dict
    model_camera: dict
    models: dict  # "depthpose" / "segment" -> ModelRecord
    units: str
    voxel: float
    frame_step: int
    levelling: LevellingRecord
    scale: ScaleRecord
    telemetry: TelemetryRecord
    ortho: OrthoRecord
    cover: list  # one dict per class (reeffield.cover.CoverRow's fields)
    cover_groups: dict  # group -> percent
    frames: FramesRecord
    points: int
    timings_s: dict
    worker_s: dict  # seconds the worker threads computed beside the main thread (not in wall_s)
    wall_s: float
    cpu_s: float  # CPU seconds of the whole process (every thread) during the map
    realtime_factor: float | None
    warnings: list = field(default_factory=list)
    machine: str = ""
    memory_mb: MemoryRecord | None = None

    def to_dict(self) -> dict:
        """The JSON layout: nested records as objects, in field order."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RunRecord":
        """A record read back from ``reef.run.json`` (keys this version does not know are ignored)."""
        nested = {"video": VideoRecord, "levelling": LevellingRecord, "scale": ScaleRecord,
                  "telemetry": TelemetryRecord, "ortho": OrthoRecord, "frames": FramesRecord,
                  "memory_mb": MemoryRecord}
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            value = d[f.name]
            if f.name in nested and isinstance(value, dict):
                value = _build(nested[f.name], value)
            elif f.name == "models":
                value = {k: _build(ModelRecord, v) for k, v in value.items()}
            kw[f.name] = value
        return cls(**kw)


def _build(kind, d: dict):
    names = {f.name for f in dataclasses.fields(kind)}
    return kind(**{k: v for k, v in d.items() if k in names})
