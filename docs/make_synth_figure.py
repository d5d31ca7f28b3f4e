"""Render docs/synth_frames.png: frames of a default dive beside their GT depth and labels.

    python docs/make_synth_figure.py
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from reeffield.classes import CORALSCAPES
from reeffield.synth import Dive, DiveSpec


def panel(rgb, depth, labels, max_depth=8.0):
    d = np.clip(depth / max_depth, 0, 1)
    dc = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    dc[depth <= 0] = 0
    return np.concatenate([rgb, dc, CORALSCAPES.color_lut()[labels]], 1)


def legend(ids, width, row_h=22):
    ids = list(ids)
    cols = 4
    rows = (len(ids) + cols - 1) // cols
    img = np.full((rows * row_h + 8, width, 3), 255, np.uint8)
    lut = CORALSCAPES.color_lut()
    for k, cid in enumerate(ids):
        x = 10 + (k % cols) * (width // cols)
        y = 6 + (k // cols) * row_h
        cv2.rectangle(img, (x, y), (x + 16, y + 14), tuple(int(c) for c in lut[cid]), -1)
        cv2.rectangle(img, (x, y), (x + 16, y + 14), (0, 0, 0), 1)
        cv2.putText(img, CORALSCAPES.by_id(cid).name, (x + 22, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img


def main() -> None:
    dive = Dive(DiveSpec(seed=0, width=640, height=360))
    rows, seen = [], set()
    for k in (0, 180, 420):
        rgb, depth, labels, _ = dive.render(k)
        rows.append(panel(rgb, depth, labels))
        seen |= set(np.unique(labels).tolist())
    grid = np.concatenate(rows, 0)
    title = np.full((30, grid.shape[1], 3), 255, np.uint8)
    for i, t in enumerate(["video frame (HERO10 lens, water, noise)", "GT z-depth (0-8 m, black = open water)",
                           "GT labels (Coralscapes classes)"]):
        cv2.putText(title, t, (10 + i * 640, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.concatenate([title, grid, legend(sorted(seen), grid.shape[1])], 0)
    out = Path(__file__).parent / "synth_frames.png"
    cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
