"""`reeffield map` end to end: video-seconds per wall-second, per stage and per preset, on a 60 s
synthetic 1080p30 dive with the shipped models; and the scale run (a 20-minute dive, memory over
time).

    python -m bench.map_bench                 # writes bench/results/map.md
    python -m bench.map_bench --scale         # writes bench/results/scale.md

Goal (issue 4): the default preset at >= 1.0x real time on 2 CPU cores; the 20-minute dive fuses
with peak RSS under 2 GB and RSS flat after the first minutes.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import median, write_section

PRESETS = "fast,balanced,paper"
STAGES = ("decode", "depth_pose", "depth_sweep", "segmentation", "fusion", "levelling", "writing", "ortho")


def make_dive(cache: Path, name: str, args: list[str]) -> Path:
    out = cache / name
    if not (out / "scene.json").exists():
        subprocess.run([sys.executable, "-m", "reeffield.cli", "synth", "--out", str(out), *args], check=True,
                       capture_output=True)
    return out


def map_once(video: Path, preset: str, threads: int = 2, segment_model: str = "segment",
             depth_model: str = "depthpose") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "reef.ply"
        wall, cpu = timed_run([sys.executable, "-m", "reeffield.cli", "map", str(video), "--out", str(out), "--preset",
                               preset, "--threads", str(threads), "--segment-model", segment_model,
                               "--depth-model", depth_model])
        run = json.loads(out.with_suffix(".run.json").read_text())
    run["command_wall_s"] = wall
    run["command_cpu_s"] = cpu
    return run


def timed_run(cmd: list[str]) -> tuple[float, float]:
    """Run ``cmd`` to its end (raising if it fails); its wall seconds and the CPU seconds (user +
    system, all its threads and children) it took. Against the cores' wall seconds the CPU seconds
    say whether a run was short of cores or left them idle; on a shared host both grow with the
    host's load (a core that shares its caches and its sibling thread runs the same work slower)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def realtime(args) -> None:
    dive = make_dive(args.cache, "map60", ["--seed", "3201", "--size", "1920x1080", "--duration", "60",
                                            "--gt-every", "300"])
    video = dive / "dive.mp4"
    rows = []
    segs, depths = args.segment_models.split(","), args.depth_models.split(",")
    models = [(s, d) for s in segs for d in depths]
    for preset in args.presets.split(","):
        for s, d in models * args.warmup:  # untimed: numba's cache and the page cache warm for each alike
            map_once(video, preset, segment_model=s, depth_model=d)
        # the models of one preset alternate run by run, so a noisy machine slows each alike
        runs = {m: [] for m in models}
        for _ in range(args.repeat):
            for m in models:
                runs[m].append(map_once(video, preset, segment_model=m[0], depth_model=m[1]))
        for m in models:
            window = runs[m][0]["video"]["window_s"]
            walls = [r["command_wall_s"] for r in runs[m]]
            cpus = [r["command_cpu_s"] for r in runs[m]]
            stage = {s: median([r["timings_s"].get(s, 0.0) for r in runs[m]]) for s in STAGES}
            rows.append((preset if len(models) == 1 else f"{preset}, {model_label(runs[m][0], m, segs, depths)}",
                         window, median(walls), median(cpus), stage, runs[m][0]))
    lines = ["| preset | depth fps | wall s (command) | real-time factor | CPU s per video s | " + " | ".join(STAGES) + " |",
             "|---|---|---|---|---|" + "---|" * len(STAGES)]
    for preset, window, wall, cpu, stage, run in rows:
        per_stage = " | ".join(f"{window / v:.1f}x" if v > 0 else "—" for v in stage.values())
        lines.append(f"| {preset} | {run['video']['fps'] / run['frame_step']:.1f} | {wall:.1f} | **{window / wall:.2f}x** | "
                     f"{cpu / window:.2f} | {per_stage} |")
    body = (f"A {rows[0][1]:.0f} s synthetic dive at 1920x1080, 30 fps (H.264), mapped by `reeffield map --preset P "
            "--threads 2` with the shipped models; real-time factor = video seconds / wall seconds of the whole "
            "command (start-up included), median of "
            f"{args.repeat}. CPU s per video s: the command's user + system CPU seconds (all threads) per second of "
            "video, median: what this run asked of the cores (at 2.0 or more, two cores cannot keep up with the "
            "video; the real-time factor times it, over 2, is the share of the two cores' time the map kept "
            "busy). Per stage: video seconds per second spent in that stage (higher is faster); decoding and "
            "segmentation run in threads of their own, so theirs is the time the main thread waited for them.\n\n"
            + "\n".join(lines))
    if models == [("segment", "depthpose")] and args.presets == PRESETS and args.name == "map_models":
        write_section("map", "`reeffield map` real-time factor per preset and stage", "python -m bench.map_bench", body)
    else:
        command = (f"python -m bench.map_bench --presets {args.presets} --segment-models {args.segment_models}"
                   + (f" --depth-models {args.depth_models}" if args.depth_models != "depthpose" else "")
                   + (f" --repeat {args.repeat}" if args.repeat != 2 else "")
                   + (f" --warmup {args.warmup}" if args.warmup else "")
                   + (f" --name {args.name}" if args.name != "map_models" else ""))
        title = "`reeffield map` with other models, side by side" if len(models) > 1 else \
            f"`reeffield map` real-time factor ({args.presets})"
        write_section(args.name, title, command, body)


