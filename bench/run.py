"""Run every benchmark and assemble bench/RESULTS.md (date, machine and command of each section).

    python -m bench.run                # all sections
    python -m bench.run --only tsdf    # one section, then reassemble
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
SECTIONS = {
    "synth": ["-m", "bench.synth_bench"],
    "tsdf": ["-m", "bench.tsdf_bench"],
    "models": ["-m", "bench.models_bench"],
    "map": ["-m", "bench.map_bench"],
    "resolution": ["-m", "bench.resolution_bench"],
    "scale": ["-m", "bench.map_bench", "--scale"],
    "colmap": ["-m", "bench.colmap_bench"],
    "cover": ["-m", "bench.cover_bench"],
    "cover_check": ["-m", "bench.cover_bench", "--roles", "check", "--name", "cover_check"],
    "real_points": ["-m", "bench.real_points"],
    "peer_models": ["-m", "bench.peer_models"],
    "fuzz": ["-m", "bench.fuzz"],
    "mosaic": ["-m", "bench.mosaic_bench"],
    "quickstart": ["-m", "bench.quickstart"],
    "batch": ["-m", "bench.batch_bench"],
    "resume": ["-m", "bench.resume_bench"],
    "peer_maps": ["-m", "bench.peer_maps"],
}
# written on demand (its default base takes hours on two cores; the command is in the file):
# adapt_curve (python -m bench.adapt_curve) and adapt_curve_shipped (its --split choose-report); real_points_selftrain, real_points_shipped, real_points_t15, map_models and
# map_balanced (bench.map_bench --presets balanced --repeat 3 --warmup 1 --name map_balanced: the goal's preset alone);
# cover_t14(_before), cover_t18, cover_t21 (side by sides with nets in runs/ or on the dives one machine had; the command in each file)
ORDER = ["synth", "tsdf", "models", "map", "map_balanced", "map_models", "resolution", "scale", "colmap",
         "cover", "cover_check", "cover_int8", "cover_t21", "cover_t18", "cover_t14", "cover_t14_before", "accuracy",
         "real_points", "real_points_shipped", "real_points_t15", "real_points_selftrain", "adapt_curve",
         "adapt_curve_shipped",
         "peer_models", "peer_maps", "fuzz", "mosaic", "quickstart", "batch", "resume"]


def assemble() -> Path:
    parts = ["# Benchmarks\n", "Every table is written by the command under its heading, with the peer (where there "
             "is one) measured side by side in the same run. Reproduce all of them with `python -m bench.run` in an "
             "environment that has the bench extras (`pip install -e '.[test,export]' -r bench/requirements.txt`). "
             "The research behind the choices (oracles, the cover-error harness, experiments) lives in `lab/`, its "
             "tables in `lab/results/`.\n"]
    for name in ORDER:
        f = HERE / "results" / f"{name}.md"
        if f.exists():
            parts.append(f.read_text())
    out = HERE / "RESULTS.md"
    out.write_text("\n".join(parts))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", nargs="*", choices=list(SECTIONS))
    args = ap.parse_args()
    for name in args.only or list(SECTIONS):
        print(f"== {name}", flush=True)
        subprocess.run([sys.executable, *SECTIONS[name]], check=True)
    print(f"wrote {assemble()}")


if __name__ == "__main__":
    main()
