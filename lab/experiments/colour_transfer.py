"""Colour transfer per dive (Reinhard et al. 2001) before the shipped segmentation net: a dive's
frames mapped so that their per-channel colour statistics (mean and standard deviation over the
dive's own frames) equal those of the net's training dives, the net untouched; scored on the real
clip's eye-labelled points and on a synthetic dive's GT labels (docs/decisions.md, "the dive's
colours matched to the training world's").

    python -m lab.experiments.colour_transfer --space lab --splits choose --out runs/colour
    python -m lab.experiments.colour_transfer --space lab --synthetic data/synth/test/dive3001 --out runs/colour

The per-dive map is baked into a graph in front of the net (``segment_<space>.onnx`` under
``--out``), so the points are scored through ``reeffield eval``'s own path. Needs the ``export``
extra (torch); the real clip's scores need ../shared/data/reef.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from reeffield.camera import profile
from reeffield.evaluate import evaluate_segmentation
from reeffield.models import resolve

from bench.real_points import REEF, SPLIT, score_model

from .adabn import synthetic_frames

# sRGB (D65) to CIE XYZ, and the D65 white point: the standard constants
_RGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                        [0.2126729, 0.7151522, 0.0721750],
                        [0.0193339, 0.1191920, 0.9503041]])
_WHITE = np.array([0.95047, 1.0, 1.08883])


def to_space(rgb, space: str):
    """uint8-range RGB [..., 3] (torch tensor, float) -> the space's channels [..., 3]. ``rgb``: the
    values themselves; ``lab``: CIELAB L* a* b* (sRGB decoded, D65)."""
    import torch

    if space == "rgb":
        return rgb
    c = rgb / 255.0
    lin = torch.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = lin @ torch.as_tensor(_RGB_TO_XYZ.T, dtype=rgb.dtype) / torch.as_tensor(_WHITE, dtype=rgb.dtype)
    d = 6.0 / 29.0
    f = torch.where(xyz > d ** 3, xyz.clamp(min=1e-12) ** (1.0 / 3.0), xyz / (3 * d * d) + 4.0 / 29.0)
    return torch.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], -1)


def from_space(v, space: str):
    """The inverse of :func:`to_space`, clipped to uint8-range RGB."""
    import torch

    if space == "rgb":
        return v.clamp(0.0, 255.0)
    fy = (v[..., 0] + 16.0) / 116.0
    f = torch.stack([fy + v[..., 1] / 500.0, fy, fy - v[..., 2] / 200.0], -1)
    d = 6.0 / 29.0
    xyz = torch.where(f > d, f ** 3, 3 * d * d * (f - 4.0 / 29.0)) * torch.as_tensor(_WHITE, dtype=v.dtype)
    lin = (xyz @ torch.as_tensor(np.linalg.inv(_RGB_TO_XYZ).T, dtype=v.dtype)).clamp(0.0, 1.0)
    c = torch.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin.clamp(min=1e-12) ** (1.0 / 2.4) - 0.055)
    return (255.0 * c).clamp(0.0, 255.0)


def colour_statistics(frames: np.ndarray, space: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation (3,), (3,) of ``frames`` (N, H, W, 3) u1 RGB in ``space``."""
    import torch

    total, sq, n = np.zeros(3), np.zeros(3), 0
    for s in range(0, len(frames), 16):
        v = to_space(torch.from_numpy(frames[s:s + 16].astype(np.float64)), space).reshape(-1, 3).numpy()
        total += v.sum(0)
        sq += (v ** 2).sum(0)
        n += len(v)
    mean = total / n
    return mean, np.sqrt(np.maximum(sq / n - mean ** 2, 1e-12))


