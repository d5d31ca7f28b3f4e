"""Segmentation nets on real reef footage: the real clip's eye-labelled points, scored through
`reeffield map`'s own segmentation path, on the frames never used to choose a model (report) and on
those that were (choose); docs/decisions.md, "Thirteenth session", fixed the split.

    python -m bench.real_points                                   # the shipped net
    python -m bench.real_points segment runs/seg_t1/cand.onnx     # side by side with candidates
    python -m bench.real_points segment runs/seg_t9/cand.onnx --name real_points_selftrain  # another file

Writes bench/results/real_points.md. Needs ../shared/data/reef.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from reeffield import points as P
from reeffield.config import preset
from reeffield.models import resolve, session_graph

from .common import write_section

REEF = Path(__file__).resolve().parents[2] / "shared/data/reef"
SPLIT = {"report": (41, 103, 165, 227, 289), "choose": (10, 72, 134, 196, 258)}


def predict(model: str, frames) -> tuple[list, int, list[str]]:
    """``model``'s answers at the labelled points of ``frames`` (points.predict_points, as the balanced
    preset segments): scored points, points skipped, class names."""
    pts = [p for p in P.read_points(REEF / "demo_points.csv") if p.source in frames]
    scored, skipped, names, _ = P.predict_points(pts, model, preset("balanced").segment, "hero10-linear-housing",
                                                 REEF / "demo_input.mp4")
    return scored, skipped, names


def score_model(model: str, frames) -> dict:
    scored, skipped, names = predict(model, frames)
    return P.score(scored, names, skipped).summary()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", default=["segment"])
    ap.add_argument("--name", default="real_points",
                    help="the results file (bench/results/NAME.md): a set of candidates of its own keeps the others'")
    args = ap.parse_args(argv)
    if not (REEF / "demo_points.csv").exists():
        raise SystemExit(f"{REEF} is not here: this bench needs the real clip and its points")
    lines = ["| model | sha256 | graph | frames | points | sand vs hard | always 'hard' | sand recall | sand precision | "
             "hard recall | live vs other hard (rough) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    sure = ["| model | label confidence | points | sand vs hard | sand points | sand recall | hard recall |",
            "|---|---|---|---|---|---|---|"]
    for model in args.models:
        info = resolve(model, "segment")
        sha = info.sha256[:12]
        graph = session_graph(info, "cpu", preset("balanced").segment.int8)[1]  # what a CPU map runs
        for split, frames in SPLIT.items():
            scored, skipped, names = predict(model, frames)
            s = P.score(scored, names, skipped).summary()
            sh, lh = s["sand_vs_hard"], s["live_vs_other_hard"]
            for c, cs in (P.by_confidence(scored, names) if split == "report" else {}).items():
                ch = cs["sand_vs_hard"]
                sure.append(f"| {model} | >= {c} | {ch['points']} | {100 * ch['accuracy']:.1f}% | {ch['sand_points']} | "
                            f"{100 * ch['sand_recall']:.1f}% | {100 * ch['hard_recall']:.1f}% |")
            lines.append(f"| {model} | {sha} | {graph} | {split} | {sh['points']} | **{100 * sh['accuracy']:.1f}%** | "
                         f"{100 * sh['always_hard']:.1f}% | {100 * sh['sand_recall']:.1f}% | "
                         f"{100 * sh['sand_precision']:.1f}% | {100 * sh['hard_recall']:.1f}% | "
                         f"{100 * lh['accuracy']:.1f}% |")
    body = ("The real Red Sea clip (`../shared/data/reef/demo_input.mp4`, 1280x720) and its 300 eye-labelled points, "
            "`unsure` skipped; sand vs hard benthos is the firm number (live coral + other hard = hard; any other "
            "answer counts wrong), live coral vs other hard a rough one (its labels are often a guess). Segmented as "
            "the balanced preset maps (HERO10 lens rectified, whole-frame patch, flip-averaged). Goal (issue 34): "
            ">= 90% sand vs hard and >= 85% sand recall on the report frames (all their points).\n\n" + "\n".join(lines)
            + "\n\nThe report frames' points whose label the labeller was surer of (confidence 1-3, 3 = certain; "
            "the goal is on all points, this says where the misses are):\n\n" + "\n".join(sure))
    title = "Segmentation on real footage (point labels)" + ("" if args.name == "real_points" else f": {args.name}")
    command = "python -m bench.real_points " + " ".join(args.models)
    write_section(args.name, title, command + ("" if args.name == "real_points" else f" --name {args.name}"), body)


if __name__ == "__main__":
    main()
