"""Seconds per stage of a run (what `reef.run.json`'s `timings_s` reports), and the machine it ran on."""

from __future__ import annotations

import os
import platform
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path


def machine_description() -> str:
    """The CPU's model name, core count, Python and OS: what a timing is only true of."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"


@dataclass
class StageTimer:
    seconds: dict = field(default_factory=lambda: {k: 0.0 for k in
                                                   ("decode", "depth_pose", "depth_sweep", "segmentation", "fusion",
                                                    "scale", "levelling",
                                                    "writing", "ortho", "mosaic")})

    # the process's CPU seconds when the run began (all its threads): what a map costs a machine
    cpu_start: float = field(default_factory=time.process_time)

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - t
