"""Shared bench helpers: machine facts, timing, peak memory, and writing result sections."""

from __future__ import annotations

import datetime as _dt
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from reeffield.pipeline import memory_mb
from reeffield.timing import machine_description

RESULTS = Path(__file__).parent / "results"


def machine() -> str:
    return machine_description()


def rss_mb() -> float:
    """Current resident set size of this process in MiB."""
    return memory_mb("VmRSS")


def peak_rss_mb() -> float:
    """Peak resident set since the last reset_peak_rss() (VmHWM), MiB."""
    return memory_mb("VmHWM")


def reset_peak_rss() -> None:
    """Make the kernel forget this process's peak RSS (Linux: /proc/self/clear_refs, value 5)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def timed(fn, repeat: int = 5) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def median(xs) -> float:
    return statistics.median(xs)


def write_section(name: str, title: str, command: str, body: str, folder: Path = RESULTS) -> Path:
    """Write ``folder``/<name>.md (bench/results by default; lab/results for the lab's) with the
    date, machine and exact command."""
    folder.mkdir(exist_ok=True)
    path = folder / f"{name}.md"
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    text = (f"## {title}\n\n_Measured {stamp} on {machine()}._  \n_Command:_ `{command}`\n\n{body.strip()}\n")
    path.write_text(text)
    print(text)
    return path


def run_json(cmd: list[str]) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def python() -> str:
    return sys.executable


def peer_env() -> dict[str, str]:
    """The environment to start a peer (Open3D) in: this one, less the OpenMP wait policy that
    importing reeffield.tsdf set for reeffield's own kernels (a passive wait slows a peer's many
    short parallel regions; a policy the user set stays)."""
    from reeffield import tsdf

    env = dict(os.environ)
    if tsdf.WAIT_POLICY_SET_HERE:
        env.pop("OMP_WAIT_POLICY", None)
    return env
