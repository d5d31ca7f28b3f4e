"""Is the depth network's error at colony edges its input resolution? (docs/decisions.md, "Tenth
session", item 1: no — at 640x384 it is worse overall and at the steps.)

    python -m lab.experiments.hires [CHECKPOINT] [--dives data/synth/val_camera/*] [--windows 96]

The checkpoint's depth (default the shipped net's torch weights) on the same windows run at
320x192 (the training size; upsampled in log depth) and at 640x384, and merges of the two (the low
resolution's log depth plus the high resolution's detail above a k-pixel box blur, as
multi-resolution depth merging does; and their geometric mean), all scored against the GT at
640x384: AbsRel after scaling each frame to GT by its median, overall and within 4 px of a GT depth
step. Needs torch (the export extras).
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", type=Path, default=Path("models/torch/depthpose.pt"))
    ap.add_argument("--dives", nargs="+", default=sorted(glob.glob("data/synth/val_camera/dive21*")))
    ap.add_argument("--windows", type=int, default=96)
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    args = ap.parse_args(argv)
    # torch only past the arguments: --help works without the export extras
    import torch
    import torch.nn.functional as F

    from export.data import WindowDataset, load_synth_dive
    from export.onnx_export import load_checkpoint
    from export.train_depthpose import batch_forward, depth_steps, scaled_absrel, spread_windows

    torch.set_num_threads(2)
    net = load_checkpoint("depthpose", args.checkpoint)[0].eval()
    windows = spread_windows(WindowDataset([load_synth_dive(Path(d), (640, 384), args.cache) for d in args.dives],
                                           5, augment=False), args.windows)

    def blur(x, k):
        return F.avg_pool2d(F.pad(x, (k // 2,) * 4, mode="replicate"), k, stride=1)

    scores: dict[str, list[tuple[float, float]]] = {}
    with torch.no_grad():
        for i in range(len(windows)):
            item = windows[i]
            frames, gt = item["frames"][None], item["depth"][None]
            d_hi = batch_forward(net, {"frames": frames})[1]
            lo = F.interpolate(frames[0].permute(0, 3, 1, 2).float(), size=(192, 320), mode="area")
            d_lo = batch_forward(net, {"frames": lo.round().clamp(0, 255).byte().permute(0, 2, 3, 1)[None]})[1]
            L_lo = F.interpolate(torch.log(d_lo[0].clamp(min=1e-3))[:, None], size=(384, 640), mode="bilinear",
                                 align_corners=False)
            L_hi = torch.log(d_hi[0].clamp(min=1e-3))[:, None]
            outs = {"320x192": L_lo, "640x384": L_hi, "geometric mean": 0.5 * (L_lo + L_hi)}
            for k in (3, 5, 9):
                outs[f"merge, blur {k}"] = L_lo + L_hi - blur(L_hi, k)
            steps = depth_steps(gt, radius=4)
            for name, L in outs.items():
                d = torch.exp(L)[:, 0][None]
                scores.setdefault(name, []).append((scaled_absrel(d, gt), scaled_absrel(d, gt, steps)))
    for name, v in scores.items():
        a = np.array(v, float)
        print(f"{name:16s} scaled AbsRel {np.nanmean(a[:, 0]):.4f}, within 4 px of a depth step {np.nanmean(a[:, 1]):.4f}")


if __name__ == "__main__":
    main()
