"""The README's real-footage figure: a frame of the real reef clip, the labels of two segmentation
models side by side, the eye-labelled points on each (green ring: the model agrees with the label's
group, red: not).

    git show b34e303:models/segment.onnx > runs/segment_synthetic.onnx   # the net shipped before T14
    python docs/make_real_figure.py --before runs/segment_synthetic.onnx --after segment \\
        --after-name "shipped net (T14, self-trained)" --frames 41,165 --out docs/real_before_after.png

Frames 41 and 165 are report frames (docs/decisions.md, "Thirteenth session"): never used to choose
a model. Needs ../shared/data/reef.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from reeffield import points as P
from reeffield.config import preset
from reeffield.models import resolve

REEF = Path(__file__).resolve().parents[2] / "shared/data/reef"


def panel(frame: P.LabelledFrame, table, title: str, width: int) -> np.ndarray:
    colours = table.color_lut()[frame.labels]
    img = (0.35 * frame.rectified + 0.65 * colours).astype(np.uint8)
    for s, u, v in frame.points:
        ok = s.predicted_coarse == s.target.coarse
        c = (int(round(u)), int(round(v)))
        cv2.circle(img, c, 11, (40, 220, 40) if ok else (235, 30, 30), 4, cv2.LINE_AA)
        cv2.circle(img, c, 6, P.COARSE_COLORS[s.target.coarse], -1, cv2.LINE_AA)
    h = int(round(img.shape[0] * width / img.shape[1]))
    img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    bar = np.full((34, width, 3), 255, np.uint8)
    cv2.putText(bar, title, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def legend(names_colours, width: int) -> np.ndarray:
    rows = (len(names_colours) + 3) // 4
    out = np.full((26 * rows + 8, width, 3), 255, np.uint8)
    for i, (name, col) in enumerate(names_colours):
        x, y = 10 + (i % 4) * (width // 4), 20 + 26 * (i // 4)
        cv2.rectangle(out, (x, y - 13), (x + 16, y + 3), tuple(int(c) for c in col), -1)
        cv2.rectangle(out, (x, y - 13), (x + 16, y + 3), (0, 0, 0), 1)
        cv2.putText(out, name, (x + 22, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True)
    ap.add_argument("--after", required=True)
    ap.add_argument("--before-name", default="shipped net (synthetic only)", help="the before model's name in its panel's title")
    ap.add_argument("--after-name", default="candidate", help="the after model's name in its panel's title")
    ap.add_argument("--frames", default="41,165")
    ap.add_argument("--out", type=Path, default=Path("docs/real_before_after.png"))
    args = ap.parse_args(argv)
    frames = [int(f) for f in args.frames.split(",")]
    pts = [p for p in P.read_points(REEF / "demo_points.csv") if p.source in frames]
    cfg = preset("balanced").segment
    W = 640
    rows, seen = [], {}
    results = {}
    for tag, model in (("before", args.before), ("after", args.after)):
        scored, _, _, kept = P.predict_points(pts, model, cfg, "hero10-linear-housing", REEF / "demo_input.mp4",
                                              keep_frames=True)
        results[tag] = (resolve(model, "segment"), {f.source: f for f in kept})
    for f in frames:
        cells = []
        src = results["before"][1][f]
        plain = cv2.resize(src.rectified, (W, int(round(src.rectified.shape[0] * W / src.rectified.shape[1]))),
                           interpolation=cv2.INTER_AREA)
        cells.append(np.vstack([np.full((34, W, 3), 255, np.uint8), plain]))
        cv2.putText(cells[0], f"real frame {f} (rectified)", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1,
                    cv2.LINE_AA)
        for tag in ("before", "after"):
            info, kept = results[tag]
            fr = kept[f]
            n_ok = sum(s.predicted_coarse == s.target.coarse for s, _, _ in fr.points)
            name = args.before_name if tag == "before" else args.after_name
            cells.append(panel(fr, info.classes, f"{name}: {n_ok} of {len(fr.points)} points agree", W))
            for i in np.unique(fr.labels):
                c = info.classes.by_id(int(i))
                seen[c.name] = c.color
        rows.append(np.hstack(cells))
    items = [(f"point label: {g}", P.COARSE_COLORS[g]) for g in (P.SAND, P.LIVE, P.HARD_OTHER, P.TAPE)]
    img = np.vstack(rows + [legend(items + sorted(seen.items()), rows[0].shape[1])])
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    args.out.write_bytes(buf.tobytes())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
