"""What a resumable map costs and saves (issue 36, item 2): the same dive mapped plainly and with
``--resume`` (a checkpoint every ``--every`` seconds of video), alternating, medians; then a
``--resume`` run killed (SIGKILL) right after its checkpoint past the dive's middle and run again,
its outputs compared with the uninterrupted map's byte for byte (clocks and the folder's own path
taken out, as tests/test_resume.py does).

    python -m bench.resume_bench            # writes bench/results/resume.md

The dive is rendered once into data/resume_bench (720p, 40 s) and reused.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .common import median, write_section
from .same_map import comparable_outputs

def _map(video: Path, out: Path, extra: list[str]) -> tuple[float, str]:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "reeffield.cli", "-v", "map", str(video), "--out", str(out / "reef.ply"),
           "--threads", "2", *extra]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr)
    return time.perf_counter() - t, r.stderr


def _killed_and_resumed(video: Path, out: Path, every: float, kill_after_s: float) -> dict:
    """A --resume run killed after its first checkpoint at or past ``kill_after_s`` of video, then
    the resumed run: the seconds each took and where it resumed."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "reeffield.cli", "-v", "map", str(video), "--out", str(out / "reef.ply"),
           "--threads", "2", "--resume", "--checkpoint-every", str(every)]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    want = int(kill_after_s // every)  # checkpoints before the kill
    seen = 0
    for line in proc.stderr:
        if "checkpoint at" in line:
            seen += 1
            if seen >= want:
                proc.kill()
                break
    proc.wait()
    first = time.perf_counter() - t
    if (out / "reef.ply").exists():
        raise SystemExit("the map finished before it could be killed: lower --kill-at")
    lost_from = re.search(r"checkpoint at ([\d.]+) s", line).group(1)
    second, log = _map_keep(cmd)
    resumed_at = re.search(r"resuming at ([\d.]+) s", log).group(1)
    return {"killed_s": first, "resumed_s": second, "checkpoint_s": float(lost_from), "resumed_at": float(resumed_at)}


def _map_keep(cmd: list[str]) -> tuple[float, str]:
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr)
    return time.perf_counter() - t, r.stderr


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("data/resume_bench"))
    ap.add_argument("--every", type=float, default=10.0, help="seconds of video between checkpoints")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    from reeffield.cli import app

    dive = args.work / "dive"
    if not (dive / "dive.mp4").exists():
        app(["synth", "--out", str(dive), "--seed", "36", "--size", "1280x720", "--duration", "40", "--gt-every", "60",
             "--force"], standalone_mode=False)
    video = dive / "dive.mp4"
    _map(video, args.work / "warm", [])  # numba's cache and the page cache, not timed
    plain, resumable, sizes, saves = [], [], [], []
    for _ in range(args.repeat):
        plain.append(_map(video, args.work / "plain", [])[0])
        s, log = _map(video, args.work / "resumable", ["--resume", "--checkpoint-every", str(args.every)])
        resumable.append(s)
        sizes += [float(m) for m in re.findall(r"checkpoint at [\d.]+ s of the dive \(([\d.]+) MiB\)", log)]
        saves.append(len(re.findall("checkpoint at", log)))
    record = json.loads((args.work / "resumable" / "reef.run.json").read_text())
    k = _killed_and_resumed(video, args.work / "killed", args.every, 0.5 * record["video"]["window_s"])
    whole = comparable_outputs(args.work / "plain", relocated=True)
    resumed = comparable_outputs(args.work / "killed", relocated=True)
    differ = sorted(n for n in set(whole) | set(resumed) if whole.get(n) != resumed.get(n))
    video_s = record["video"]["window_s"]
    body = f"""
A {record['video']['width']}x{record['video']['height']} synthetic dive of {video_s:.0f} s (balanced preset, shipped
models, 2 threads), mapped {args.repeat} times each way, alternating; medians.

| run | wall s | ratio to the plain map | checkpoints | checkpoint size MiB (median, max) |
|---|---|---|---|---|
| plain `reeffield map` | {median(plain):.1f} | 1.00 | 0 | |
| `--resume --checkpoint-every {args.every:g}` | {median(resumable):.1f} | {median(resumable) / median(plain):.2f} | {max(saves)} | {median(sizes):.1f}, {max(sizes):.1f} |

Killed (SIGKILL) right after the checkpoint at {k['checkpoint_s']:.1f} s of video ({k['killed_s']:.1f} s into the run),
then run again: it resumed at {k['resumed_at']:.1f} s and finished in {k['resumed_s']:.1f} s
(a plain map from the start: {median(plain):.1f} s). Outputs against the uninterrupted map: {'**the same map**, every output byte for byte (clocks and the folder path taken out)' if not differ else 'differ: ' + ', '.join(differ)}.
"""
    write_section("resume", "Resumable maps: the cost of checkpoints, a kill and a resume",
                  "python -m bench.resume_bench" + (f" --every {args.every:g}" if args.every != 10 else ""), body)


if __name__ == "__main__":
    main()
