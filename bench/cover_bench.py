"""Cover and cloud accuracy of `reeffield map` with the shipped models on synthetic dives never used
for training: the worst major-class cover error for several ortho vote fractions, and the cloud's
distance to the true seabed.

    python -m bench.cover_bench                       # writes bench/results/cover.md
    python -m bench.cover_bench --src /tmp/old --no-write       # maps by an older checkout
    python -m bench.cover_bench --roles validation --no-write --map-args "--seg-zoom 1.9"  # a candidate

Dives: validation 2100-2111 (`python -m export.make_dataset --camera-val`), test 3001-3003
(`python -m export.make_dataset --test`) and 3004-3005 (filmed 10-20 degrees down; `--test-oblique`),
and the bench dives 3101-3102 (made here when missing, as bench.colmap_bench makes them). Choices
are made on the validation dives and checked on the others. `--roles check`: 2112-2117 (`python -m
export.make_dataset --camera-check`), drawn as the validation dives were, for a candidate found by
looking at them; not among the default roles, so bench/results/cover.md keeps its dives.

``--src DIR`` maps with the reeffield of another checkout (e.g. a `git worktree` of an older
commit), evaluated by this one, so a change is measured against its parent on the same dives.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

from export.make_dataset import CAMERA_CHECK_SEEDS, CAMERA_VAL_SEEDS
from reeffield.evaluate import evaluate_map

from .colmap_bench import DIVES as BENCH_DIVES, MAJOR_PERCENT, make_dive
from .common import write_section

TOPS = (0.3, 0.5, 0.7, 1.0)
SYNTH = [("validation", Path("data/synth/val_camera") / f"dive{s}") for s in CAMERA_VAL_SEEDS] + \
        [("test", Path("data/synth/test") / f"dive{s}") for s in (3001, 3002, 3003)] + \
        [("test", Path("data/synth/test_oblique") / f"dive{s}") for s in (3004, 3005)] + \
        [("check", Path("data/synth/val_check") / f"dive{s}") for s in CAMERA_CHECK_SEEDS]


def map_dive(dive: Path, out: Path, src: Path, preset: str, extra: list[str] = ()) -> dict:
    side = json.loads((dive / "gt/markers.json").read_text())["side_m"]
    env = dict(os.environ, PYTHONPATH=str(src))
    subprocess.run([sys.executable, "-m", "reeffield.cli", "map", str((dive / "dive.mp4").resolve()), "--out",
                    str(out), "--preset", preset, "--threads", "2", "--markers", str(side), *extra],
                   check=True, capture_output=True, cwd=src, env=env)
    return json.loads(out.with_suffix(".run.json").read_text())


def worst_major(ev: dict) -> tuple[str, float]:
    c = ev["cover"]
    major = {n: e for n, e in c["per_class_pp"].items() if c["truth"].get(n, 0.0) >= MAJOR_PERCENT}
    name = max(major, key=major.get)
    return name, major[name]


def measure(dives: list[tuple[str, Path]], src: Path, preset: str, extra: list[str] = ()) -> list[dict]:
    rows = []
    for role, dive in dives:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "reef.ply"
            run = map_dive(dive, out, src, preset, extra)
            used = run["config"]["ortho"]["top_fraction"]
            evs = {top: evaluate_map(out, dive, top_fraction=top) for top in sorted({*TOPS, used})}
            # the same map moved by the Sim(3) of the camera centres alone: how much the registration decides
            centres = evaluate_map(out, dive, top_fraction=used, views=False)
        ev = evs[used]  # trajectory and cloud do not depend on the vote
        per_top = {top: worst_major(e) for top, e in evs.items()}
        rows.append({"role": role, "dive": dive.name, "cloud_cm": 100 * ev["cloud"]["median_m"],
                     "ate": ev["trajectory"]["ate_percent"], "used": used, "per_top": per_top,
                     "centres": worst_major(centres), "centres_cloud_cm": 100 * centres["cloud"]["median_m"]})
        print(rows[-1], flush=True)
    return rows


def table(rows: list[dict]) -> str:
    head = ("| dive | role | ATE | cloud to true seabed, median | "
            + " | ".join(f"worst major class, top {t:g}" for t in TOPS) + " | at the preset's own fraction | "
            "registered by the camera centres alone: cloud, worst major class |")
    lines = [head, "|" + "---|" * (6 + len(TOPS))]
    for r in rows:
        cells = [f"{r['per_top'][t][1]:.1f} pp" for t in TOPS]
        name, pp = r["per_top"][r["used"]]
        lines.append(f"| {r['dive']} | {r['role']} | {r['ate']:.2f}% | {r['cloud_cm']:.1f} cm | " + " | ".join(cells)
                     + f" | **{pp:.1f} pp** ({name}, top {r['used']:g}) | {r['centres_cloud_cm']:.1f} cm, "
                     f"{r['centres'][1]:.1f} pp ({r['centres'][0]}) |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", type=Path, default=Path.cwd(), help="checkout whose reeffield makes the maps")
    ap.add_argument("--preset", default="balanced")
    ap.add_argument("--cache", type=Path, default=Path("bench/.cache"))
    ap.add_argument("--label", default="")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--roles", default="validation,test,bench",
                    help="which dives: validation (to choose with), test, bench, check (2112-2117, kept out of "
                         "choices made on the validation dives; comma-separated)")
    ap.add_argument("--map-args", default="", help="more `reeffield map` options, e.g. '--seg-zoom 1.9' (a candidate)")
    ap.add_argument("--name", default="cover",
                    help="results section (bench/results/NAME.md): another name keeps the default table, e.g. for a "
                         "side-by-side on the dives one machine has")
    args = ap.parse_args()
    roles = set(args.roles.split(","))
    synth = [(role, d) for role, d in SYNTH if role in roles]
    dives = [(role, d) for role, d in synth if (d / "scene.json").exists()]
    missing = [str(d) for _, d in synth if not (d / "scene.json").exists()]
    if missing:
        print(f"skipping dives not rendered here: {', '.join(missing)}", flush=True)
    args.cache.mkdir(parents=True, exist_ok=True)
    if "bench" in roles:
        dives += [("bench", make_dive(args.cache, seed, pitch, alt, 20.0, "960x540")) for seed, pitch, alt in BENCH_DIVES]
    rows = measure(dives, args.src.resolve(), args.preset, args.map_args.split())
    body = table(rows)
    print(body)
    if args.no_write:
        return
    more = f" {args.map_args}" if args.map_args else ""
    text = (f"`reeffield map --preset {args.preset} --markers 0.15{more}` with the shipped models, then `reeffield eval` "
            "arithmetic: the cloud moved into the truth by the Sim(3) of the camera poses (centres, and points "
            "the median true depth along each optical axis: centres alone leave the roll about a straight "
            "transect free) against the true seabed, corridor cover from the 5 cm ortho grid "
            f"against gt/cover.csv; the worst error over classes with >= {MAJOR_PERCENT:g}% true cover (issue goal: "
            "5 points), re-voted with several fractions of each cell's highest points (the paper: 0.3). "
            f"{args.label}\n\n" + body)
    command = "python -m bench.cover_bench" + "".join(
        f" --{k.replace('_', '-')} {shlex.quote(str(v))}" for k, v in
        (("src", args.src), ("preset", args.preset), ("roles", args.roles), ("map_args", args.map_args),
         ("label", args.label), ("name", args.name))
        if v != ap.get_default(k))
    title = "Cover and cloud accuracy with the shipped models" + ("" if args.name == "cover" else f": {args.name}")
    write_section(args.name, title, command, text)


if __name__ == "__main__":
    main()
