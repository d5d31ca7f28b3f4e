"""What ``reeffield map`` runs at with a published peer network in one slot (issue 34, item 4): the
shipped pair, DeepReefMap v2's SfMModel as the depth-pose model, the Coralscapes SegFormer as the
segmentation model, each converted by export.convert at its published architecture and input size
(randomly initialised: speed does not depend on the weights, so the maps' contents mean nothing and
only their time is reported), on one synthetic dive, 2 threads.

    python -m bench.peer_maps            # writes bench/results/peer_maps.md

Each peer runs at a preset made to fit it, stated in the table: fewer depth-pose frames a second
for the heavy depth network, fewer keyframes and no flip averaging for the SegFormer, whose one call
at 1024x1024 costs seconds on a laptop CPU (bench/results/peer_models.md).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import write_section


def _map(video: Path, out: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "reeffield.cli", "map", str(video), "--out", str(out / "reef.ply"), "--threads", "2",
           "--force", *extra]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr[-2000:])
    record = json.loads((out / "reef.run.json").read_text())
    return {"wall": time.perf_counter() - t, "rt": record["realtime_factor"], "frames": record["frames"],
            "dp": record["timings_s"]["depth_pose"], "seg": record["worker_s"]["segmentation"]}


def main(argv=None) -> None:
    import torch
    import transformers

    from export.convert import DeepReefMapSfM, convert_deepreefmap, convert_segformer, coralscapes_segformer_config

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("data/peer_maps"))
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args(argv)
    from reeffield.cli import app

    dive = args.work / "dive"
    if not (dive / "dive.mp4").exists():
        app(["synth", "--out", str(dive), "--seed", "34", "--size", "960x540", "--duration", f"{args.duration:g}",
             "--gt-every", "60", "--force"], standalone_mode=False)
    video = dive / "dive.mp4"
    torch.set_num_threads(2)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        torch.manual_seed(0)
        convert_deepreefmap(None, tmp / "deepreefmap.onnx", window=2, size=(640, 384), net=DeepReefMapSfM())
        seg = transformers.SegformerForSemanticSegmentation(coralscapes_segformer_config()).eval()
        convert_segformer(seg, tmp / "segformer.onnx", size=(1024, 1024))
        runs = [
            ("shipped depthpose + shipped segment", "balanced", []),
            ("DeepReefMap v2 SfMModel (2 x 640x384) + shipped segment", "balanced, --rate 2",
             ["--depth-model", str(tmp / "deepreefmap.onnx"), "--rate", "2"]),
            ("shipped depthpose + Coralscapes SegFormer (1024x1024)", "fast, --rate 2 (a keyframe a second, no flip)",
             ["--preset", "fast", "--rate", "2", "--segment-model", str(tmp / "segformer.onnx")]),
        ]
        _map(video, args.work / "warm", [])  # numba's cache, not timed
        for name, preset, extra in runs:
            r = _map(video, args.work / "map", extra)
            rows.append((name, preset, r))
    lines = ["| networks | preset | frames with a pose / fused | depth-pose s | segmentation s (worker) | wall s | "
             "real-time factor |", "|---|---|---|---|---|---|---|"]
    for name, preset, r in rows:
        lines.append(f"| {name} | {preset} | {r['frames']['with_pose']} / {r['frames']['fused']} | {r['dp']:.1f} | "
                     f"{r['seg']:.1f} | {r['wall']:.1f} | {r['rt']:.2f}x |")
    body = (f"A {args.duration:g} s synthetic dive at 960x540 (balanced: 7.5 depth-pose frames a second, every second "
            "one segmented, flip-averaged), 2 threads; the peers converted from random initialisation at their "
            "published architectures. A real-time factor below 1 means the map takes longer than the dive.\n\n"
            + "\n".join(lines))
    write_section("peer_maps", "reeffield map with a published peer network", "python -m bench.peer_maps", body)


if __name__ == "__main__":
    main()