def transfer_wrapper(inner, space: str, source: tuple, reference: tuple):
    """A module: uint8 [B, H, W, 3] -> ``inner`` of the frames with ``source`` statistics mapped onto
    ``reference`` in ``space`` (rounded back to uint8, as a transformed video would be)."""
    import torch
    from torch import nn

    gain = torch.tensor(reference[1] / source[1], dtype=torch.float32)
    shift = torch.tensor(reference[0] - source[0] * reference[1] / source[1], dtype=torch.float32)

    class Transfer(nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = inner

        def forward(self, image):
            v = to_space(image.float(), space) * gain + shift
            return self.inner(torch.round(from_space(v, space)).to(torch.uint8))

    return Transfer()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=Path("models/torch/segment.pt"))
    ap.add_argument("--base", default="segment", help="the graph the checkpoint was exported as (metadata source)")
    ap.add_argument("--space", choices=["rgb", "lab"], required=True)
    ap.add_argument("--reference", nargs="+", default=sorted(glob.glob("data/synth/train_camera/dive110[0-7]")),
                    help="the net's training dives (their GT frames' statistics are the target)")
    ap.add_argument("--video", type=Path, default=REEF / "demo_input.mp4")
    ap.add_argument("--fps", type=float, default=6.0, help="real frames a second for the dive's statistics")
    ap.add_argument("--camera", default="hero10-linear-housing")
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--splits", nargs="+", choices=sorted(SPLIT), default=["choose"],
                    help="which labelled frames to score (choose before report: docs/decisions.md)")
    ap.add_argument("--synthetic", type=Path, default=None,
                    help="a rendered dive instead: its own statistics, scored on its GT labels")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    import torch

    from export.data import load_video
    from export.onnx_export import SegmentWrapper, export_graph, load_checkpoint, segment_metadata, set_metadata

    if not args.reference:
        raise SystemExit("no reference dives: render them with python -m export.make_dataset --camera-train")
    base = resolve(args.base, "segment")
    W, H = base.input_size
    reference = colour_statistics(np.concatenate([synthetic_frames(Path(d), (W, H)) for d in args.reference]),
                                  args.space)
    if args.synthetic is not None:
        frames = synthetic_frames(args.synthetic, (W, H))
        name = args.synthetic.name
    else:
        if not (REEF / "demo_points.csv").exists():
            raise SystemExit(f"{REEF} is not here: the real scores need the clip and its points")
        frames = load_video(args.video, (W, H), args.fps, args.cache, profile(args.camera)).frames
        name = args.video.name
    source = colour_statistics(frames, args.space)
    net, meta, _ = load_checkpoint("segment", args.checkpoint)
    wrapper = transfer_wrapper(SegmentWrapper(net), args.space, source, reference)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"segment_{args.space}_{name}.onnx"
    export_graph(wrapper, torch.from_numpy(np.ascontiguousarray(frames[:1])), path, "image", ["probs"],
                 {"image": {0: "batch"}, "probs": {0: "batch"}})
    how = f"{name}'s colours mapped onto its training dives' ({args.space}, {len(frames)} frames' statistics)"
    md = segment_metadata({**meta, "size": [W, H]}, f"{base.trained_on}; {how}",
                          base.metadata["reeffield.patch"], float(base.metadata["reeffield.overlap"]))
    set_metadata(path, md)
    stats = {"reference": [r.round(2).tolist() for r in reference], "dive": [s.round(2).tolist() for s in source]}
    rows = {}
    if args.synthetic is not None:
        for label, model in (("as shipped", args.base), (args.space, str(path))):
            r = evaluate_segmentation(model, [args.synthetic], every=3, flip=True)
            rows[label] = {k: r[k] for k in ("pixel_accuracy", "mean_class_accuracy")}
    else:
        for label, model in (("as shipped", args.base), (args.space, str(path))):
            for split in args.splits:
                s = score_model(model, SPLIT[split])["sand_vs_hard"]
                rows[f"{label} / {split}"] = {k: s[k] for k in ("points", "accuracy", "sand_recall", "sand_precision",
                                                                 "hard_recall")}
    print(json.dumps({"statistics (mean, std)": stats, "scores": rows}, indent=2))
    (args.out / f"scores_{args.space}_{name}.json").write_text(json.dumps({"statistics": stats, "scores": rows},
                                                                          indent=2) + "\n")


if __name__ == "__main__":
    main()
