"""Train a segmentation net that transfers from the synthetic world to real reef video.

    python -m export.train_transfer --dives data/synth/train_camera/* \\
        --real ../shared/data/reef/demo_input.mp4 \\
        --tflite ../shared/data/pretrained/mobilenet_v2_1.0_224_quant.tflite --out runs/seg_transfer

What it does against the synthetic-to-real gap (docs/decisions.md has what each measured):
- an ImageNet MobileNetV2 encoder (dequantised TFLite), its lower half (stem and blocks 0-5, strides
  2-8) frozen: ImageNet's texture features are kept, not re-learnt from synthetic textures;
- Fourier domain adaptation: the low-frequency amplitude of a random real frame replaces the
  synthetic image's (``--fda`` probability, ``--fda-beta`` band), so colour cast, haze and
  illumination gradients look like the real water's;
- underwater photometric augmentation: blue-green cast, haze towards a water colour, blur, noise;
- optional real-looking sand (``--sand-look`` probability): the synthetic sand's pixels, found by
  their GT label, made what real sand is under water: the brightest, smoothest surface in view,
  with faint broad ripples (real sand is read as rubble by nets that saw only the synthetic sand);
- optional self-training (``--pseudo-rounds``): the net's confident labels on real frames
  (flip-averaged, probability >= ``--pseudo-threshold``) join the training set.

Training runs on a feature cache: each augmented sample goes once through the frozen lower encoder
and its stride-4/8 features are kept (fp16), so a step costs only the upper encoder and the
decoder — what makes this fit two CPU cores. The checkpoint has the layout of train_segment's
(``best.pt`` = the last step; ``python -m export.onnx_export segment`` exports it).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from reeffield import classes as C
from reeffield.camera import profile

from .data import SegDataset, load_synth_dive, load_video
from .mobilenet import freeze_below, load_tflite
from .nets import SegNet, normalise
from .train_segment import SYNTH_CLASSES, frequency_weights
from .training import parse_size

FROZEN_BLOCKS = 6  # stem + blocks 0-5: the encoder up to stride 8
SAND_CHANNEL = SYNTH_CLASSES.index(C.SAND)


def fda(image: np.ndarray, style: np.ndarray, beta: float) -> np.ndarray:
    """Fourier domain adaptation (Yang & Soatto 2020): ``image``'s spectrum with the amplitudes of
    its lowest frequencies (a centred square of side 2 beta min(H, W)) taken from ``style``; both
    (H, W, 3) u1 of one size."""
    src = np.fft.fft2(image.astype(np.float32), axes=(0, 1))
    amp_style = np.abs(np.fft.fft2(style.astype(np.float32), axes=(0, 1)))
    amp, phase = np.abs(src), np.angle(src)
    H, W = image.shape[:2]
    b = max(1, int(math.floor(min(H, W) * beta)))
    amp = np.fft.fftshift(amp, axes=(0, 1))
    amp_style = np.fft.fftshift(amp_style, axes=(0, 1))
    cy, cx = H // 2, W // 2
    amp[cy - b:cy + b, cx - b:cx + b] = amp_style[cy - b:cy + b, cx - b:cx + b]
    amp = np.fft.ifftshift(amp, axes=(0, 1))
    out = np.fft.ifft2(amp * np.exp(1j * phase), axes=(0, 1)).real
    return np.clip(out, 0, 255).astype(np.uint8)


def underwater(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blue-green cast, haze towards a water colour, blur and sensor noise, each drawn at random."""
    x = image.astype(np.float32)
    if rng.random() < 0.6:  # cast: red absorbed first
        x *= np.array([rng.uniform(0.6, 1.0), rng.uniform(0.9, 1.1), rng.uniform(0.95, 1.2)], np.float32)
    if rng.random() < 0.5:  # haze / backscatter
        water = np.array([rng.uniform(20, 90), rng.uniform(110, 190), rng.uniform(150, 230)], np.float32)
        t = rng.uniform(0.6, 0.95)
        x = t * x + (1 - t) * water
    if rng.random() < 0.4:
        s = rng.uniform(0.4, 1.5)
        x = cv2.GaussianBlur(x, (0, 0), s)
    if rng.random() < 0.4:
        x += rng.normal(0, rng.uniform(1, 6), x.shape).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)


