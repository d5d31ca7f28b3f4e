"""Accuracy of the shipped models on held-out synthetic dives (seeds no model has seen), written
into models/manifest.json and bench/results/accuracy.md.

    python -m export.make_dataset --test           # data/synth/test/dive3001..3003 (1280x720, HERO10 lens)
    python -m export.accuracy --dives data/synth/test/*

Depth: AbsRel / RMSE / δ<1.25 after median scaling; trajectory: ATE after Sim(3) as % of the path,
with the network's poses and with reeffield's photometric refinement; segmentation: pixel accuracy,
mean class accuracy and per-class accuracy with pixel counts (the layout of the paper's Table 2).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path

from reeffield.evaluate import confusion_png, evaluate_depthpose, evaluate_segmentation
from reeffield.models import models_dir, resolve, session_graph
from reeffield.timing import machine_description

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="+", type=Path, required=True)
    ap.add_argument("--depth-model", default="depthpose")
    ap.add_argument("--segment-model", default="segment")
    ap.add_argument("--every", type=int, default=3, help="segment every k-th GT frame")
    args = ap.parse_args(argv)
    dp = evaluate_depthpose(args.depth_model, args.dives)
    dpr = evaluate_depthpose(args.depth_model, args.dives, refine=True)
    seg = evaluate_segmentation(args.segment_model, args.dives, args.every)
    # what `reeffield map` does by default (SegmentConfig.flip): each frame averaged with its mirror
    segf = evaluate_segmentation(args.segment_model, args.dives, args.every, flip=True)
    confusion_png(segf["confusion"], segf["classes"], ROOT / "docs" / "confusion.png")
    # as a CPU map runs it: the int8 copy where the model ships one (segment.int8)
    precision = session_graph(resolve(args.segment_model, "segment"), "cpu", int8=True)[1]
    seeds = ", ".join(d.name for d in args.dives)
    manifest_path = models_dir() / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    stamp = dt.date.today().isoformat()
    cmd = "python -m export.accuracy --dives " + " ".join(str(d) for d in args.dives)
    if args.depth_model in manifest["models"]:
        manifest["models"][args.depth_model]["accuracy"] = {
            "test_dives": seeds, "date": stamp, "command": cmd, "depth_absrel": dp["absrel"], "depth_rmse_m": dp["rmse_m"],
            "depth_delta1": dp["delta1"], "ate_percent_network_poses": dp["ate_percent_mean"],
            "ate_percent_refined": dpr["ate_percent_mean"], "per_dive": dp["dives"], "per_dive_refined": dpr["dives"]}
    if args.segment_model in manifest["models"]:
        manifest["models"][args.segment_model]["accuracy"] = {
            "test_dives": seeds, "date": stamp, "command": cmd, "precision": precision,
            "pixel_accuracy": seg["pixel_accuracy"],
            "mean_class_accuracy": seg["mean_class_accuracy"], "per_class": seg["per_class"], "pixels": seg["pixels"],
            "flip_averaged": {"pixel_accuracy": segf["pixel_accuracy"], "mean_class_accuracy": segf["mean_class_accuracy"],
                              "per_class": segf["per_class"]}}
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    lines = [f"Held-out synthetic dives {seeds} (1280x720, HERO10 housing lens, rectified by the runtime); "
             "targets: ATE <= 2% of path, pixel accuracy >= 90%, mean class accuracy >= 80% (the paper, on real "
             "data: 84.1% and 68.6%).\n",
             "| depth AbsRel | RMSE m | δ<1.25 | ATE % (network poses) | ATE % (refined) |", "|---|---|---|---|---|",
             f"| {dp['absrel']:.3f} | {dp['rmse_m']:.3f} | {100 * dp['delta1']:.1f}% | {dp['ate_percent_mean']:.2f}% | "
             f"{dpr['ate_percent_mean']:.2f}% |", "",
             f"Segmentation ({precision} graph, as a CPU map runs it), one pass: pixel accuracy **{100 * seg['pixel_accuracy']:.1f}%**, mean class accuracy "
             f"**{100 * seg['mean_class_accuracy']:.1f}%**; averaged with the mirrored frame (the default preset's "
             f"`flip`): **{100 * segf['pixel_accuracy']:.1f}%** and **{100 * segf['mean_class_accuracy']:.1f}%** "
             "(confusion matrix of the latter: docs/confusion.png).\n",
             "| class | accuracy, one pass | with flip | pixels |", "|---|---|---|---|"]
    for name, acc in seg["per_class"].items():
        if acc is not None:
            lines.append(f"| {name} | {100 * acc:.1f}% | {100 * segf['per_class'][name]:.1f}% | {seg['pixels'][name]:,} |")
    write_results(ROOT / "bench" / "results" / "accuracy.md",
                  "Accuracy of the shipped models (held-out synthetic dives)", cmd, "\n".join(lines))


def write_results(path: Path, title: str, command: str, body: str) -> None:
    """A results section (the layout of bench/results: title, date, machine, command, table);
    export writes its own so that it imports nothing of bench."""
    stamp = dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    text = f"## {title}\n\n_Measured {stamp} on {machine_description()}._  \n_Command:_ `{command}`\n\n{body.strip()}\n"
    path.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
