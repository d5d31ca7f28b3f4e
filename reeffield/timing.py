"""Seconds per stage of a run (what `reef.run.json`'s `timings_s` reports)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field


@dataclass
class StageTimer:
    seconds: dict = field(default_factory=lambda: {k: 0.0 for k in
                                                   ("decode", "depth_pose", "depth_sweep", "segmentation", "fusion",
                                                    "scale", "levelling",
                                                    "writing", "ortho")})

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - t
