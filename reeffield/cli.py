"""The ``reeffield`` command: parse options, call the library, report progress and errors.

Every user-facing failure is a :class:`~reeffield.errors.ReeffieldError`; it becomes one red
``error:`` line and exit code 1. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import threading
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from . import __version__
from .config import VIEW_POINTS, OrthoConfig
from .errors import ReeffieldError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Dive video to semantic 3D reef maps and benthic cover, offline, on a laptop CPU.")
console = Console(stderr=True)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"reeffield {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log what each stage does.")] = False,
) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(name)s: %(message)s")
    if not verbose:
        # OpenCV's FFmpeg prints its own complaints ("moov atom not found") to the terminal beside
        # the one error line a bad file gets; -8 is FFmpeg's quiet level, read at the first capture
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived (kill, a closed terminal, a laptop shutting down): unwind like
    Ctrl-C, so every atomic writer removes its temporary file or folder on the way out."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_terminating: list[int] = []  # the signal that asked this command to stop, until it unwinds
_progress_shown: list[bool] = []  # non-empty while a command reports progress (synth, map)


def _stop(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def _ask_to_stop(signum, frame) -> None:
    # Python runs the handler between any two bytecodes, also inside callbacks from compiled code
    # (numba, onnxruntime) that cannot pass an exception on: raised there, Ctrl-C became a
    # SystemError with a traceback. So the first signal only asks, and the next progress update
    # raises (stop_if_terminated); a second signal raises at once. Commands without progress
    # updates (cover, eval, ...) have no safe point to wait for: there it raises at once.
    if _terminating or not _progress_shown:
        raise _stop(signum)
    _terminating.append(signum)


def stop_if_terminated() -> None:
    """Raise KeyboardInterrupt (Ctrl-C) or Terminated (SIGTERM, SIGHUP) if one arrived; called at
    safe points (progress updates)."""
    if _terminating:
        raise _stop(_terminating[0])


@contextmanager
def _unwind_on_termination():
    """While a command runs, Ctrl-C, SIGTERM and SIGHUP stop it at the next progress update (every
    frame of synth and map) instead of wherever Python happens to be, or, for SIGTERM and SIGHUP,
    instead of killing the process where it stands (which would leave .partial outputs behind).
    Only the main thread can set signal handlers; elsewhere (an embedding program) nothing changes.
    A signal the process was started ignoring stays ignored: `nohup reeffield map …` (SIGHUP) and a
    background job of a non-interactive shell (SIGINT) must outlive the terminal they came from."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    wanted = [signal.SIGINT, signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    wanted = [sig for sig in wanted if signal.getsignal(sig) is not signal.SIG_IGN]
    _terminating.clear()
    previous = {sig: signal.signal(sig, _ask_to_stop) for sig in wanted}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _terminating.clear()


_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}


