"""The shipped networks: onnxruntime (fp32, and int8 where shipped) vs torch eager, same inputs,
batch 1, 2 threads.

    python -m bench.models_bench              # writes bench/results/models.md

Torch weights come from models/torch/*.pt (the checkpoints the ONNX graphs were exported from).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .common import median, write_section

MODELS = Path(__file__).resolve().parents[1] / "models"


def main() -> None:
    import onnxruntime as ort
    import torch

    from export.onnx_export import DepthPoseWrapper, SegmentWrapper, load_checkpoint, time_ms

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(2)
    manifest = json.loads((MODELS / "manifest.json").read_text())
    rows = []
    for name, entry in manifest["models"].items():
        kind = entry["kind"]
        ckpt = MODELS / "torch" / f"{name}.pt"
        if not ckpt.exists():
            continue
        net, meta, _ = load_checkpoint(kind, ckpt)
        W, H = meta["size"]
        rng = np.random.default_rng(0)
        if kind == "depthpose":
            x = rng.integers(0, 255, (1, meta["window"], H, W, 3), dtype=np.uint8)
            wrapper, feed = DepthPoseWrapper(net).eval(), "frames"
            per = meta["window"]
        else:
            x = rng.integers(0, 255, (1, H, W, 3), dtype=np.uint8)
            wrapper, feed = SegmentWrapper(net).eval(), "image"
            per = 1
        so = ort.SessionOptions()
        so.intra_op_num_threads = 2
        sess = ort.InferenceSession(str(MODELS / entry["file"]), so, providers=["CPUExecutionProvider"])
        tx = torch.from_numpy(x)
        times = {"ort": [], "torch": [], "int8": []}
        q = entry.get("int8", {}).get("file")
        qsess = ort.InferenceSession(str(MODELS / q), so, providers=["CPUExecutionProvider"]) if q else None
        for _ in range(3):  # interleave the engines so machine noise hits all of them
            times["ort"].append(time_ms(lambda: sess.run(None, {feed: x}), args.repeat))
            with torch.no_grad():
                times["torch"].append(time_ms(lambda: wrapper(tx), args.repeat))
            if qsess:
                times["int8"].append(time_ms(lambda: qsess.run(None, {feed: x}), args.repeat))
        o, t = median(times["ort"]), median(times["torch"])
        i8 = median(times["int8"]) if qsess else None
        rows.append((name, kind, f"{W}x{H}", per, o, t, i8, entry["bytes"] / 1e6))
    lines = ["| model | kind | input | ms / call ORT fp32 | ms / call torch eager | ORT speed-up | ms / frame ORT | "
             "int8 ms / call | MB |", "|---|---|---|---|---|---|---|---|---|"]
    for name, kind, size, per, o, t, i8, mb in rows:
        lines.append(f"| {name} | {kind} | {size} | {o:.1f} | {t:.1f} | **{t / o:.2f}x** | {o / per:.1f} | "
                     f"{'%.1f' % i8 if i8 else 'not shipped'} | {mb:.1f} |")
    body = ("Batch 1, 2 threads, same random uint8 input for both engines; medians of 3 interleaved rounds of "
            f"{args.repeat} calls. A depthpose call is one window of N frames.\n\n" + "\n".join(lines))
    write_section("models", "Shipped networks: onnxruntime vs torch eager", "python -m bench.models_bench", body)


if __name__ == "__main__":
    main()
