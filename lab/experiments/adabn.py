"""AdaBN (Li et al. 2016) on real reef video: the shipped segmentation net's BatchNorm statistics
re-estimated over a real clip's unlabelled frames, its weights untouched, then scored on the clip's
eye-labelled points (report and choose frames, the split of docs/decisions.md).

    python -m lab.experiments.adabn --checkpoint models/torch/segment.pt --out runs/adabn

``--mode blend --weight W`` blends the running statistics with each image's own instead (no pass over
the dive). Writes the adapted graph (``segment_<mode>.onnx``) under ``--out`` and prints the points' scores of
the net before and after. Needs ../shared/data/reef and the ``export`` extra (torch).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from reeffield.camera import profile
from reeffield.evaluate import evaluate_segmentation, gt_frames, load_truth
from reeffield.models import resolve

from bench.real_points import REEF, SPLIT, score_model


def adapt_batchnorm(net, frames: np.ndarray, batch: int = 8, flip: bool = True) -> int:
    """Replace every BatchNorm2d's running mean and variance by the cumulative statistics of
    ``frames`` (N, H, W, 3) u1 RGB at the net's input size (and their mirror images when ``flip``, as
    the map segments both). Returns the number of images seen."""
    import torch

    from export.nets import normalise

    bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    if not bns:
        raise ValueError("the net has no BatchNorm layers: AdaBN does not apply to it")
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: every batch weighs the same
    net.eval()
    for m in bns:
        m.train()
    seen = 0
    images = np.concatenate([frames, frames[:, :, ::-1]]) if flip else frames
    order = np.random.default_rng(0).permutation(len(images))
    for s in range(0, len(images), batch):
        x = normalise(torch.from_numpy(np.ascontiguousarray(images[order[s:s + batch]])))
        with torch.no_grad():
            net(x)
        seen += len(x)
    net.eval()
    return seen


def blend_statistics(net, weight: float) -> int:
    """Swap every BatchNorm2d of ``net`` for one that normalises with a convex blend of its running
    statistics and the image's own (prediction-time BatchNorm with a prior, Schneider et al. 2020):
    mean = (1 - w) mean_running + w mean_image, var = (1 - w) var_running + w var_image.
    ``weight`` 0 is the net as trained, 1 is ``--mode frame``. Returns how many were swapped."""
    import torch
    from torch import nn

    from export.nets import swap_batchnorm

    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"the blend weight must be in [0, 1], not {weight}")

    class Blended(nn.Module):
        def __init__(self, bn: nn.BatchNorm2d):
            super().__init__()
            self.weight, self.bias, self.eps = bn.weight, bn.bias, bn.eps
            self.register_buffer("running_mean", bn.running_mean.clone())
            self.register_buffer("running_var", bn.running_var.clone())

        def forward(self, x):
            m_img = x.mean(dim=(2, 3), keepdim=True)
            v_img = (x - m_img).pow(2).mean(dim=(2, 3), keepdim=True)
            mean = (1.0 - weight) * self.running_mean[None, :, None, None] + weight * m_img
            var = (1.0 - weight) * self.running_var[None, :, None, None] + weight * v_img
            return (x - mean) * torch.rsqrt(var + self.eps) * self.weight[None, :, None, None] \
                + self.bias[None, :, None, None]

    return swap_batchnorm(net, Blended)


def synthetic_frames(dive: Path, size: tuple[int, int], every: int = 3) -> np.ndarray:
    """A rendered dive's GT frames (rectified, as its evaluation sees them) at the net's input size."""
    cam = load_truth(dive)["camera"]
    return np.stack([cv2.resize(f[0], size, interpolation=cv2.INTER_AREA)
                     for f in gt_frames(dive, (cam.width, cam.height), every)])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=Path("models/torch/segment.pt"))
    ap.add_argument("--base", default="segment", help="the graph the checkpoint was exported as (metadata source)")
    ap.add_argument("--video", type=Path, default=REEF / "demo_input.mp4")
    ap.add_argument("--fps", type=float, default=6.0, help="real frames a second for the statistics")
    ap.add_argument("--camera", default="hero10-linear-housing")
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--mode", choices=["dive", "frame", "blend"], default="dive",
                    help="dive: statistics over the video's frames; frame: each image's own statistics; "
                         "blend: running and image statistics blended by --weight")
    ap.add_argument("--weight", type=float, default=0.5, help="--mode blend: the image statistics' weight")
    ap.add_argument("--splits", nargs="+", choices=sorted(SPLIT), default=sorted(SPLIT),
                    help="which labelled frames to score (choose before report: docs/decisions.md)")
    ap.add_argument("--synthetic", type=Path, default=None,
                    help="a rendered dive instead: statistics from its GT frames, scored on its GT labels")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    import torch

    from export.data import load_video
    from export.nets import per_image_statistics
    from export.onnx_export import SegmentWrapper, export_graph, load_checkpoint, segment_metadata, set_metadata

    if not (REEF / "demo_points.csv").exists():
        raise SystemExit(f"{REEF} is not here: this experiment needs the real clip and its points")

    base = resolve(args.base, "segment")
    W, H = base.input_size
    net, meta, _ = load_checkpoint("segment", args.checkpoint)
    if args.synthetic is not None:
        frames = synthetic_frames(args.synthetic, (W, H))
        args.video = args.synthetic / "dive.mp4"
    else:
        frames = load_video(args.video, (W, H), args.fps, args.cache, profile(args.camera)).frames
    if args.mode == "dive":
        seen = adapt_batchnorm(net, frames)
        how = f"BatchNorm statistics re-estimated on {args.video.name} (unlabelled, {len(frames)} frames, AdaBN)"
    elif args.mode == "frame":
        seen = 0
        how = f"BatchNorm with each image's own statistics ({per_image_statistics(net)} layers)"
    else:
        seen = 0
        n = blend_statistics(net, args.weight)
        how = f"BatchNorm with running and image statistics blended, image weight {args.weight:g} ({n} layers)"
    args.out.mkdir(parents=True, exist_ok=True)
    tag = f"blend{args.weight:g}" if args.mode == "blend" else args.mode
    path = args.out / f"segment_{tag}.onnx"
    wrapper = SegmentWrapper(net)
    export_graph(wrapper, torch.from_numpy(np.ascontiguousarray(frames[:1])), path, "image", ["probs"],
                 {"image": {0: "batch"}, "probs": {0: "batch"}})
    md = segment_metadata({**meta, "size": [W, H], "domain": "synthetic+real"}, f"{base.trained_on}; {how}",
                          base.metadata["reeffield.patch"], float(base.metadata["reeffield.overlap"]))
    set_metadata(path, md)
    if args.synthetic is not None:
        rows = {}
        for name, model in (("as shipped", args.base), (tag, str(path))):
            r = evaluate_segmentation(model, [args.synthetic], every=3, flip=True)
            rows[name] = {k: r[k] for k in ("pixel_accuracy", "mean_class_accuracy")}
        print(json.dumps({"images_for_statistics": seen, "scores": rows}, indent=2))
        return
    rows = {}
    for name, model in (("as shipped", args.base), (tag, str(path))):
        for split in args.splits:
            fr = SPLIT[split]
            s = score_model(model, fr)["sand_vs_hard"]
            rows[f"{name} / {split}"] = {k: s[k] for k in ("points", "accuracy", "sand_recall", "sand_precision",
                                                            "hard_recall")}
    print(json.dumps({"images_for_statistics": seen, "scores": rows}, indent=2))
    (args.out / f"scores_{tag}.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
