"""Segmentation accuracy of torch checkpoints at several network input sizes, on synthetic dives.

    python -m export.seg_sizes --checkpoints runs/segment/best.pt --dives data/synth/val_camera/* \\
        --sizes 384x224,512x288

The U-Net is fully convolutional, so one checkpoint can be exported at any input size (onnx_export
--size). Which size is best depends on how large the dives' objects appear in pixels (lens, altitude):
decide it here on validation dives recorded like the deployment camera, never on the test dives.
Each GT frame is rectified and scaled to the size (as the runtime's one-tile path does), the
probabilities are resized back to the full GT resolution and scored there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from reeffield import metrics as M
from reeffield.evaluate import gt_frames, load_truth

from .nets import SegNet, normalise
from .training import parse_size


def size_scores(checkpoint: Path, dives: list[Path], sizes: list[tuple[int, int]], every: int = 2) -> dict:
    """{(W, H): SegmentationScores} for one checkpoint over the GT frames of ``dives``."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    meta = state["meta"]
    ids = meta["class_ids"]
    net = SegNet(len(ids), meta["backbone"], act=meta.get("act", "relu"))
    net.load_state_dict(state["model"])
    net.eval()
    lut = np.full(256, 255, np.uint8)
    lut[ids] = np.arange(len(ids))
    n = len(ids)
    conf = {s: np.zeros((n, n), np.int64) for s in sizes}
    for dive in dives:
        cam = load_truth(dive)["camera"]
        for rgb, _, lab, _, _, _ in gt_frames(dive, (cam.width, cam.height), every):
            H, W = lab.shape
            for s in sizes:
                x = cv2.resize(rgb, s, interpolation=cv2.INTER_AREA)
                with torch.no_grad():
                    p = torch.softmax(net(normalise(torch.from_numpy(x)[None])), 1)[0].numpy()
                pred = cv2.resize(p.transpose(1, 2, 0), (W, H), interpolation=cv2.INTER_LINEAR).argmax(2)
                conf[s] += M.confusion(lut[lab], pred, n)
    return {s: M.segmentation_scores(c) for s, c in conf.items()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", type=Path, required=True)
    ap.add_argument("--dives", nargs="+", type=Path, required=True)
    ap.add_argument("--sizes", default="384x224,512x288")
    ap.add_argument("--every", type=int, default=2, help="every k-th GT frame")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sizes = [parse_size(s) for s in args.sizes.split(",")]
    print(f"dives: {', '.join(d.name for d in args.dives)}")
    print("| checkpoint | input | pixel accuracy | mean class accuracy |\n|---|---|---|---|")
    for ck in args.checkpoints:
        for (w, h), sc in size_scores(ck, args.dives, sizes, args.every).items():
            print(f"| {ck} | {w}x{h} | {100 * sc.pixel_accuracy:.1f}% | {100 * sc.mean_class_accuracy:.1f}% |")


if __name__ == "__main__":
    main()
