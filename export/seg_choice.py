"""Compare segment models (ONNX) on validation dives through the runtime's own path, one pass and
flip-averaged, to choose which one ships, before any test dive is looked at.

    python -m export.seg_choice models/segment.onnx runs/segment_cam/segment.onnx --dives data/synth/val_camera/*
    python -m export.seg_choice models/segment.onnx --zooms 1,1.9 --no-one --dives data/synth/val_camera/*

(Export a candidate checkpoint with ``python -m export.onnx_export segment CKPT --out FILE.onnx``.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from reeffield.evaluate import evaluate_segmentation


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", help="segment ONNX files or installed model names")
    ap.add_argument("--dives", nargs="+", type=Path, required=True)
    ap.add_argument("--every", type=int, default=1, help="score every k-th GT frame")
    ap.add_argument("--zooms", default="1",
                    help="comma-separated segmentation zooms (segment.zoom: tiles of 1/Z of the frame; 1 = one tile)")
    ap.add_argument("--no-one", action="store_true", help="flip-averaged only (skip the one-pass rows)")
    args = ap.parse_args(argv)
    zooms = [float(z) for z in args.zooms.split(",")]
    print("| model | zoom | pass | pixel accuracy | mean class accuracy |\n|---|---|---|---|---|")
    for model in args.models:
        for zoom in zooms:
            for flip in ((True,) if args.no_one else (False, True)):
                r = evaluate_segmentation(model, args.dives, args.every, flip=flip, zoom=zoom)
                print(f"| {model} | {zoom:g} | {'flip' if flip else 'one'} | {100 * r['pixel_accuracy']:.1f}% | "
                      f"{100 * r['mean_class_accuracy']:.1f}% |", flush=True)


if __name__ == "__main__":
    main()
