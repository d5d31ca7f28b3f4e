"""Site adaptation from sparse point labels: accuracy on held-out frames against the number of
training points, and the minutes it takes on this CPU (issue 34, item 3).

    python -m bench.adapt_curve            # -> bench/results/adapt_curve.md (and .json)

The real clip's ten labelled frames are split into five folds of two frames (consecutive in time);
for each fold the net is adapted (``export.adapt``, decoder only) on N points drawn at random from
the other eight frames' usable points, exported to ONNX, and scored by ``reeffield eval``'s path
on the fold's two frames. Each held-out point is scored once per N, so the pooled numbers cover all
ten frames; N = 0 is the starting model. Needs ../shared/data/reef and torch.

    python -m bench.adapt_curve --split choose-report --draws 3 --out bench/results/adapt_curve_shipped.md

``--split choose-report``: one fold, the real-points split every model choice uses (bench.real_points):
adapted on points of the five choose frames only, scored on the five report frames. For a net
self-trained on pseudo-labels of the choose frames' neighbourhoods (the shipped one) the pairs' folds
are not held out for the starting model; this split is. N runs up to all the choose frames' usable
points; ``--draws`` repeats each smaller N with other random points, pooled.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

from export import adapt as A
from reeffield import points as P
from reeffield.config import preset
from reeffield.models import resolve

from .common import machine
from .real_points import SPLIT

REEF = Path(__file__).resolve().parents[2] / "shared/data/reef"
FRAMES = (10, 41, 72, 103, 134, 165, 196, 227, 258, 289)
SIZES = (0, 25, 50, 100, 200)
# None: every usable point of the training frames
SPLITS = {"pairs": ([set(FRAMES[i:i + 2]) for i in range(0, len(FRAMES), 2)], SIZES,
                    "five folds of two held-out frames of the real clip, each point scored once"),
          "choose-report": ([set(SPLIT["report"])], (0, 25, 50, 100, None),
                            "adapted on points of the choose frames " + ", ".join(map(str, SPLIT["choose"]))
                            + ", scored on the report frames " + ", ".join(map(str, SPLIT["report"])))}


def fold_points(usable, test: set[int], n: int, seed: int):
    train = [p for p in usable if p.source not in test]
    return A.select_points(train, None, n, seed) if n else []


def run(base_name: str, init: Path, steps: int, seed: int, out: Path, threads: int, split: str = "pairs",
        draws: int = 1) -> dict:
    torch.set_num_threads(threads)
    base = resolve(base_name, "segment")
    names = [c.name for c in base.classes]
    usable = [p for p in P.read_points(REEF / "demo_points.csv")
              if (t := P.resolve_label(p.label, {})) is not None and t.coarse != P.UNSURE]
    folds, sizes, _ = SPLITS[split]
    seg_cfg = preset("balanced").segment
    rows = []
    for n in sizes:
        scored, minutes, used = [], [], []
        # one run per fold for the starting model (0) and for all the points (None): no draw to repeat
        runs = [(k, test, d) for d in range(draws if n else 1) for k, test in enumerate(folds)]
        for k, test, d in runs:
            test_points = [p for p in usable if p.source in test]
            model = base_name
            with tempfile.TemporaryDirectory() as tmp:
                if n != 0:
                    pts = fold_points(usable, test, n or len(usable), seed + k + 100 * d)
                    targets = {p.label: P.resolve_label(p.label, {}) for p in pts}
                    net, _ = A.load_net(init)
                    t0 = time.perf_counter()
                    images, labelled, _ = A.prepare_frames(pts, base, "hero10-linear-housing", REEF / "demo_input.mp4")
                    coords, masks = A.target_masks(labelled, targets, names)
                    A.adapt(net, images, coords, masks, steps=steps, seed=seed, log=lambda e: None)
                    minutes.append((time.perf_counter() - t0) / 60)
                    used.append(sum(len(c) for c in coords))
                    model = str(Path(tmp) / "site.onnx")
                    A.export(net, base, Path(model), {"points": used[-1], "points_file": "demo_points.csv",
                                                      "frames": sorted({p.source for p in pts})})
                s, _, _, _ = P.predict_points(test_points, model, seg_cfg, "hero10-linear-housing",
                                              REEF / "demo_input.mp4")
                scored += s
        summary = P.score(scored, names).summary()
        sh = summary["sand_vs_hard"]
        rows.append({"points": n if n is not None else "all", "points_used_per_fold": used, "scored": summary["points"],
                     "sand_vs_hard": sh["accuracy"], "sand_recall": sh["sand_recall"], "hard_recall": sh["hard_recall"],
                     "coarse": summary["coarse_accuracy"], "live_vs_other_hard": summary["live_vs_other_hard"]["accuracy"],
                     "minutes_median": float(np.median(minutes)) if minutes else 0.0})
        print(rows[-1], flush=True)
    result = {"date": datetime.now().strftime("%Y-%m-%d %H:%M"), "machine": f"{machine()}, {threads} threads",
              "base": base_name, "base_sha256": base.sha256, "init": str(init), "steps": steps, "seed": seed,
              "split": split, "draws": draws, "folds": [sorted(f) for f in folds], "rows": rows,
              "command": f"python -m bench.adapt_curve --base {base_name} --init {init} --steps {steps}"
              + (f" --split {split} --draws {draws} --out {out}" if split != "pairs" else "")}
    write(result, out)
    return result


def write(result: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["## Site adaptation from point labels", "", f"_Measured {result['date']} on {result['machine']}._  ",
             f"_Command:_ `{result['command']}`", "",
             f"Model `{result['base']}` ({result['base_sha256'][:12]}), decoder adapted "
             f"{result['steps']} steps; {SPLITS[result.get('split', 'pairs')][2]}"
             + (f"; each smaller N drawn {result['draws']} times, pooled" if result.get("draws", 1) > 1 else "") + ".", "",
             "| training points | sand vs hard | sand recall | hard recall | coarse groups | live vs other hard (rough) "
             "| minutes (median) |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        n = r["points"]
        label = "none (the starting model)" if n == 0 else (f"all ({r['points_used_per_fold'][0]})" if n == "all" else n)
        lines.append(f"| {label} | {100 * r['sand_vs_hard']:.1f}% | "
                     f"{100 * r['sand_recall']:.1f}% | {100 * r['hard_recall']:.1f}% | {100 * r['coarse']:.1f}% | "
                     f"{100 * r['live_vs_other_hard']:.1f}% | {r['minutes_median']:.2f} |")
    lines += ["", f"Held-out points (per fold and draw): {result['rows'][0]['scored']}. Training points actually used per "
              "fold (those inside the rectified view) are in the JSON beside this file."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="segment")
    ap.add_argument("--init", type=Path, default=Path("models/torch/segment.pt"))
    ap.add_argument("--steps", type=int, default=A.DEFAULT_STEPS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--split", choices=sorted(SPLITS), default="pairs")
    ap.add_argument("--draws", type=int, default=1, help="random draws of each smaller N (pooled)")
    ap.add_argument("--out", type=Path, default=Path("bench/results/adapt_curve.md"))
    args = ap.parse_args(argv)
    if not (REEF / "demo_points.csv").exists():
        raise SystemExit(f"{REEF} is not here: the curve needs the real clip and its points")
    run(args.base, args.init, args.steps, args.seed, args.out, args.threads, args.split, args.draws)


if __name__ == "__main__":
    main()