def printable(text: str) -> str:
    """``text`` without terminal control characters (corrupt telemetry or a file name can carry
    ESC sequences that would clear or recolour the terminal): each becomes a visible escape."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


@contextmanager
def user_errors():
    """Turn a ReeffieldError into one red line and exit 1; Ctrl-C into exit 130; SIGTERM or
    SIGHUP into exit 128 + the signal number; each after the partial outputs are removed."""
    try:
        with _unwind_on_termination():
            yield
    except ReeffieldError as e:
        console.print(f"[bold red]error:[/] {escape(printable(str(e)))}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None
    except OSError as e:
        # the disk, not the program: full, read-only, over quota, or a file the system will not grow
        if e.errno not in _DISK_ERRNOS:
            raise
        where = f" writing {e.filename}" if e.filename else ""
        console.print(f"[bold red]error:[/] {escape(printable(f'{e.strerror or e}{where}'))} — nothing was written; "
                      "free some space or choose another --out", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        console.print("[bold red]interrupted[/] — nothing was written", highlight=False)
        raise typer.Exit(130) from None
    except Terminated as t:
        name = signal.Signals(t.signum).name
        console.print(f"[bold red]terminated[/] ({name}) — nothing was written", highlight=False)
        raise typer.Exit(128 + t.signum) from None


def _check_checkpoint_every(resume: bool, seconds: float) -> None:
    """--checkpoint-every, checked before any work (map and batch)."""
    from .errors import InputError

    if resume and not seconds > 0:
        raise InputError(f"--checkpoint-every {seconds:g} is not a period", "give seconds of video > 0")


@contextmanager
def progress_bars():
    """A progress callback ``(stage, done, total)``; each stage gets a bar with ETA. The display
    starts with the first call, so input refused before any work starts gets its one error line
    and nothing else."""
    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), console=console,
                   transient=False)
    tasks: dict[str, int] = {}
    started: list[bool] = []

    def update(stage: str, done: int, total: int | None) -> None:
        stop_if_terminated()
        if not started:
            bar.start()
            started.append(True)
        if stage not in tasks:
            tasks[stage] = bar.add_task(stage, total=total)
        bar.update(tasks[stage], completed=done, total=total)

    def drop(prefix: str) -> None:
        """Remove the bars whose stage starts with ``prefix`` (a finished dive's, on Ray)."""
        for stage in [s for s in tasks if s.startswith(prefix)]:
            bar.remove_task(tasks.pop(stage))

    update.drop = drop
    _progress_shown.append(True)
    try:
        yield update
    finally:
        _progress_shown.clear()
        if started:
            bar.stop()


@app.command()
def synth(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write the dive into.")],
    seed: Annotated[int, typer.Option(help="Seed of the reef, the path and the fish.")] = 0,
    size: Annotated[str, typer.Option(help="Video size WIDTHxHEIGHT.")] = "1280x720",
    fps: Annotated[float, typer.Option(help="Frames per second.")] = 30.0,
    duration: Annotated[float, typer.Option(help="Dive length in seconds.")] = 20.0,
    length: Annotated[Optional[float], typer.Option(help="Dive length in metres of transect (overrides --duration).")] = None,
    width: Annotated[float, typer.Option(help="Width of the surveyed corridor in metres (for the true cover).")] = 2.0,
    speed: Annotated[float, typer.Option(help="Mean swimming speed, m/s.")] = 0.35,
    altitude: Annotated[float, typer.Option(help="Mean height above the seabed, m.")] = 2.0,
    pitch: Annotated[float, typer.Option(help="Camera pitch in degrees (negative looks down).")] = -25.0,
    turbidity: Annotated[float, typer.Option(help="0 clear, 1 default, 3 murky.")] = 1.0,
    fish: Annotated[float, typer.Option(help="Fish per 10 m of transect.")] = 4.0,
    markers: Annotated[int, typer.Option(help="ArUco ground markers to lay along the transect.")] = 10,
    marker_size: Annotated[float, typer.Option(help="Marker side (black square), metres.")] = 0.15,
    lens: Annotated[str, typer.Option(help="hero10 (HERO10 Linear in housing, radial distortion) or pinhole.")] = "hero10",
    gt_every: Annotated[int, typer.Option(help="Write depth and labels for every k-th frame.")] = 5,
    codec: Annotated[str, typer.Option(help="h264 (PyAV's libx264) or mp4v.")] = "h264",
    clean: Annotated[bool, typer.Option(help="No sensor noise, motion blur or caustics (for exact tests).")] = False,
    force: Annotated[bool, typer.Option(help="Replace DIR if it exists.")] = False,
) -> None:
    """Render a synthetic reef dive with full ground truth (depth, labels, poses, cover, markers)."""
    with user_errors():
        from .synth import DiveSpec, parse_size, write_dive
        from .synth.path import PathParams
        from .synth.render import Optics

        w, h = parse_size(size)
        optics = Optics(turbidity=turbidity)
        if clean:
            optics = replace(optics, noise=0.0, motion_blur=False, caustics=0.0)
        spec = DiveSpec(seed=seed, width=w, height=h, fps=fps, duration_s=duration, length_m=length,
                        corridor_width_m=width, lens=lens, gt_every=gt_every, fish_per_10m=fish, markers=markers,
                        marker_side_m=marker_size, codec=codec,
                        path=PathParams(speed_mps=speed, altitude_m=altitude, pitch_deg=pitch), optics=optics)
        with progress_bars() as progress:
            write_dive(spec, out, force=force, progress=lambda k, n: progress("rendering", k, n))
        console.print(f"wrote {out}/dive.mp4 and its ground truth in {out}/gt", highlight=False)


@app.command("map")
def map_(
    videos: Annotated[list[Path], typer.Argument(rich_help_panel="Dive", help="The dive video; several chapter files play as one dive.")],
    out: Annotated[Path, typer.Option("--out", "-o", rich_help_panel="Outputs", help="Point cloud to write (reef.ply); the other outputs go next to it.")],
    preset: Annotated[str, typer.Option(rich_help_panel="Window, camera, preset", help="fast, balanced or paper (the paper's settings).")] = "balanced",
    start: Annotated[Optional[str], typer.Option(rich_help_panel="Window, camera, preset", help="Start of the survey (seconds or m:ss).")] = None,
    end: Annotated[Optional[str], typer.Option(rich_help_panel="Window, camera, preset", help="End of the survey (seconds or m:ss).")] = None,
    rate: Annotated[Optional[float], typer.Option(rich_help_panel="Tracking and fusion", help="Frames per second fed to depth/pose (overrides the preset).")] = None,
    camera: Annotated[Optional[str], typer.Option(rich_help_panel="Window, camera, preset", help="Camera profile name or FILE.json (default: HERO10 Linear in housing).")] = None,
    voxel: Annotated[Optional[float], typer.Option(rich_help_panel="Tracking and fusion", help="Voxel size in the map's units (default: from scene depth).")] = None,
    scale: Annotated[Optional[float], typer.Option(rich_help_panel="Scale", help="Multiply the map by this factor (model units to metres).")] = None,
    transect_length: Annotated[Optional[float], typer.Option(rich_help_panel="Scale", help="Metres of transect tape in view: scales the map.")] = None,
    markers: Annotated[Optional[float], typer.Option(rich_help_panel="Scale", help="Side (m) of the ArUco DICT_4X4_50 markers on the reef: scales the map.")] = None,
    depth_model: Annotated[Optional[str], typer.Option(rich_help_panel="Models", help="Depth/pose model: manifest name or .onnx path.")] = None,
    segment_model: Annotated[Optional[str], typer.Option(rich_help_panel="Models", help="Segmentation model: manifest name or .onnx path.")] = None,
    refine: Annotated[Optional[bool], typer.Option("--refine/--no-refine", rich_help_panel="Tracking and fusion", help="Polish poses by photometric alignment (default: on).")] = None,
    sweep: Annotated[Optional[float], typer.Option(rich_help_panel="Tracking and fusion", help="Refine each fused frame's depth against the frames this many seconds before and after it; 0: off (default 0.53, paper preset 0).")] = None,
    flip: Annotated[Optional[bool], typer.Option("--flip/--no-flip", rich_help_panel="Models", help="Average each segmentation with the mirrored frame's (default: on in balanced).")] = None,
    seg_zoom: Annotated[Optional[float], typer.Option(rich_help_panel="Models", help="Segment in tiles of 1/Z of the frame (1: one tile; overrides the preset's patches).")] = None,
    device: Annotated[str, typer.Option(rich_help_panel="Performance", help="auto, cpu or cuda.")] = "auto",
    threads: Annotated[Optional[int], typer.Option(rich_help_panel="Performance", help="CPU threads for the networks (default: all cores); depth-pose and segmentation run side by side on half each.")] = None,
    fp32: Annotated[bool, typer.Option("--fp32", rich_help_panel="Performance", help="Run the segmentation net's float graph on the CPU too (default: its int8 copy where the model ships one: faster, nearly the same answers).")] = False,
    mosaic: Annotated[Optional[bool], typer.Option("--mosaic/--no-mosaic", rich_help_panel="Outputs", help="Also write the orthomosaic at the video's resolution (reef.mosaic.tif, for TagLab; a second pass over the video).")] = None,
    mosaic_px: Annotated[Optional[float], typer.Option(rich_help_panel="Outputs", help="Mosaic pixel size in the map's units (default: the video's ground sample distance).")] = None,
    view_points: Annotated[Optional[int], typer.Option(rich_help_panel="Outputs", help=f"At most this many points in the report's 3D view (default {VIEW_POINTS}; fewer: a smaller report).")] = None,
    resume: Annotated[bool, typer.Option(rich_help_panel="Outputs", help="Checkpoint the map as it goes (in OUT's .resume/ folder) and continue from the checkpoint a killed run of the same map left; the map is the one an uninterrupted run makes.")] = False,
    checkpoint_every: Annotated[float, typer.Option(rich_help_panel="Outputs", help="With --resume: seconds of video between checkpoints (a kill costs at most this much mapping).")] = 120.0,
    force: Annotated[bool, typer.Option(rich_help_panel="Outputs", help="Overwrite existing outputs (an earlier map's outputs this run does not write go too; with --resume: start over from a checkpoint of other inputs or settings).")] = False,
) -> None:
    """Turn a dive video into a semantic 3D point cloud (PLY, LAZ), maps (GeoTIFF, orthomosaic), cover, a
    TagLab project, a report and a run record."""
    with user_errors():
        from .config import preset as get_preset
        from .config import with_overrides
        from .errors import InputError
        from .pipeline import run

        if sweep is not None and sweep < 0:
            raise InputError(f"--sweep {sweep:g} is not a time", "give seconds >= 0 (0 turns the depth sweep off)")
        _check_checkpoint_every(resume, checkpoint_every)
        cfg = with_overrides(get_preset(preset), **{
            "video.start": start, "video.end": end, "video.camera": camera, "depth.rate_fps": rate,
            "depth.refine": refine, "depth.sweep_baseline_s": sweep, "segment.flip": flip, "segment.zoom": seg_zoom,
            "fusion.voxel": voxel, "scale.factor": scale, "scale.transect_length_m": transect_length,
            "scale.marker_size_m": markers, "depth.model": depth_model, "segment.model": segment_model,
            "ortho.mosaic": mosaic, "ortho.mosaic_px": mosaic_px, "device": device, "threads": threads,
            "view_points": view_points, "segment.int8": False if fp32 else None})
        import warnings

        with warnings.catch_warnings(record=True) as caught, progress_bars() as progress:
            warnings.simplefilter("always", RuntimeWarning)
            result = run(cfg, videos, out, force=force, progress=progress,
                         checkpoint_every_s=checkpoint_every if resume else None)
        for w in caught:
            if issubclass(w.category, RuntimeWarning) and "CUDA" in str(w.message):
                console.print(f"[yellow]warning:[/] {w.message}", highlight=False)
        r = result.record
        console.print(f"wrote {result.paths['ply']} ({r.points:,} points, {r.units}), "
                      f"{r.frames.with_pose} poses, {r.realtime_factor:.2f}x real time", highlight=False)
        for kind, m in r.models.items():
            console.print(f"{kind} model: {Path(m.path).stem} ({m.domain} footage, {m.precision}) — {_clip(m.trained_on, 110)}",
                          highlight=False)
        _print_cover(r)
        for w in r.warnings:
            console.print(f"[yellow]warning:[/] {escape(printable(w))}", highlight=False)


@app.command("batch")
def batch(
    out: Annotated[Path, typer.Option("--out", "-o", help="The survey folder: each dive maps into OUT/<dive>/, the survey's tables beside them.")],
    inputs: Annotated[Optional[list[Path]], typer.Argument(help="Video files or folders of them; GoPro chapters (GX01NNNN, GX02NNNN, ...) are grouped into recordings.")] = None,
    dives: Annotated[Optional[Path], typer.Option(help="A dives.csv (dive,files[,site,transect,date,scale]; files separated by ;) instead of grouping by name; INPUTS are then not needed.")] = None,
    preset: Annotated[str, typer.Option(help="fast, balanced or paper.")] = "balanced",
    camera: Annotated[Optional[str], typer.Option(help="Camera profile name or FILE.json.")] = None,
    markers: Annotated[Optional[float], typer.Option(help="Side (m) of the ArUco markers on the reef: scales each map.")] = None,
    transect_length: Annotated[Optional[float], typer.Option(help="Metres of transect tape in view: scales each map.")] = None,
    depth_model: Annotated[Optional[str], typer.Option(help="Depth/pose model: manifest name or .onnx path.")] = None,
    segment_model: Annotated[Optional[str], typer.Option(help="Segmentation model: manifest name or .onnx path.")] = None,
    mosaic: Annotated[Optional[bool], typer.Option("--mosaic/--no-mosaic", help="Also write each dive's orthomosaic.")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads for the networks (default: all cores).")] = None,
    fp32: Annotated[bool, typer.Option("--fp32", help="Run the segmentation net's float graph on the CPU too (default: its int8 copy where the model ships one).")] = False,
    engine: Annotated[str, typer.Option(help="local (one dive after another here) or ray (each dive a Ray task; pip install 'reeffield[ray]').")] = "local",
    address: Annotated[Optional[str], typer.Option(help="With --engine ray: the cluster's address (default: start a local one).")] = None,
    cpus_per_dive: Annotated[int, typer.Option(help="With --engine ray: CPUs each dive's task asks for.")] = 2,
    resume: Annotated[bool, typer.Option(help="Checkpoint each map as it goes: a killed batch continues the dive it was mapping from its last checkpoint (see map --resume).")] = False,
    checkpoint_every: Annotated[float, typer.Option(help="With --resume: seconds of video between checkpoints.")] = 120.0,
    force: Annotated[bool, typer.Option(help="Map again dives whose folder holds a map made otherwise.")] = False,
) -> None:
    """Map a survey: every recording among INPUTS into OUT/<dive>/, one failure never stopping the
    others; dives already mapped with the same inputs, models and settings are skipped; writes
    survey.cover.csv (long format), survey.dives.csv and survey.report.html."""
    with user_errors():
        from .config import preset as get_preset
        from .config import with_overrides
        from .errors import InputError
        from .survey import find_videos, group_recordings, read_dives_table, run_batch

        if dives is not None:
            specs = read_dives_table(dives)
        elif inputs:
            specs = group_recordings(find_videos(inputs))
        else:
            raise InputError("nothing to map", "give video files or folders, or --dives dives.csv")
        cfg = with_overrides(get_preset(preset), **{
            "video.camera": camera, "scale.marker_size_m": markers, "scale.transect_length_m": transect_length,
            "depth.model": depth_model, "segment.model": segment_model, "ortho.mosaic": mosaic, "threads": threads,
            "segment.int8": False if fp32 else None})
        if cpus_per_dive < 1:
            raise InputError(f"--cpus-per-dive {cpus_per_dive} is not a CPU count", "give 1 or more")
        _check_checkpoint_every(resume, checkpoint_every)
        console.print(f"{len(specs)} dive(s): " + ", ".join(f"{s.name} ({len(s.files)} file{'s' * (len(s.files) > 1)})"
                                                          for s in specs), highlight=False)
        verb = "finished" if engine == "ray" else "mapping"

        with progress_bars() as progress:
            def on_dive(k, n, spec):
                console.print(f"[bold]dive {k + 1}/{n}[/] {verb}: {escape(spec.name)}", highlight=False)
                # the survey's own bar: dives done; below it the current dive's bars (on Ray: each running dive's)
                progress("survey: dives done", k + 1 if engine == "ray" else k, n)

            results = run_batch(specs, out, cfg, force=force, on_dive=on_dive, progress=progress, engine=engine,
                                address=address,
                                cpus_per_dive=cpus_per_dive, checkpoint_every_s=checkpoint_every if resume else None)
            progress("survey: dives done", len(specs), len(specs))
        for r in results:
            colour = {"done": "green", "skipped": "cyan", "failed": "red"}[r.status]
            console.print(f"[{colour}]{r.status:8}[/] {escape(r.spec.name)}" + (f": {escape(printable(r.error))}" if r.error else ""),
                          highlight=False)
        failed = sum(r.status == "failed" for r in results)
        console.print(f"wrote {out / 'survey.cover.csv'}, survey.dives.csv, survey.report.html "
                      f"({len(results) - failed} of {len(results)} dives mapped)", highlight=False)
        if failed:
            raise typer.Exit(1)


def _print_cover(record) -> None:
    """The cover of a finished map as a table on the terminal: each class over 0.5%, by group."""
    from rich.table import Table

    rows = sorted((c for c in record.cover if c["percent"] > 0), key=lambda c: -c["percent"])
    if not rows:
        return
    area = "area m²" if record.units == "metres" else "area (model units²)"
    table = Table(title="cover of the mapped area", title_justify="left", show_edge=False, pad_edge=False)
    for name, justify in (("class", "left"), ("group", "left"), ("%", "right"), (area, "right")):
        table.add_column(name, justify=justify)
    shown = [c for c in rows if c["percent"] >= 0.5]
    for c in shown:
        table.add_row(escape(c["name"]), escape(c["group"]), f"{c['percent']:.1f}", f"{c['area']:.3g}")
    rest = len(rows) - len(shown)
    if rest:
        table.add_row(f"{rest} more under 0.5%", "", f"{sum(c['percent'] for c in rows[len(shown):]):.1f}", "")
    console.print(table)
    groups = ", ".join(f"{g} {p:.1f}%" for g, p in sorted(record.cover_groups.items(), key=lambda kv: -kv[1]) if p > 0)
    if groups:
        console.print(f"by group: {groups}", highlight=False)


@app.command("cover")
def cover_cmd(
    cloud: Annotated[Path, typer.Argument(help="A levelled cloud written by reeffield map (reef.ply).")],
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Cover table to write (default: next to the cloud).")] = None,
    cell: Annotated[Optional[float], typer.Option(help="Grid cell in the cloud's units x --scale (default 0.05 m when metric).")] = None,
    ignore: Annotated[Optional[str], typer.Option(help="Comma-separated class ids to leave out of cover.")] = None,
    scale: Annotated[float, typer.Option(help="Multiply the cloud by this first (model units to metres).")] = 1.0,
    units: Annotated[Optional[str], typer.Option(help="metres or model: the cloud's units where its header does not say "
                                                      "(a cloud saved again by CloudCompare loses reeffield's header).")] = None,
    top_fraction: Annotated[float, typer.Option(help="Share of each cell's highest points that vote (the paper: 0.3).")] = OrthoConfig.top_fraction,
    force: Annotated[bool, typer.Option(help="Overwrite an existing table.")] = False,
) -> None:
    """Recompute the benthic cover of a cloud with another cell size, ignore list or scale."""
    with user_errors():
        from .cover import cloud_cell, cover_from_cloud
        from .errors import InputError
        from .io.atomic import OutputLock, check_writable
        from .io.cover_csv import write_cover

        try:
            ignored = tuple(int(x) for x in ignore.split(",")) if ignore else ()
        except ValueError:
            raise InputError(f"cannot read --ignore '{ignore}'", "give class ids like 8,15") from None
        cloud_cell(cloud, cell, scale, units, top_fraction)  # the cloud's problems are named before the output's
        target = out or cloud.with_suffix(".cover.csv")
        check_writable(target, force)
        # a map writing this cloud holds its lock: its commit would replace the cloud (and its own
        # cover table) under us; a cloud in a folder we cannot write is no map's output in progress
        lock = OutputLock(cloud) if os.access(cloud.resolve().parent, os.W_OK) else nullcontext()
        with lock:
            result = cover_from_cloud(cloud, cell, ignored, scale, units, top_fraction)
            rows = result.rows
            write_cover(target, rows, result.metric)
        for r in sorted(rows, key=lambda r: -r.percent):
            typer.echo(f"{r.percent:6.2f}%  {r.name}")
        typer.echo("groups: " + ", ".join(f"{g} {p:.1f}%" for g, p in result.groups.items() if p > 0))
        console.print(f"wrote {target}", highlight=False)


@app.command("eval")
def eval_cmd(
    video: Annotated[Optional[Path], typer.Argument(help="With --points: the video the points were labelled on.")] = None,
    gt: Annotated[Optional[Path], typer.Option("--gt", help="A synthetic dive folder (reeffield synth) with gt/.")] = None,
    cloud: Annotated[Optional[Path], typer.Option("--map", help="A map of that dive (reef.ply) to judge.")] = None,
    depth_model: Annotated[Optional[str], typer.Option(help="Also judge a depth/pose model on the GT frames.")] = None,
    segment_model: Annotated[Optional[str], typer.Option(help="Judge this segmentation model (with --points: "
                                                                 "default the shipped one).")] = None,
    points: Annotated[Optional[Path], typer.Option("--points", help="Point labels on real footage: "
                      "frame,x,y,label[,confidence] on VIDEO's frames (a confidence 1-3 also splits the score by it), "
                      "or CoralNet's Name,Row,Column,Label with --images.")] = None,
    images: Annotated[Optional[Path], typer.Option(help="With CoralNet points: the folder of the images.")] = None,
    mapping: Annotated[Optional[Path], typer.Option(help="With --points: a label,target CSV renaming your labels to "
                       "Coralscapes classes or groups (sand, live_coral, hard_other, water, tape, other, unsure).")] = None,
    frames: Annotated[Optional[str], typer.Option(help="With --points: score only these frames (comma-separated), "
                                                     "e.g. those not used to choose a model.")] = None,
    preset_name: Annotated[str, typer.Option("--preset", help="With --points: segment as this preset maps.")] = "balanced",
    camera: Annotated[str, typer.Option(help="With --points: camera profile or JSON of the footage.")] = "hero10-linear-housing",
    overlay: Annotated[Optional[Path], typer.Option(help="With --points: write a PNG per frame here (points right/wrong "
                                                        "beside the predicted labels).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --overlay folder or --json file.")] = False,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write all numbers as JSON.")] = None,
    confusion: Annotated[Optional[Path], typer.Option(help="Write the confusion matrix as a PNG.")] = None,
    fp32: Annotated[bool, typer.Option("--fp32", help="Judge the segmentation net's float graph, not the int8 copy a "
                                                      "map runs on the CPU where the model ships one.")] = False,
) -> None:
    """Measure a map and/or models against ground truth: trajectory ATE/RPE, cloud-to-seabed
    distance, corridor cover, marker distances (paper Table 1), segmentation (paper Table 2), depth;
    or a segmentation model against point labels on real footage (--points)."""
    with user_errors():
        import json

        from .errors import InputError

        if json_out is not None and json_out.exists() and not force:
            raise InputError(f"{json_out} already exists", "pass --force to overwrite it")
        if points is not None:
            results = _eval_points(points, video, images, mapping, frames, segment_model or "segment", preset_name,
                                   camera, overlay, force, not fp32)
        elif gt is None:
            raise InputError("nothing to evaluate", "give --gt DIVE (with --map, --depth-model and/or --segment-model), "
                             "or --points POINTS.csv VIDEO")
        else:
            results = _eval_gt(gt, cloud, depth_model, segment_model, confusion, not fp32)
        if json_out:
            from .io.atomic import write_text_atomic

            write_text_atomic(json_out, json.dumps(results, indent=2, default=float))


def _eval_points(points, video, images, mapping, frames, model, preset_name, camera, overlay, force, int8) -> dict:
    from dataclasses import replace

    from .config import preset
    from .errors import InputError
    from .io.atomic import atomic_dir
    from .points import by_confidence, overlay_png, predict_points, read_mapping, read_points, report_lines, score

    labelled = read_points(points, images)
    if frames:
        try:
            keep = {int(v) for v in frames.split(",") if v.strip()}
        except ValueError:
            raise InputError(f"--frames {frames!r} is not a list of frame numbers", "give e.g. --frames 10,72,134") from None
        labelled = [p for p in labelled if p.source in keep]
        if not labelled:
            raise InputError(f"no labelled point is on frames {sorted(keep)}", "check --frames against the CSV")
    if video is None and images is None and isinstance(labelled[0].source, int):
        raise InputError("--points on video frames needs the video", "give it: reeffield eval --points POINTS.csv VIDEO")
    if overlay is not None and overlay.exists() and any(overlay.iterdir()) and not force:
        raise InputError(f"{overlay} already exists and is not empty", "pass --force to replace it")
    seg_cfg = replace(preset(preset_name).segment, int8=int8)
    with progress_bars() as progress:
        scored, skipped, names, kept = predict_points(labelled, model, seg_cfg, camera, video, read_mapping(mapping),
                                                      keep_frames=overlay is not None, progress=progress)
    summary = score(scored, names, skipped).summary()
    summary["by_label_confidence"] = by_confidence(scored, names)
    summary.update(model=model, precision=_precision(model, int8), preset=preset_name, points_file=str(points),
                   video=str(video) if video else None,
                   frames=sorted({s.point.source for s in scored}, key=lambda v: (isinstance(v, str), v)))
    for line in report_lines(summary):
        typer.echo(line)
    if overlay is not None:
        from .models import resolve

        table = resolve(model, "segment").classes
        with atomic_dir(overlay, force=force) as tmp:
            for f in kept:
                name = f"frame{f.source:06d}.png" if isinstance(f.source, int) else Path(f.source).stem + ".png"
                overlay_png(f, table, tmp / name)
        console.print(f"wrote {len(kept)} overlays in {overlay}", highlight=False)
    return {"points": summary}


def _precision(model: str, int8: bool) -> str:
    """"int8" or "fp32": the graph a CPU session of ``model`` runs (models.session_graph)."""
    from .models import resolve, session_graph

    return session_graph(resolve(model, "segment"), "cpu", int8)[1]


def _eval_gt(gt, cloud, depth_model, segment_model, confusion, int8=True) -> dict:
    from .errors import InputError
    from .evaluate import confusion_png, evaluate_depthpose, evaluate_map, evaluate_segmentation

    if not (cloud or depth_model or segment_model):
        raise InputError("nothing to evaluate", "give --map, --depth-model and/or --segment-model")
    results = {}
    if cloud:
        r = results["map"] = evaluate_map(cloud, gt)
        t = r["trajectory"]
        typer.echo(f"trajectory: ATE {t['ate_rmse']:.3f} m = {t['ate_percent']:.2f}% of {t['path_length']:.1f} m, "
                   f"RPE {t['rpe_trans']:.4f} m / {t['rpe_rot_deg']:.3f} deg per frame, Sim(3) scale {t['scale']:.4f}")
        a = r["alignment"]
        typer.echo(f"cloud: moved into the truth by the Sim(3) of the poses, centres and views (at "
                   f"{a['viewing_distance_m']:.2f} m, the median true depth); the centres alone would turn it "
                   f"{a['centres_alone_differ_deg']:.1f} deg")
        c = r["cloud"]
        typer.echo(f"cloud: {c['points']:,} points, distance to the true seabed median {100 * c['median_m']:.1f} cm, "
                   f"90th percentile {100 * c['p90_m']:.1f} cm")
        typer.echo(f"cover (corridor): max error {r['cover']['max_pp']:.2f} pp")
        for name, e in sorted(r["cover"]["per_class_pp"].items(), key=lambda kv: -kv[1]):
            typer.echo(f"  {name:32s} est {r['cover']['estimate'].get(name, 0):6.2f}%  "
                       f"true {r['cover']['truth'].get(name, 0):6.2f}%  |err| {e:5.2f} pp")
        if "markers" in r:
            m = r["markers"]
            typer.echo(f"markers: {m['pairs']} of {m.get('of_pairs', m['pairs'])} distances, "
                       f"MARE {m['mare_percent']:.2f}% (paper: 7.84%)")
    if segment_model:
        s = results["segmentation"] = evaluate_segmentation(segment_model, [gt], int8=int8)
        s["precision"] = _precision(segment_model, int8)
        typer.echo(f"segmentation ({s['precision']}): pixel accuracy {100 * s['pixel_accuracy']:.1f}%, "
                   f"mean class accuracy {100 * s['mean_class_accuracy']:.1f}%")
        for name, acc in s["per_class"].items():
            if acc is not None:
                typer.echo(f"  {name:32s} {100 * acc:5.1f}%  ({s['pixels'][name]:,} px)")
        if confusion:
            confusion_png(s["confusion"], s["classes"], confusion)
    if depth_model:
        d = results["depthpose"] = evaluate_depthpose(depth_model, [gt])
        r = results["depthpose_refined"] = evaluate_depthpose(depth_model, [gt], refine=True)
        typer.echo(f"depth: AbsRel {d['absrel']:.3f}, RMSE {d['rmse_m']:.3f} m, delta<1.25 {100 * d['delta1']:.1f}% "
                   f"(median-scaled); trajectory ATE {d['ate_percent_mean']:.2f}% of path (network poses), "
                   f"{r['ate_percent_mean']:.2f}% (refined)")
    return results


models_app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, invoke_without_command=True,
                         help="Installed models (shipped and added); `models add FILE.onnx` installs one.")
app.add_typer(models_app, name="models")


@models_app.callback()
def models(ctx: typer.Context) -> None:
    """List installed models: name, kind, input, classes, what they were trained on, sha256 check,
    and the available providers."""
    if ctx.invoked_subcommand is not None:
        return
    with user_errors():
        from rich.table import Table

        from .models import available_providers, int8_copy, models_dir, read_manifest, resolve, user_models_dir

        manifest = read_manifest()
        refused: list[str] = []
        table = Table(title=f"models in {models_dir()} and {user_models_dir()}")
        for col in ("name", "kind", "input", "classes / window", "trained on", "licence", "MB", "sha256"):
            table.add_column(col, no_wrap=col in ("name", "kind", "sha256"))
        for name, entry in sorted(manifest["models"].items()):
            try:
                info = resolve(name)
                detail = (f"{len(info.classes)} classes" if info.kind == "segment" else f"window {info.window}, "
                          f"{info.depth_units}")
                q = int8_copy(info)  # checked like the model: a CPU map runs it
                size = f"{info.path.stat().st_size / 1e6:.1f}" + (f" (int8 {q.stat().st_size / 1e6:.1f})" if q else "")
                table.add_row(name, info.kind, "x".join(map(str, info.input_size)), detail,
                              f"{info.domain}: {_clip(info.trained_on, 60)}",
                              str(info.metadata.get("reeffield.license", "")), size, "[green]ok[/]")
            except ReeffieldError as e:
                table.add_row(name, entry.get("kind", "?"), "", "", "", "", "", "[red]refused[/]")
                refused.append(f"{name}: {e.message}")
        Console().print(table)
        for line in refused:
            console.print(f"[red]{line}[/]", highlight=False, soft_wrap=True)
        typer.echo("providers: " + ", ".join(available_providers()))


@models_app.command("add")
def models_add(
    file: Annotated[Path, typer.Argument(help="An ONNX model that honours reeffield's contract "
                                              "(python -m export.convert writes one).")],
    name: Annotated[Optional[str], typer.Option(help="Name to use it by (default: the file's stem).")] = None,
    force: Annotated[bool, typer.Option(help="Replace an added model of that name.")] = False,
) -> None:
    """Install a converted model into your model folder (with its sha256, licence and class table),
    so `--segment-model NAME` / `--depth-model NAME` find it."""
    with user_errors():
        from .models import add_model

        e = add_model(file, name, force)
        label = Path(e["file"]).stem
        extra = f", {len(e['classes'])} classes" if "classes" in e else ""
        console.print(f"added {label} ({e['kind']}{extra}, licence {e['license']}, sha256 {e['sha256'][:12]}…) "
                      f"to {e['folder']}; use it with --{'segment' if e['kind'] == 'segment' else 'depth'}-model {label}",
                      highlight=False)


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


@app.command()
def info(video: Annotated[Path, typer.Argument(help="A video file.")]) -> None:
    """Duration, frame rate, size, codec and telemetry streams of a video."""
    with user_errors():
        from .telemetry import read_telemetry
        from .video import probe

        v = probe(video)
        typer.echo(f"{v.path.name}: {v.width}x{v.height}, {v.fps:.3f} fps, {v.frames} frames, "
                   f"{v.duration_s:.1f} s, codec {v.codec}")
        tel = read_telemetry([video], [v.duration_s])
        cam = ", ".join(x for x in (tel.camera, tel.firmware and f"firmware {tel.firmware}",
                                    tel.lens and f"lens {tel.lens}",
                                    tel.stabilization and f"stabilisation {tel.stabilization}") if x)
        typer.echo(f"camera: {cam or 'unknown'}")
        typer.echo(f"telemetry: {tel.summary()}")
        for w in tel.warnings:
            console.print(f"[yellow]warning:[/] {escape(printable(w))}", highlight=False)



@app.command()
def view(
    cloud: Annotated[Path, typer.Argument(help="A point cloud written by reeffield map (reef.ply), or any PLY with x, y, z and a class field.")],
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="The page to write (default: next to the cloud, .view.html).")] = None,
    points: Annotated[int, typer.Option(help="At most this many points (a uniform sample of the cloud).")] = VIEW_POINTS,
    force: Annotated[bool, typer.Option(help="Overwrite an existing page.")] = False,
) -> None:
    """Write the cloud's 3D view (the report's WebGL viewer) as one offline HTML page to open in a browser."""
    with user_errors():
        from .classes import CORALSCAPES, ClassTable
        from .errors import InputError
        from .io.atomic import check_writable, write_text_atomic
        from .io.ply import read_header
        from .io.viewer import cloud_sample, viewer_page, viewer_payload

        if points < 1:
            raise InputError(f"--points {points} is not a point count", "give 1 or more")
        _, _, info = read_header(cloud)
        target = out or cloud.with_suffix(".view.html")
        check_writable(target, force)
        # the cloud's own class table (names and colours) wins
        table = ClassTable.from_metadata(info["classes"]) if info["classes"] else CORALSCAPES
        write_text_atomic(target, viewer_page(viewer_payload(cloud_sample(cloud, points), table, info["units"]),
                                              cloud.name))
        console.print(f"wrote {target}: open it in a browser (no network needed)", highlight=False)


if __name__ == "__main__":
    app()
