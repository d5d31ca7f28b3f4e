"""reeffield vs COLMAP (pycolmap: SIFT, sequential matching, incremental mapping) on the same frames
of synthetic dives: % of frames registered, ATE (% of path, after Sim(3)), wall time.

    python -m bench.colmap_bench                 # writes bench/results/colmap.md

COLMAP gets every advantage we can give it: the true camera model and intrinsics (RADIAL, shared),
exactly the frames reeffield's default preset tracks (7.5 fps), 2 CPU threads like reeffield.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from reeffield import metrics as M

from .common import write_section

DIVES = [(3101, -25.0, 2.0), (3102, -35.0, 3.0)]  # seed, pitch, altitude — never used for training
MAJOR_PERCENT = 5.0  # a "major" class covers at least this much of the true corridor


def make_dive(folder: Path, seed: int, pitch: float, altitude: float, seconds: float, size: str) -> Path:
    out = folder / f"dive{seed}"
    if not (out / "scene.json").exists():
        subprocess.run([sys.executable, "-m", "reeffield.cli", "synth", "--out", str(out), "--seed", str(seed),
                        "--size", size, "--duration", str(seconds), "--pitch", str(pitch), "--altitude", str(altitude),
                        "--gt-every", "30"], check=True, capture_output=True)
    return out


def frames_for_colmap(dive: Path, step: int, folder: Path) -> list[tuple[str, int]]:
    folder.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(dive / "dive.mp4"))
    names, k = [], 0
    while cap.grab():
        if k % step == 0:
            _, bgr = cap.retrieve()
            name = f"{k:06d}.png"
            cv2.imwrite(str(folder / name), bgr)
            names.append((name, k))
        k += 1
    return names


def run_colmap(dive: Path, step: int, work: Path) -> dict:
    import pycolmap

    images = work / "images"
    names = frames_for_colmap(dive, step, images)
    cam = json.loads((dive / "gt/intrinsics.json").read_text())
    db = work / "db.db"
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "RADIAL"
    # COLMAP's RADIAL: f, cx, cy, k1, k2 with pixel corners at integers (+0.5 from OpenCV's)
    reader.camera_params = f"{cam['fx']},{cam['cx'] + 0.5},{cam['cy'] + 0.5},{cam['k1']},{cam['k2']}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 10
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 2
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = False
    recs = pycolmap.incremental_mapping(db, images, work / "sparse", options=opts)
    wall = time.perf_counter() - t0
    best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    result = {"frames": len(names), "registered": best.num_reg_images() if best else 0, "wall_s": wall,
              "models": len(recs)}
    if best is not None and best.num_reg_images() >= 3:
        t_gt, gt = _truth(dive)
        est, ref = [], []
        index = {n: k for n, k in names}
        for img in best.images.values():
            k = index[img.name]
            T = np.eye(4)
            cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
            T[:3, :4] = cfw.matrix()
            est.append(np.linalg.inv(T))
            ref.append(gt[k])
        err = M.trajectory_error(np.stack(ref), np.stack(est))
        result.update(ate_percent=err.ate_percent, ate_m=err.ate_rmse)
    return result


def _truth(dive: Path):
    from reeffield.io.trajectory import read_tum

    return read_tum(dive / "gt/trajectory.txt")


def run_reeffield(dive: Path, work: Path, preset: str = "balanced") -> dict:
    from reeffield.evaluate import evaluate_map

    out = work / "reef.ply"
    side = json.loads((dive / "gt/markers.json").read_text())["side_m"]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "reeffield.cli", "map", str(dive / "dive.mp4"), "--out", str(out),
                    "--preset", preset, "--threads", "2", "--markers", str(side)], check=True, capture_output=True)
    wall = time.perf_counter() - t0
    run = json.loads(out.with_suffix(".run.json").read_text())
    ev = evaluate_map(out, dive)
    truth = ev["cover"]["truth"]
    major = {n: e for n, e in ev["cover"]["per_class_pp"].items() if truth.get(n, 0.0) >= MAJOR_PERCENT}
    worst = max(major, key=major.get) if major else None  # a dive without a class that large
    return {"frames": run["frames"]["expected"], "registered": run["frames"]["with_pose"], "wall_s": wall,
            "ate_percent": ev["trajectory"]["ate_percent"], "ate_m": ev["trajectory"]["ate_rmse"],
            "step": run["frame_step"], "markers": ev.get("markers", {"pairs": 0, "mare_percent": float("nan")}),
            "cover_worst": (worst or "none", major.get(worst, float("nan"))), "cloud_median_m": ev["cloud"]["median_m"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--cache", type=Path, default=Path("bench/.cache"))
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed, pitch, alt in DIVES:
        dive = make_dive(args.cache, seed, pitch, alt, args.seconds, args.size)
        with tempfile.TemporaryDirectory() as tmp:
            ours = run_reeffield(dive, Path(tmp))
        with tempfile.TemporaryDirectory() as tmp:
            peer = run_colmap(dive, ours["step"], Path(tmp))
        rows.append((seed, pitch, alt, ours, peer))
    lines = ["| dive (seed, pitch, altitude) | frames | reeffield registered | COLMAP registered | reeffield ATE | "
             "COLMAP ATE | reeffield wall s | COLMAP wall s | speed-up |", "|---|---|---|---|---|---|---|---|---|"]
    quality = ["| dive | marker pairs seen | marker MARE (paper: 7.84%) | max marker error | cloud to true seabed, "
               "median | worst major-class cover error |", "|---|---|---|---|---|---|"]
    for seed, pitch, alt, o, p in rows:
        mk, (cls, pp) = o["markers"], o["cover_worst"]
        quality.append(f"| {seed} | {mk['pairs']} of {mk.get('of_pairs', 12)} | **{mk['mare_percent']:.2f}%** | "
                       f"{mk.get('max_percent', float('nan')):.2f}% | {100 * o['cloud_median_m']:.1f} cm | "
                       f"{pp:.1f} pp ({cls}) |")
    for seed, pitch, alt, o, p in rows:
        pa = f"{p['ate_percent']:.2f}%" if "ate_percent" in p else "n/a (failed)"
        lines.append(f"| {seed}, {pitch:g}°, {alt:g} m | {o['frames']} | {100 * o['registered'] / o['frames']:.0f}% | "
                     f"{100 * p['registered'] / max(p['frames'], 1):.0f}% ({p['models']} models) | {o['ate_percent']:.2f}% | "
                     f"{pa} | {o['wall_s']:.0f} | {p['wall_s']:.0f} | **{p['wall_s'] / o['wall_s']:.1f}x** |")
    body = (f"{args.seconds:g} s synthetic dives at {args.size}, 30 fps, HERO10 housing lens; both get the frames of "
            "reeffield's default preset (every 4th). COLMAP is given the true RADIAL intrinsics (not refined), "
            "SIFT on the CPU, sequential matching (overlap 10), incremental mapping, 2 threads; its ATE is over the "
            "frames it registered, in its largest model. reeffield: `reeffield map --preset balanced` with the "
            "shipped models and `--markers 0.15`, wall time of the whole command (decode, depth/pose, segmentation, fusion, "
            "ortho).\n\n" + "\n".join(lines) + "\n\nThe same reeffield maps against the truth: the paper's spatial "
            "error (mean absolute relative error of the 12 measured marker distances after scaling by "
            "mean(d̂)/mean(d)), the cloud's distance to the true seabed after registering the map by the Sim(3) of "
            "its camera poses (centres and viewing directions), and "
            f"the largest cover error over classes with >= {MAJOR_PERCENT:g}% true cover (percentage points, corridor "
            "cover from the 5 cm ortho grid).\n\n" + "\n".join(quality))
    write_section("colmap", "reeffield vs COLMAP on the same frames", "python -m bench.colmap_bench", body)


if __name__ == "__main__":
    main()