def real_sand(image: np.ndarray, sand: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``image`` (H, W, 3) u1 with the pixels where ``sand`` (H, W) bool made to look like real
    sand under water: blurred (fine texture gone), lifted towards a pale, bright tone above the
    frame's other surfaces, with a faint ripple of 8-24 px period in a random direction. The
    transition is feathered over a few pixels so no hard edge marks the label boundary."""
    if not sand.any():
        return image
    x = image.astype(np.float32)
    smooth = cv2.GaussianBlur(x, (0, 0), rng.uniform(1.5, 3.5))
    lum = x.mean(axis=2)
    # target brightness: above most of the frame (sand is the brightest benthos in real footage)
    bright = np.percentile(lum, rng.uniform(85, 99)) * rng.uniform(1.0, 1.25)
    tint = np.array([rng.uniform(0.92, 1.05), 1.0, rng.uniform(0.95, 1.1)], np.float32)
    own = smooth / np.maximum(smooth.mean(axis=2, keepdims=True), 1.0)  # keep some of its own hue
    tone = np.clip(bright, 120, 250) * (0.5 * own + 0.5 * tint)
    H, W = sand.shape
    theta, period = rng.uniform(0, np.pi), rng.uniform(8, 24)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ripple = 1 + rng.uniform(0.01, 0.05) * np.sin(2 * np.pi * (xx * np.cos(theta) + yy * np.sin(theta)) / period)
    keep = rng.uniform(0.15, 0.4)  # share of the original (shaded, shadowed) sand kept
    sandy = (keep * smooth + (1 - keep) * tone) * ripple[..., None]
    alpha = cv2.GaussianBlur(sand.astype(np.float32), (0, 0), 1.5)[..., None]
    return np.clip(alpha * sandy + (1 - alpha) * x, 0, 255).astype(np.uint8)


@torch.no_grad()
def lower_features(net: SegNet, images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 (B, H, W, 3) -> the frozen encoder's stride-4 and stride-8 features, fp16."""
    enc = net.encoder
    x = F.relu6(enc.stem(normalise(torch.from_numpy(np.ascontiguousarray(images)))))
    f4 = f8 = None
    for i in range(FROZEN_BLOCKS):
        x = enc.blocks[i](x)
        if i == 2:
            f4 = x
        if i == 5:
            f8 = x
    return f4.half(), f8.half()


class FeatureCache:
    """Cached (f4, f8, target) triples; targets are channel indices (255 = ignore) at stride 4."""

    def __init__(self):
        self.f4, self.f8, self.target, self.kind = [], [], [], []

    def add(self, f4, f8, target: np.ndarray, kind: str) -> None:
        """target (H, W) at the input size; kept at stride 4 (each 4x4 cell's centre pixel), where
        the decoder's logits are before their bilinear upsampling."""
        self.f4.append(f4)
        self.f8.append(f8)
        self.target.append(torch.from_numpy(np.ascontiguousarray(target[2::4, 2::4]).astype(np.int64)))
        self.kind.append(kind)

    def __len__(self) -> int:
        return len(self.target)

    def batch(self, idx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (torch.stack([self.f4[i] for i in idx]).float(), torch.stack([self.f8[i] for i in idx]).float(),
                torch.stack([self.target[i] for i in idx]))


def synthetic_samples(net, dives, size, n, real_styles, args, cache: FeatureCache, rng, log) -> None:
    arrays = []
    for d in dives:
        clip = load_synth_dive(Path(d), parse_size(args.source_size), args.cache)
        arrays.append((clip.frames, clip.labels))
    ds = SegDataset(size, SYNTH_CLASSES, arrays, augment=True, seed=args.seed, scale_range=(0.7, 1.3))
    order = rng.permutation(len(ds))[:n] if n <= len(ds) else rng.integers(0, len(ds), n)
    t0 = time.time()
    chunk = []
    for k, i in enumerate(order):
        item = ds[int(i)]
        img = item["image"].numpy()
        if args.sand_look > 0 and rng.random() < args.sand_look:
            img = real_sand(img, item["target"].numpy() == SAND_CHANNEL, rng)
        if real_styles is not None and rng.random() < args.fda:
            style = real_styles[rng.integers(len(real_styles))]
            img = fda(img, style, rng.uniform(0.005, args.fda_beta))
        img = underwater(img, rng)
        chunk.append((img, item["target"].numpy()))
        if len(chunk) == 16 or k == len(order) - 1:
            f4, f8 = lower_features(net, np.stack([c[0] for c in chunk]))
            for j, (_, t) in enumerate(chunk):
                cache.add(f4[j], f8[j], t, "synthetic")
            chunk = []
        if (k + 1) % 500 == 0:
            log({"cached": k + 1, "of": n, "min": round((time.time() - t0) / 60, 2)})


@torch.no_grad()
def pseudo_labels(net, real: np.ndarray, threshold: float, batch: int = 8) -> tuple[np.ndarray, float]:
    """The net's flip-averaged labels on real frames (F, H, W, 3) at the input size; pixels below
    ``threshold`` probability are 255 (ignored). Returns (targets, fraction kept)."""
    net.eval()
    out = []
    for s in range(0, len(real), batch):
        x = normalise(torch.from_numpy(np.ascontiguousarray(real[s:s + batch])))
        p = torch.softmax(net(x), 1) + torch.softmax(net(x.flip(3)), 1).flip(3)
        conf, lab = (p / 2).max(1)
        lab[conf < threshold] = 255
        out.append(lab.numpy().astype(np.uint8))
    net.train()
    t = np.concatenate(out)
    return t, float((t != 255).mean())


def channel_weights(targets, n: int, power: float) -> torch.Tensor:
    """Cross-entropy weights (train_segment.frequency_weights) from channel-index targets."""
    counts = np.zeros(n, np.float64)
    for t in targets:
        v = t.numpy().ravel()
        counts += np.bincount(v[v != 255], minlength=n)[:n]
    return torch.from_numpy(frequency_weights(counts, power)).float()


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="+", required=True, help="synthetic dives (reeffield synth) with GT labels")
    ap.add_argument("--real", nargs="*", default=[], help="real, unlabelled reef videos (style and self-training)")
    ap.add_argument("--real-camera", default="hero10-linear-housing", help="their camera profile (rectified as map does)")
    ap.add_argument("--tflite", type=Path, required=True, help="ImageNet MobileNetV2 TFLite file (encoder init)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--size", default="384x224", help="network input W x H")
    ap.add_argument("--source-size", default="640x360", help="synthetic frames are decoded at this size")
    ap.add_argument("--samples", type=int, default=3000, help="augmented synthetic samples in the feature cache")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3, help="decoder learning rate (the upper encoder gets 1/5)")
    ap.add_argument("--balance", type=float, default=0.5)
    ap.add_argument("--fda", type=float, default=0.7, help="probability of a Fourier style swap from a real frame")
    ap.add_argument("--fda-beta", type=float, default=0.03)
    ap.add_argument("--sand-look", type=float, default=0.0,
                    help="probability that a sample's sand is made to look like real sand (real_sand)")
    ap.add_argument("--real-fps", type=float, default=6.0, help="frames a second taken from each real video")
    ap.add_argument("--pseudo-rounds", type=int, default=0, help="self-training rounds on the real frames")
    ap.add_argument("--pseudo-threshold", type=float, default=0.8)
    ap.add_argument("--pseudo-weight", type=float, default=0.5, help="share of each batch from real frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    return ap


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    logf = open(args.out / "log.jsonl", "a")

    def log(entry):
        logf.write(json.dumps(entry) + "\n")
        logf.flush()
        print(entry, flush=True)

    size = parse_size(args.size)
    net = SegNet(len(SYNTH_CLASSES), "mobilenetv2")
    init = load_tflite(net.encoder, args.tflite)
    freeze_below(net.encoder, FROZEN_BLOCKS)
    cam = profile(args.real_camera)
    real = None
    if args.real:
        real = np.concatenate([load_video(Path(v), size, args.real_fps, args.cache, cam).frames for v in args.real])
        log({"real_frames": len(real)})
    t0 = time.time()
    cache = FeatureCache()
    synthetic_samples(net, args.dives, size, args.samples, real, args, cache, rng, log)
    log({"cache": len(cache), "min": round((time.time() - t0) / 60, 2)})
    weight = channel_weights(cache.target, len(SYNTH_CLASSES), args.balance) if args.balance > 0 else None
    upper = [p for p in net.encoder.parameters() if p.requires_grad]
    opt = torch.optim.Adam([{"params": list(net.decoder.parameters()), "lr": args.lr},
                            {"params": upper, "lr": args.lr / 5}])
    base = [g["lr"] for g in opt.param_groups]
    rounds = args.pseudo_rounds if real is not None else 0
    round_every = args.steps // (rounds + 1)
    real_cache: FeatureCache | None = None
    net.train()
    synth_idx = np.arange(len(cache))
    for step in range(1, args.steps + 1):
        frac = (step - 1) / args.steps
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        n_real = int(round(args.batch * args.pseudo_weight)) if real_cache is not None else 0
        idx = rng.choice(synth_idx, args.batch - n_real, replace=False)
        f4, f8, tgt = cache.batch(idx)
        if n_real:
            r4, r8, rt = real_cache.batch(rng.choice(len(real_cache), n_real, replace=False))
            f4, f8, tgt = torch.cat([f4, r4]), torch.cat([f8, r8]), torch.cat([tgt, rt])
        logits = net.decoder.forward_from(net.encoder, f4, f8)
        loss = F.cross_entropy(logits, tgt, weight=weight, ignore_index=255)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 20 == 0:
            log({"step": step, "loss": float(loss.detach()), "real": n_real, "min": round((time.time() - t0) / 60, 2)})
        if rounds and step % round_every == 0 and step < args.steps:
            targets, kept = pseudo_labels(net, real, args.pseudo_threshold)
            real_cache = FeatureCache()
            for s in range(0, len(real), 16):
                a4, a8 = lower_features(net, real[s:s + 16])
                for j in range(len(a4)):
                    real_cache.add(a4[j], a8[j], targets[s + j], "real")
            log({"step": step, "pseudo_labels": len(real_cache), "kept_fraction": round(kept, 3)})
    meta = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "class_ids": SYNTH_CLASSES, "size": list(size), "backbone": "mobilenetv2", "act": "relu",
            "imagenet_init": init, "frozen_blocks": FROZEN_BLOCKS,
            "domain": "synthetic+real" if args.real else "synthetic",
            "trained_on": [Path(d).name for d in args.dives] + [f"{Path(v).name} (unlabelled: style"
                                                                 f"{', self-training' if rounds else ''})"
                                                                 for v in args.real]}
    state = {"model": net.state_dict(), "step": args.steps, "val": {}, "meta": meta}
    torch.save(state, args.out / "best.pt.tmp")
    (args.out / "best.pt.tmp").replace(args.out / "best.pt")
    (args.out / "meta.json").write_text(json.dumps(meta, indent=2))
    log({"done": args.steps, "min": round((time.time() - t0) / 60, 2)})


if __name__ == "__main__":
    main()
