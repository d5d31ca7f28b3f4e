"""`reeffield map` at the resolutions a GoPro records: the same dive at 720p, 2.7K and 4K.

    python -m bench.resolution_bench          # writes bench/results/resolution.md
    python -m bench.resolution_bench --native-4k   # also the same dive rendered at 4K (~13 min once)

A 20 s camera-like synthetic dive (HERO10 lens, 1280x720, seed 3401) is scaled up by ffmpeg (bicubic,
libx264 at GoPro's 100 Mbit/s) to 2704x1520 and 3840x2160: the same view and the same reef at more
pixels, as the camera's higher modes give (with more detail than an upscale, which this leaves out).
Each is mapped with the balanced preset and `--markers 0.15`, and scored against the dive's truth
(worst major cover class, as bench.cover_bench). At 4K the map is also run with the shipped
segmentation net's patch as it was before 2026-12-18 (1920x1080, `export.set_patch` on a copy):
nine tiles a frame instead of one. And the marker search at 4K, in the full frame against the
frame scaled to 1920 pixels with its corners refined in the full frame (reeffield.scale.DETECT_SIDE):
time a frame and the corners' distance to the truth's projected corners. With ``--native-4k`` the
same dive (seed and parameters) is also rendered at 3840x2160, with the detail an upscale lacks, and
mapped both ways: whether tiles would see more there.

Decoding is the floor at high resolution: FFmpeg's H.264 decoder on these two cores needs about
1.6 CPU seconds a video second at 4K and 100 Mbit/s, half of what two cores have.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from reeffield.camera import Camera
from reeffield.evaluate import evaluate_map, load_truth
from reeffield.video import Dive

from .common import median, write_section
from .cover_bench import worst_major
from .map_bench import make_dive

SIZES = ((1280, 720), (2704, 1520), (3840, 2160))
BITRATE = "100M"  # GoPro's 4K and 2.7K modes record at 60-100 Mbit/s (H.264 or HEVC)
SIDE_M = 0.15
STAGES = ("decode", "depth_pose", "depth_sweep", "segmentation", "fusion", "scale")


def upscaled(dive: Path, cache: Path, size: tuple[int, int]) -> Path:
    W, H = size
    out = cache / f"res3401_{W}x{H}.mp4"
    if not out.exists():
        tmp = out.with_suffix(".tmp.mp4")
        subprocess.run(["ffmpeg", "-hide_banner", "-loglevel", "error", "-y", "-i", str(dive / "dive.mp4"), "-vf",
                        f"scale={W}:{H}:flags=bicubic", "-c:v", "libx264", "-preset", "veryfast", "-b:v", BITRATE,
                        "-maxrate", BITRATE, "-bufsize", BITRATE, str(tmp)], check=True)
        tmp.replace(out)
    return out


def map_and_score(video: Path, dive: Path, extra: list[str] = ()) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "reef.ply"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "reeffield.cli", "map", str(video), "--out", str(out), "--threads", "2",
                        "--markers", str(SIDE_M), *extra], check=True, capture_output=True)
        wall = time.perf_counter() - t0
        run = json.loads(out.with_suffix(".run.json").read_text())
        ev = evaluate_map(out, dive, top_fraction=run["config"]["ortho"]["top_fraction"])
    return {"wall": wall, "window": run["video"]["window_s"], "stages": run["timings_s"],
            "worst": worst_major(ev), "scale": run["scale"]["factor"]}


def old_patch_model(tmp: Path) -> Path:
    from export.set_patch import set_patch
    from reeffield.models import resolve

    copy = tmp / "segment_1920x1080.onnx"
    shutil.copy(resolve("segment", "segment").path, copy)
    set_patch(copy, (1920, 1080))
    return copy


def marker_search(video: Path, dive: Path, up: float) -> dict:
    """Per search (full frame, scaled): sightings, corner error in pixels of the 720p original
    (median, 90th percentile) against the true corners projected with the true poses, ms a frame."""
    from reeffield import scale

    truth = load_truth(dive)
    cam = Camera.from_json(dive / "gt/intrinsics.json")
    markers = {m["id"]: np.array(m["corners"]) for m in json.loads((dive / "gt/markers.json").read_text())["markers"]}
    det = scale.MarkerDetector(cam, cam)
    res = {name: {"errors": [], "seen": 0, "ms": []} for name in ("full frame", "scaled")}
    for f in Dive.open([video]).frames(step=12):  # on the GT frames (every 3rd)
        Tinv = np.linalg.inv(truth["poses"][f.index])
        gray = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY)
        for name, side in (("full frame", max(gray.shape)), ("scaled", scale.DETECT_SIDE)):
            t = time.perf_counter()
            corners, ids = det.detect(gray, side)
            res[name]["ms"].append(1000 * (time.perf_counter() - t))
            for c, i in zip(corners, [] if ids is None else ids.ravel()):
                X = markers[int(i)]
                uv = (cam.project(X @ Tinv[:3, :3].T + Tinv[:3, 3]) + 0.5) * up - 0.5
                d = np.linalg.norm(c.reshape(4, 2)[:, None] - uv[None], axis=2).min(1)
                res[name]["errors"] += list(d / up)
                res[name]["seen"] += 1
    return {k: {"seen": v["seen"], "median": float(np.median(v["errors"])), "p90": float(np.percentile(v["errors"], 90)),
                "ms": median(v["ms"])} for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path("bench/.cache"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--native-4k", action="store_true", help="also render the dive at 4K and map it both ways")
    args = ap.parse_args()
    if shutil.which("ffmpeg") is None:
        sys.exit("error: this benchmark needs ffmpeg (Debian: apt install ffmpeg)")
    scene = ["--seed", "3401", "--duration", "20", "--lens", "hero10", "--altitude", "2.4", "--pitch", "-30"]
    dive = make_dive(args.cache, "res3401", [*scene, "--size", "1280x720", "--gt-every", "3"])
    # (video, its truth, its label in the table)
    inputs = [(dive / "dive.mp4" if size == SIZES[0] else upscaled(dive, args.cache, size), dive, f"{size[0]}x{size[1]}")
              for size in SIZES]
    if args.native_4k:
        # GT frames at 4K would take GBs; the cover, cloud and trajectory need none
        native = make_dive(args.cache, "res3401_native4k", [*scene, "--size", "3840x2160", "--gt-every", "300"])
        inputs.append((native / "dive.mp4", native, "3840x2160 rendered"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        old = old_patch_model(Path(tmp))
        for video, truth, name in inputs:
            variants = [("shipped", [])]
            if name.startswith("3840x2160"):
                variants.append(("segment patch 1920x1080 (before 2026-12-18)", ["--segment-model", str(old)]))
            for label, extra in variants:
                runs = [map_and_score(video, truth, extra) for _ in range(args.repeat)]
                rows.append((name, label, runs))
                print(name, label, [f"{r['window'] / r['wall']:.2f}x" for r in runs], flush=True)
        search = marker_search(upscaled(dive, args.cache, SIZES[-1]), dive, SIZES[-1][0] / SIZES[0][0])
    lines = ["| video | segmentation | real-time factor | " + " | ".join(STAGES) + " | worst major class | marker scale |",
             "|---|---|---|" + "---|" * len(STAGES) + "---|---|"]
    for name, label, runs in rows:
        window = runs[0]["window"]
        stage = {s: median([r["stages"].get(s, 0.0) for r in runs]) for s in STAGES}
        cls, err = runs[0]["worst"]
        lines.append(f"| {name} | {label} | **{window / median([r['wall'] for r in runs]):.2f}x** | "
                     + " | ".join(f"{v:.1f} s" for v in stage.values())
                     + f" | {err:.2f} pp ({cls}) | {runs[0]['scale']:.4f} |")
    lines += ["", "Marker search in the 4K frames (every 12th frame, true corners projected with the true poses; "
              "errors in pixels of the 720p original):", "",
              "| search | sightings | corner error, median | 90th percentile | ms a frame |", "|---|---|---|---|---|"]
    for name, s in search.items():
        lines.append(f"| {name} | {s['seen']} | {s['median']:.3f} px | {s['p90']:.3f} px | {s['ms']:.1f} |")
    body = ("The same 20 s dive (synthetic, HERO10 lens, seed 3401) at three resolutions, mapped by `reeffield map "
            f"--threads 2 --markers {SIDE_M}` (balanced preset, shipped models); real-time factor = video seconds / "
            f"wall seconds of the whole command, median of {args.repeat}; stage columns: seconds of the main thread "
            "in each stage (decoding and segmentation run in threads of their own, so theirs is the time the main "
            "thread waited for them). The larger videos are ffmpeg upscales at 100 Mbit/s"
            + ("; \"rendered\": the same dive rendered at 4K (`--native-4k`)" if args.native_4k else "") + ".\n\n" + "\n".join(lines))
    write_section("resolution", "`reeffield map` at 720p, 2.7K and 4K",
                  "python -m bench.resolution_bench" + (" --native-4k" if args.native_4k else ""), body)


if __name__ == "__main__":
    main()
