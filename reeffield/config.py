"""Options of each stage as frozen dataclasses, and the presets (fast / balanced / paper).

Every field has a default from the paper or from measurement (bench/); ``reef.run.json`` echoes the
whole configuration back, so a map always says how it was made.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

from .errors import InputError

# points of a cloud's 3D view (the report's, `reeffield view`'s) unless asked otherwise: what a browser takes
VIEW_POINTS = 300_000

# the command-line flag of a setting, so a refused value is named as the user typed it
CLI_FLAGS = {
    "depth.rate_fps": "--rate", "depth.sweep_baseline_s": "--sweep", "segment.zoom": "--seg-zoom",
    "fusion.voxel": "--voxel", "scale.factor": "--scale", "scale.transect_length_m": "--transect-length",
    "scale.marker_size_m": "--markers", "ortho.cell_m": "--cell", "ortho.top_fraction": "--top-fraction",
    "ortho.mosaic_px": "--mosaic-px",
    "threads": "--threads", "view_points": "--view-points",
}


def _check(section: str, obj, name: str, low: float | None = None, high: float | None = None,
           low_open: bool = False, high_open: bool = False, optional: bool = False, integer: bool = False) -> None:
    """Refuse (InputError) a setting that is not a finite number within [low, high] (an end is
    excluded where ``low_open`` / ``high_open``); None passes where ``optional``."""
    value = getattr(obj, name)
    if value is None and optional:
        return
    key = f"{section}.{name}" if section else name
    flag = CLI_FLAGS.get(key)
    text = f"{value:g}" if isinstance(value, float) else str(value)
    shown = f"{flag} {text}" if flag else f"{key} = {text}"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not float(value).is_integer()):
        raise InputError(f"{shown}: not {'a whole number' if integer else 'a number'}",
                         f"give {flag or key} a {'whole ' if integer else ''}number")
    ok = math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        raise InputError(f"{shown} is out of range", f"give {flag or key} a finite number {' and '.join(x for x in (lo, hi) if x)}")


@dataclass(frozen=True)
class VideoConfig:
    start: str | None = None  # seconds or m:ss into the dive
    end: str | None = None
    camera: str = "hero10-linear-housing"  # a camera profile name or a JSON file


@dataclass(frozen=True)
class DepthConfig:
    model: str = "depthpose"  # manifest name or .onnx path
    rate_fps: float = 7.5  # frames per second of video fed to the depth-pose network
    stride: int | None = None  # window step in frames (None: N-1, windows share one frame)
    refine: bool = True  # polish each pair's pose by photometric alignment with the predicted depth
    # refine each fused frame's depth against the frames this many seconds before and after it,
    # with the network's poses (reeffield.mvs); 0: the network's depth as is. Adopted on the
    # validation dives by a rule written before the run (docs/decisions.md, "Code comments' figures")
    sweep_baseline_s: float = 0.53
    # pixels whose surface (from the depth map's own gradient) the ray meets more obliquely than
    # this cosine are not fused (0: all kept): a network's depth smears a colony's edge along the
    # ray into points between it and the seabed behind, and a grazing view's depth error runs
    # along the seabed. Chosen on the validation dives by a rule written before each run; a
    # larger cut also removes dome tops seen obliquely (docs/decisions.md, "Code comments' figures")
    min_incidence: float = 0.45
    drop_uncertain: float = 0.35  # per frame, this fraction of the most uncertain pixels is not fused
    max_depth_factor: float = 2.5  # pixels farther than this x the frame's median depth are not fused
    # a pixel beyond the frame's median depth m is fused with weight (m / depth)^p (0: all alike),
    # so far views yield where nearer ones saw. Chosen on the validation dives by a rule written
    # before the runs (python -m lab.cover_sources --set depth.far_weight_power=P; the figures in
    # docs/decisions.md, "Code comments' figures")
    far_weight_power: float = 4.0

    def __post_init__(self):
        _check("depth", self, "rate_fps", 0, low_open=True)
        _check("depth", self, "stride", 1, optional=True, integer=True)
        _check("depth", self, "sweep_baseline_s", 0)
        _check("depth", self, "min_incidence", 0, 1, high_open=True)
        _check("depth", self, "drop_uncertain", 0, 1, high_open=True)
        _check("depth", self, "max_depth_factor", 0, low_open=True)
        _check("depth", self, "far_weight_power", 0)


@dataclass(frozen=True)
class SegmentConfig:
    model: str = "segment"
    every: int = 2  # every k-th depth frame is a keyframe: segmented, then fused
    patch: tuple[int, int] | None = None  # source patch (W, H) in video pixels; None: the model's
    # or tiles of 1/zoom of the frame's width and height, whatever the video's resolution (wins over
    # patch): far colonies reach the network larger, at the cost of more tiles
    zoom: float | None = None
    overlap: float | None = None
    # average with the mirrored frame: better pixel and mean class accuracy for the shipped model
    # (docs/decisions.md), at twice the network time
    flip: bool = True
    # on the CPU, run the model's int8 copy where its manifest keeps one (export.onnx_export
    # --int8): the segmentation worker, which shares the cores with the decoder and the depth
    # stage, does less work for the same answers within the rule's tolerance (docs/decisions.md,
    # "Twenty-second session")
    int8: bool = True

    def __post_init__(self):
        _check("segment", self, "every", 1, integer=True)
        _check("segment", self, "zoom", 0, low_open=True, optional=True)
        _check("segment", self, "overlap", 0, 1, high_open=True, optional=True)
        if self.patch is not None and (len(self.patch) != 2 or min(self.patch) < 1):
            raise InputError(f"segment.patch = {self.patch} is not a size", "give two positive pixel counts (W, H)")


@dataclass(frozen=True)
class FusionConfig:
    voxel: float | None = None  # voxel edge in the map's units; None: scene depth x voxel_per_depth
    voxel_per_depth: float = 1.0 / 200.0
    trunc_voxels: float = 4.0
    idle_frames: int = 40  # fused frames after which a block out of view is finalised and released
    # every frame also carves the blocks it sees through (not only those around its own surface),
    # so a surface made of one frame's wrong depth goes once later frames see past it. Not adopted:
    # it gained less on the validation dives than its rule asked (lab.cover_sources --set
    # fusion.carve=true; docs/decisions.md, "Code comments' figures")
    carve: bool = False
    drop_uncertain_points: float = 0.2  # fraction of the most uncertain points dropped at the end

    def __post_init__(self):
        _check("fusion", self, "voxel", 0, low_open=True, optional=True)
        _check("fusion", self, "voxel_per_depth", 0, low_open=True)
        _check("fusion", self, "trunc_voxels", 0, low_open=True)
        _check("fusion", self, "idle_frames", 1, integer=True)
        _check("fusion", self, "drop_uncertain_points", 0, 1, high_open=True)


@dataclass(frozen=True)
class ScaleConfig:
    factor: float | None = None  # multiply the map by this (model units -> metres)
    transect_length_m: float | None = None  # the tape's visible extent, metres
    marker_size_m: float | None = None  # side of the black square of the ArUco markers, metres

    def __post_init__(self):
        for name in ("factor", "transect_length_m", "marker_size_m"):
            _check("scale", self, name, 0, low_open=True, optional=True)


@dataclass(frozen=True)
class OrthoConfig:
    cell_m: float = 0.05  # grid cell when the map is metric
    cell_per_depth: float = 1.0 / 40.0  # otherwise: this fraction of the median scene depth
    # the highest fraction of each cell's points vote. The paper's 0.3 suits exact geometry; with a
    # network's depth noise the highest points of a cell are mostly the noise of taller neighbours
    # (colonies, algal turf), and flat rock and sand lose cover. Chosen on the camera-like
    # validation dives (bench.cover_bench --roles validation; docs/decisions.md, "Code comments'
    # figures"): all of a cell's points voting was best with and without the depth sweep
    top_fraction: float = 1.0
    # a map whose camera looked less steeply down than this (median over the dive, degrees below
    # the horizon) gets a warning: seen that obliquely, depth errors run along the seabed and
    # colonies hide what lies behind them, so tall classes gain cover (bench.cover_bench: the dives
    # filmed less steeply miss more often; docs/decisions.md, "Code comments' figures")
    oblique_deg: float = 20.0
    # the orthomosaic (reef.mosaic.tif): the keyframes' own pixels on the height model, at the
    # video's ground sample distance unless mosaic_px (map units per pixel) is given; a side of at
    # most mosaic_max_side pixels (TagLab's limit), the pixel grown where the map is longer. Off by
    # default: its second pass over the video costs a third or more of the map's time
    # (bench.mosaic_bench), and the presets keep the map within the dive's own length
    # one keyframe every mosaic_every_s seconds of video: at survey speed the views then still
    # overlap several times, and the steep view weighting makes the nearest few decide each pixel
    mosaic: bool = False
    mosaic_px: float | None = None
    mosaic_max_side: int = 32767
    mosaic_every_s: float = 0.5

    def __post_init__(self):
        _check("ortho", self, "mosaic_px", 0, low_open=True, optional=True)
        _check("ortho", self, "mosaic_max_side", 16, 65500, integer=True)
        _check("ortho", self, "mosaic_every_s", 0, 60, low_open=True)
        _check("ortho", self, "cell_m", 0, low_open=True)
        _check("ortho", self, "cell_per_depth", 0, low_open=True)
        _check("ortho", self, "top_fraction", 0, 1, low_open=True)
        _check("ortho", self, "oblique_deg", -90, 90)


@dataclass(frozen=True)
class MapConfig:
    video: VideoConfig = field(default_factory=VideoConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    ortho: OrthoConfig = field(default_factory=OrthoConfig)
    device: str = "auto"
    threads: int | None = None  # CPU threads of the two networks together (None: all cores)
    preset: str = "balanced"
    # points of the report's 3D view, a uniform sample of the cloud: a browser takes the default;
    # fewer make a smaller report (one to mail, or keep as an example)
    view_points: int = VIEW_POINTS

    def __post_init__(self):
        _check("", self, "threads", 1, optional=True, integer=True)
        _check("", self, "view_points", 1, integer=True)
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"--device {self.device} is not a device", "use auto, cpu or cuda")

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    # tracking at 5 fps, one full-frame segmentation tile every second depth frame
    "fast": MapConfig(depth=DepthConfig(rate_fps=5.0), segment=SegmentConfig(every=2, patch=(100000, 100000),
                                                                             flip=False), preset="fast"),
    # the default: 7.5 fps tracking, fusing (and segmenting) every second depth frame
    "balanced": MapConfig(preset="balanced"),
    # the paper's settings: SfM frames at 20 fps, every pixel fused, 800x500 segmentation patches
    # (no flip averaging), the highest 30% of each ortho cell's points vote
    "paper": MapConfig(depth=DepthConfig(rate_fps=20.0, far_weight_power=0.0, sweep_baseline_s=0.0,
                                         min_incidence=0.0), segment=SegmentConfig(every=4, patch=(800, 500), flip=False),
                       ortho=OrthoConfig(top_fraction=0.3), preset="paper"),
}


def preset(name: str) -> MapConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown preset '{name}'", f"use one of: {', '.join(PRESETS)}") from None


def with_overrides(cfg: MapConfig, **kw) -> MapConfig:
    """Apply CLI overrides given as dotted names, e.g. ``depth.rate_fps=10``; None means keep."""
    for key, value in kw.items():
        if value is None:
            continue
        if "." not in key:
            cfg = replace(cfg, **{key: value})
            continue
        section, name = key.split(".")
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **{name: value})})
    return cfg
