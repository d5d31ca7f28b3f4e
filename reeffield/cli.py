"""The ``reeffield`` command: parse options, call the library, report progress and errors.

Every user-facing failure is a :class:`~reeffield.errors.ReeffieldError`; it becomes one red
``error:`` line and exit code 1. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from . import __version__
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


@contextmanager
def user_errors():
    """Turn a ReeffieldError into one red line and exit 1; Ctrl-C into exit 130."""
    try:
        yield
    except ReeffieldError as e:
        console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        console.print("[bold red]interrupted[/] — nothing was written", highlight=False)
        raise typer.Exit(130) from None


def progress_bar(description: str):
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), console=console,
                    transient=False)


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
    codec: Annotated[str, typer.Option(help="h264 (needs ffmpeg) or mp4v.")] = "h264",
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
        with progress_bar("rendering") as bar:
            task = bar.add_task("rendering", total=None)
            write_dive(spec, out, force=force, progress=lambda k, n: bar.update(task, completed=k, total=n))
        console.print(f"wrote {out}/dive.mp4 and its ground truth in {out}/gt", highlight=False)


if __name__ == "__main__":
    app()
