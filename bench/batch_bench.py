"""A batch of N dives, the local engine against Ray with two workers on this machine: wall time of
the batch, wall and CPU seconds per dive, and what a season costs on k workers from the measured
per-dive cost.

    python -m bench.batch_bench                      # 4 synthetic dives, 960x540, 12 s each
    python -m bench.batch_bench --dives 6 --duration 20

Local: `reeffield batch` maps the dives one after another with all the machine's cores. Ray: the
same dives as tasks of one CPU each on a local cluster of two CPUs (two maps side by side). Writes
bench/results/batch.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import time
from pathlib import Path

from .common import write_section


def _batch(videos: Path, out: Path, extra: list[str]) -> float:
    from reeffield.cli import app

    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    try:
        app(["batch", str(videos), "--out", str(out), "--preset", "balanced", *extra], standalone_mode=False)
    except SystemExit as e:
        if e.code:
            raise
    return time.perf_counter() - t


def _per_dive(out: Path) -> list[dict]:
    rows = list(csv.DictReader((out / "survey.dives.csv").open()))
    for row in rows:
        run = json.loads((out / row["dive"] / "reef.run.json").read_text())
        row["cpu_s"], row["wall_s"], row["video_s"] = run["cpu_s"], run["wall_s"], run["video"]["window_s"]
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", type=int, default=4)
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--work", type=Path, default=Path("data/batch_bench"))
    args = ap.parse_args(argv)
    from reeffield.cli import app

    videos = args.work / "videos"
    videos.mkdir(parents=True, exist_ok=True)
    for k in range(args.dives):
        target = videos / f"GX01{4100 + k:04d}.MP4"
        if not target.exists():
            app(["synth", "--out", str(args.work / f"dive{k}"), "--seed", str(4100 + k), "--size", "960x540",
                 "--duration", f"{args.duration:g}", "--force"], standalone_mode=False)
            shutil.copy(args.work / f"dive{k}" / "dive.mp4", target)
    local_wall = _batch(videos, args.work / "local", ["--threads", str(os.cpu_count() or 2)])
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        ray_wall = _batch(videos, args.work / "ray", ["--engine", "ray", "--cpus-per-dive", "1"])
    finally:
        ray.shutdown()
    local, on_ray = _per_dive(args.work / "local"), _per_dive(args.work / "ray")
    same = (args.work / "local" / "survey.cover.csv").read_text() == (args.work / "ray" / "survey.cover.csv").read_text()
    video_s = sum(r["video_s"] for r in local)
    lines = ["| engine | batch wall s | per dive: wall s (median) | per dive: CPU s (median) | CPU s per video s | "
             "batch real-time factor |", "|---|---|---|---|---|---|"]
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    for name, wall, rows in (("local (one dive at a time, all cores)", local_wall, local),
                             ("Ray, 2 workers x 1 CPU", ray_wall, on_ray)):
        cpu = sum(r["cpu_s"] for r in rows)
        lines.append(f"| {name} | {wall:.1f} | {med([r['wall_s'] for r in rows]):.1f} | "
                     f"{med([r['cpu_s'] for r in rows]):.1f} | {cpu / video_s:.2f} | {video_s / wall:.2f}x |")
    # a season on paper, from the Ray run's CPU cost per video second
    cpu_per_video_s = sum(r["cpu_s"] for r in on_ray) / video_s
    season_cpu_h = 1000 * 30 * 60 * cpu_per_video_s / 3600
    paper = [f"| {k} workers x 2 CPUs | {season_cpu_h / (2 * k):.0f} h |" for k in (1, 4, 16, 64)]
    body = (f"{args.dives} synthetic dives of {args.duration:g} s at 960x540 (balanced preset), named as GoPro "
            f"recordings. The cover tables of both engines are {'identical' if same else 'DIFFERENT'}.\n\n"
            + "\n".join(lines) + "\n\nA season on paper: 1,000 dives of 30 minutes at the Ray run's "
            f"{cpu_per_video_s:.2f} CPU seconds per video second (these 960x540 dives; 1080p footage costs more, "
            f"bench/results/map.md) is {season_cpu_h:,.0f} CPU hours; with every worker busy (ideal scaling, "
            "copying the videos not counted):\n\n| cluster | wall time |\n|---|---|\n"
            + "\n".join(paper))
    write_section("batch", "A survey: the local engine against Ray", "python -m bench.batch_bench", body)


if __name__ == "__main__":
    main()