def model_label(run: dict, model: tuple[str, str], segs: list[str], depths: list[str]) -> str:
    """How a row names its models: the one the runs differ in (both when both vary); a file by its path
    (many candidates are runs/NAME/cand.onnx), an installed model by its name."""
    def name(m: str) -> str:
        return m if m.endswith(".onnx") else Path(m).stem

    parts = []
    if len(segs) > 1 or len(depths) == 1:
        parts.append(f"{name(model[0])} ({run['models']['segment'].get('precision', 'fp32')})")  # the graph the CPU ran
    if len(depths) > 1:
        parts.append(f"depth {name(model[1])}")
    return ", ".join(parts)


def scale(args) -> None:
    dive = make_dive(args.cache, "scale20", ["--seed", "3301", "--size", "320x180", "--duration", "1200",
                                              "--gt-every", "100000", "--markers", "0"])
    run = map_once(dive / "dive.mp4", "balanced")
    tl = run["memory_mb"]["timeline"]
    after = [m for t, m in tl if t >= 180]
    body = (f"A 20-minute synthetic dive (320x180, 30 fps) through `reeffield map --preset balanced`: "
            f"peak RSS **{run['memory_mb']['peak']:.0f} MiB** (goal < 2048), RSS from minute 3 to the end "
            f"{min(after):.0f}–{max(after):.0f} MiB; {run['frames']['with_pose']} poses, {run['points']:,} points, "
            f"{run['realtime_factor']:.2f}x real time.\n\n| minute | " +
            " | ".join(f"{t / 60:.0f}" for t, _ in tl[::12]) + " |\n|---|" + "---|" * len(tl[::12]) +
            "\n| RSS MiB | " + " | ".join(f"{m:.0f}" for _, m in tl[::12]) + " |")
    write_section("scale", "A 20-minute dive: bounded memory", "python -m bench.map_bench --scale", body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("bench/.cache"))
    ap.add_argument("--scale", action="store_true")
    ap.add_argument("--presets", default=PRESETS, help="comma-separated presets to time")
    ap.add_argument("--segment-models", default="segment",
                    help="comma-separated segmentation models (names or .onnx), each timed on each preset, interleaved")
    ap.add_argument("--depth-models", default="depthpose",
                    help="comma-separated depth-pose models, likewise (every segmentation model with every one)")
    ap.add_argument("--warmup", type=int, default=0, help="untimed runs of each model pair first")
    ap.add_argument("--name", default="map_models",
                    help="the results file of a side-by-side run (bench/results/NAME.md)")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    scale(args) if args.scale else realtime(args)


if __name__ == "__main__":
    main()
