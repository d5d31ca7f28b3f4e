"""Train the benthic segmentation U-Net: pixel-wise cross-entropy that ignores unlabeled pixels.

    # Coralscapes (Cityscapes layout) or your own image + mask folders
    python -m export.train_segment --cityscapes /data/coralscapes --out runs/seg --backbone resnext50_32x4d --size 416x416
    # the shipped default: synthetic dives
    python -m export.train_segment --dives data/synth/train/* --val data/synth/val/* --out runs/seg

Resumable from ``last.pt``; ``best.pt`` keeps the best validation mean class accuracy.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from reeffield import classes as C

from .data import SegDataset, cityscapes_pairs, folder_pairs, load_synth_dive
from .nets import ImageStatsNorm, SegNet, load_imagenet, normalise, per_image_statistics
from .training import Run, add_common_args, load_init, parse_size

# the channel-index code of a partial label ("any class of a group") in training targets
PARTIAL_TARGET = 254

# the classes a synthetic dive can show (reeffield.synth)
SYNTH_CLASSES = sorted({C.SEAGRASS_ID, C.SAND, C.TRANSECT_TOOLS, C.FISH, C.ALGAE_SUBSTRATE, C.HARD_SUBSTRATE,
                        C.BACKGROUND, C.TRANSECT_LINE, C.MASSIVE_BLEACHED, C.MASSIVE_ALIVE, C.RUBBLE,
                        C.BRANCHING_BLEACHED, C.BRANCHING_DEAD, C.BRANCHING_ALIVE, C.MASSIVE_DEAD, C.TABLE_ALIVE,
                        C.TABLE_DEAD})


@torch.no_grad()
def evaluate(net, loader, n_classes: int, max_batches: int = 100) -> dict:
    """Pixel accuracy, mean class accuracy and the confusion matrix (rows = truth)."""
    net.eval()
    conf = np.zeros((n_classes, n_classes), np.int64)
    for b, batch in enumerate(loader):
        if b >= max_batches:
            break
        pred = net(normalise(batch["image"])).argmax(1).numpy().ravel()
        tgt = batch["target"].numpy().ravel()
        keep = tgt != 255
        conf += np.bincount(tgt[keep] * n_classes + pred[keep], minlength=n_classes ** 2).reshape(n_classes, n_classes)
    net.train()
    per_class = conf.diagonal() / np.maximum(conf.sum(1), 1)
    present = conf.sum(1) > 0
    return {"pixel_acc": float(conf.diagonal().sum() / max(conf.sum(), 1)),
            "mean_class_acc": float(per_class[present].mean()) if present.any() else 0.0,
            "per_class": per_class.tolist(), "pixels": conf.sum(1).tolist(), "confusion": conf.tolist()}


def partial_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None,
                          group: torch.Tensor | None) -> torch.Tensor:
    """Cross-entropy over logits (B, C, H, W) and targets (B, H, W) of channel indices (255 = ignore),
    where ``PARTIAL_TARGET`` pixels name a group of channels (``group``: their indices) and score
    -log of the group's summed probability. Class pixels weigh ``weight[class]``, group pixels 1;
    the mean is over those weights, so without group pixels this is ``F.cross_entropy``'s."""
    logp = F.log_softmax(logits, 1)
    plain = (target != 255) & (target != PARTIAL_TARGET)
    safe = torch.where(plain, target, torch.zeros_like(target))
    nll = -logp.gather(1, safe[:, None])[:, 0]
    w = label_weights(target, weight) if weight is not None else torch.ones_like(nll)
    w = torch.where(plain, w, torch.zeros_like(w))
    total, norm = (nll * w).sum(), w.sum()
    if group is not None:
        in_group = target == PARTIAL_TARGET
        if in_group.any():
            g = -torch.logsumexp(logp[:, group], 1)
            total, norm = total + g[in_group].sum(), norm + in_group.sum()
    return total / norm.clamp(min=1e-12)


def pseudo_dataset(paths, size, class_ids, zoom, seed) -> tuple[SegDataset, list[str]]:
    """export.pseudo_label's frames as a SegDataset (the partial hard label kept as ``PARTIAL_TARGET``),
    and a line per file saying where its labels came from."""
    import json

    from .pseudo_label import HARD_GROUP

    arrays, sources = [], []
    for path in paths:
        z = np.load(path)
        arrays.append((z["frames"], z["labels"]))
        prov = json.loads(str(z["provenance"]))
        sources.append(f"{Path(prov['video']).name} frames {prov['frames']} (real, pseudo-labelled by "
                       f"{Path(prov['teacher']).name} sha256 {prov['teacher_sha256'][:12]})")
    return SegDataset(size, class_ids, arrays, augment=True, seed=seed + 1, scale_range=zoom,
                      passthrough={HARD_GROUP: PARTIAL_TARGET}), sources


class Tagged(torch.utils.data.Dataset):
    """``dataset``'s items with ``"real": real`` added (which samples a distillation term skips)."""

    def __init__(self, dataset, real: bool):
        self.dataset, self.real = dataset, real

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i):
        return {**self.dataset[i], "real": self.real}


def distillation(logits: torch.Tensor, teacher_logits: torch.Tensor, keep: torch.Tensor,
                 pixel_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the ``keep`` (B,) samples' pixels of KL(teacher || student), logits (B, C, H, W);
    with ``pixel_weight`` (B, H, W) the mean is weighted by it."""
    if not keep.any():
        return logits.sum() * 0.0
    kl = F.kl_div(F.log_softmax(logits[keep], 1), F.log_softmax(teacher_logits[keep], 1), log_target=True,
                  reduction="none").sum(1)
    if pixel_weight is None:
        return kl.mean()
    w = pixel_weight[keep]
    return (kl * w).sum() / w.sum().clamp(min=1e-12)


def label_weights(target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Per-pixel weights (B, H, W) of targets (B, H, W) of channel indices: ``weight[class]`` where a
    pixel names one class, 1 where it is ignored (255) or names a group."""
    plain = (target != 255) & (target != PARTIAL_TARGET)
    safe = torch.where(plain, target, torch.zeros_like(target))
    return torch.where(plain, weight[safe], torch.ones_like(weight[safe]))


def mixed_loader(train, real, share: float, batch: int) -> DataLoader:
    """Batches drawing ``real``'s samples with probability ``share`` and ``train``'s otherwise (each
    item tagged ``real``)."""
    from torch.utils.data import ConcatDataset, WeightedRandomSampler

    train, real = Tagged(train, False), Tagged(real, True)
    weights = np.concatenate([np.full(len(train), (1 - share) / len(train)), np.full(len(real), share / len(real))])
    sampler = WeightedRandomSampler(torch.from_numpy(weights), num_samples=len(train) + len(real), replacement=True)
    return DataLoader(ConcatDataset([train, real]), batch_size=batch, sampler=sampler, drop_last=True, num_workers=0)


def class_weights(arrays, class_ids: list[int], power: float) -> np.ndarray:
    """Per-channel weights frequency^-power (normalised to a pixel-weighted mean of 1), from the
    labels of the training arrays; classes never seen get the largest weight."""
    counts = np.zeros(256, np.float64)
    for _, labels in arrays:
        counts += np.bincount(labels[::4].ravel(), minlength=256)
    return frequency_weights(counts[class_ids], power)


def frequency_weights(counts: np.ndarray, power: float) -> np.ndarray:
    """Pixel counts per channel -> weights frequency^-power, normalised to a pixel-weighted mean of
    1; channels never seen get the largest weight."""
    freq = counts / max(counts.sum(), 1.0)
    w = np.where(freq > 0, np.maximum(freq, 1e-6) ** -power, 0.0)
    w[freq == 0] = w.max() if w.max() > 0 else 1.0
    return w / max((w * freq).sum(), 1e-12)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="*", default=[])
    ap.add_argument("--val", nargs="*", default=[])
    ap.add_argument("--cityscapes", type=Path, default=None, help="root of a Coralscapes/Cityscapes layout")
    ap.add_argument("--images", type=Path, default=None)
    ap.add_argument("--masks", type=Path, default=None)
    ap.add_argument("--classes", default=None, help="comma-separated class ids (default: synthetic classes, "
                                                     "or all Coralscapes ids with --cityscapes)")
    ap.add_argument("--balance", type=float, default=0.0,
                    help="weight classes by frequency^-balance in the cross-entropy (0 = plain, 0.5 = inverse sqrt)")
    ap.add_argument("--zoom-out", action="store_true",
                    help="crops below scale 1 zoom out past the frame (mirrored) instead of showing the whole frame")
    ap.add_argument("--source-size", default="512x288",
                    help="synthetic dives are decoded (rectified) at this W x H, and crops are cut from it")
    ap.add_argument("--zoom", default="0.5,1.4",
                    help="range of the random crops' zoom, relative to the whole frame fitted to the input "
                         "(below 1: the whole frame, unless --zoom-out). A zoom z shows what the runtime's "
                         "tiles of 1/z of the frame show, if the source size has the pixels for it")
    ap.add_argument("--real", nargs="*", default=[],
                    help="real, unlabelled reef videos: their frames' low-frequency amplitude restyles the training "
                         "crops (Fourier domain adaptation, export.train_transfer.fda), with underwater augmentation")
    ap.add_argument("--real-camera", default="hero10-linear-housing")
    ap.add_argument("--norm", choices=["batch", "image"], default="batch",
                    help="image: normalise with each image's own statistics (nets.ImageStatsNorm), not "
                         "BatchNorm's running ones; a --init net's BatchNorm weights carry over")
    ap.add_argument("--fda", type=float, default=0.7, help="probability of a Fourier style swap (with --real)")
    ap.add_argument("--fda-beta", type=float, default=0.03)
    ap.add_argument("--colour-standardise", choices=["rgb"], default=None,
                    help="map each dive's frames onto the colour statistics (per-channel mean and standard "
                         "deviation) of all the training dives together, as a per-dive colour transfer does at run time")
    ap.add_argument("--pseudo", nargs="*", default=[],
                    help="pseudo-labelled real frames (export.pseudo_label's .npz): trained on beside the dives, "
                         "their partial 'hard benthos' label through the group's summed probability")
    ap.add_argument("--pseudo-share", type=float, default=0.25,
                    help="the expected share of each batch drawn from the --pseudo frames")
    ap.add_argument("--distil", default=None,
                    help="a checkpoint (same classes) whose answers on the synthetic samples the student is held "
                         "to: + KL(it || student) per pixel (learning without forgetting, Li & Hoiem 2016)")
    ap.add_argument("--distil-weight", type=float, default=1.0)
    ap.add_argument("--distil-balance", action="store_true",
                    help="weight each pixel's distillation term by its labelled class's --balance weight, so "
                         "rare classes (fish, transect tools) are held as firmly as the cross-entropy trains them")
    ap.add_argument("--sand-look", type=float, default=0.0,
                    help="probability that a training crop's sand (by its GT label) is made to look like real "
                         "sand under water (export.train_transfer.real_sand): pale, smooth, faintly rippled")
    add_common_args(ap, size="384x224", batch=8, lr=1e-3, steps=10000, save_every=250)
    return ap


def real_restyler(videos, size, camera: str, cache: Path, p: float, beta: float):
    """restyle(img, rng) for SegDataset: a random real frame's Fourier style (probability ``p``), then
    underwater augmentation."""
    from reeffield.camera import profile

    from .data import load_video
    from .train_transfer import fda, underwater

    styles = np.concatenate([load_video(Path(v), size, 6.0, cache, profile(camera)).frames for v in videos])

    def restyle(img, rng):
        if rng.random() < p:
            img = fda(img, styles[rng.integers(len(styles))], rng.uniform(0.005, beta))
        return underwater(img, rng)

    return restyle, len(styles)


def standardise_colours(arrays: list) -> tuple[list, dict]:
    """Each dive's frames (the ``(frames [F, H, W, 3] u1, labels)`` pairs) mapped per RGB channel so
    that their mean and standard deviation are those of all the dives' frames together; returns the
    mapped pairs and that reference ``{"space": "rgb", "mean": [3], "std": [3]}``."""
    def moments(frames):
        total, sq, n = np.zeros(3), np.zeros(3), 0
        for s in range(0, len(frames), 32):
            v = frames[s:s + 32].reshape(-1, 3).astype(np.float64)
            total, sq, n = total + v.sum(0), sq + (v ** 2).sum(0), n + len(v)
        return total, sq, n

    per_dive = [moments(f) for f, _ in arrays]
    T, S, N = (sum(m[i] for m in per_dive) for i in range(3))
    ref_mean = T / N
    ref_std = np.sqrt(np.maximum(S / N - ref_mean ** 2, 1e-12))
    out = []
    for (frames, labels), (t, q, n) in zip(arrays, per_dive):
        mean = t / n
        std = np.sqrt(np.maximum(q / n - mean ** 2, 1e-12))
        gain, shift = (ref_std / std).astype(np.float32), (ref_mean - mean * ref_std / std).astype(np.float32)
        mapped = np.empty_like(frames)
        for s in range(0, len(frames), 32):
            mapped[s:s + 32] = np.clip(np.round(frames[s:s + 32] * gain + shift), 0, 255).astype(np.uint8)
        out.append((mapped, labels))
    return out, {"space": "rgb", "mean": ref_mean.tolist(), "std": ref_std.tolist()}


class SandLook(torch.utils.data.Dataset):
    """``dataset``'s samples, where with probability ``p`` the pixels labelled sand are given real
    sand's look (export.train_transfer.real_sand), after the crop's other augmentation."""

    def __init__(self, dataset: SegDataset, p: float, seed: int = 0):
        from .train_transfer import SAND_CHANNEL

        self.dataset, self.p, self.seed, self.sand = dataset, p, seed, SAND_CHANNEL

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i):
        from .train_transfer import real_sand

        item = self.dataset[i]
        rng = np.random.default_rng((self.seed, i, np.random.randint(1 << 30)))
        if rng.random() < self.p:
            sand = item["target"].numpy() == self.sand
            item["image"] = torch.from_numpy(real_sand(item["image"].numpy(), sand, rng))
        return item


def main(argv=None) -> None:
    ap = parser()
    args = ap.parse_args(argv)
    # the cheap checks before minutes of loading dives
    missing = [f for f in [*args.pseudo, *([args.distil] if args.distil else [])] if not Path(f).is_file()]
    if missing:
        ap.error(f"not a file: {missing[0]} (--pseudo takes export.pseudo_label's .npz, --distil a checkpoint)")
    if args.pseudo and not 0 < args.pseudo_share < 1:
        ap.error("--pseudo-share is a fraction between 0 and 1")
    if args.distil_weight < 0:
        ap.error("--distil-weight cannot be negative")
    if args.distil_balance and not (args.distil and args.balance > 0):
        ap.error("--distil-balance weights the --distil term by the --balance class weights: give both")

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    size = parse_size(args.size)
    if args.classes:
        class_ids = [int(c) for c in args.classes.split(",")]
    elif args.cityscapes or args.images:
        class_ids = [c.id for c in C.CORALSCAPES if c.id != 0]
    else:
        class_ids = SYNTH_CLASSES
    source = parse_size(args.source_size)
    zoom = tuple(float(z) for z in args.zoom.split(","))
    if len(zoom) != 2 or not 0 < zoom[0] <= zoom[1]:
        ap.error("--zoom takes two numbers LOW,HIGH with 0 < LOW <= HIGH")
    arrays = [(clip.frames, clip.labels) for clip in (load_synth_dive(Path(d), source, args.cache)
                                                      for d in args.dives)]
    colour_reference = None
    if args.colour_standardise:
        arrays, colour_reference = standardise_colours(arrays)
        print(f"colours standardised onto {colour_reference}", flush=True)
    files = []
    if args.cityscapes:
        files += cityscapes_pairs(args.cityscapes)
    if args.images and args.masks:
        files += folder_pairs(args.images, args.masks)
    restyle = None
    if args.real:
        restyle, n_styles = real_restyler(args.real, size, args.real_camera, args.cache, args.fda, args.fda_beta)
        print(f"restyling with {n_styles} real frames", flush=True)
    train = SegDataset(size, class_ids, arrays, files, augment=True, seed=args.seed, zoom_out=args.zoom_out,
                       scale_range=zoom, restyle=restyle)
    if not len(train):
        ap.error("no training samples: give --dives, --cityscapes or --images/--masks")
    if args.sand_look > 0:
        if class_ids != SYNTH_CLASSES:
            ap.error("--sand-look needs the synthetic classes (it finds sand by the synthetic label)")
        train = SandLook(train, args.sand_look, args.seed)
    pseudo_sources, group = [], None
    if args.pseudo:
        real, pseudo_sources = pseudo_dataset(args.pseudo, size, class_ids, zoom, args.seed)
        names = [C.CORALSCAPES.by_id(c).name for c in class_ids]
        from .pseudo_label import class_groups

        group = torch.tensor(class_groups(names)[1])
        loader = mixed_loader(train, real, args.pseudo_share, args.batch)
        print(f"{len(real)} pseudo-labelled real frames, {args.pseudo_share:.0%} of the samples", flush=True)
    else:
        loader = DataLoader(Tagged(train, False), batch_size=args.batch, shuffle=True, drop_last=True, num_workers=0)
    val_loader = None
    if args.val:
        val_arrays = []
        for d in args.val:
            clip = load_synth_dive(Path(d), source, args.cache)
            val_arrays.append((clip.frames[::3], clip.labels[::3]))
        val_loader = DataLoader(SegDataset(size, class_ids, val_arrays, augment=False), batch_size=args.batch)

    weight = None
    if args.balance > 0:
        weight = torch.from_numpy(class_weights(arrays, class_ids, args.balance)).float()
    net = SegNet(len(class_ids), args.backbone)
    if args.imagenet:
        load_imagenet(net.encoder, args.imagenet)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    meta = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "class_ids": class_ids, "size": list(size), "backbone": args.backbone, "act": "relu",
            "class_weights": None if weight is None else weight.tolist(),
            "trained_on": [Path(d).name for d in args.dives] + ([str(args.cityscapes)] if args.cityscapes else [])
            + [f"{Path(v).name} (unlabelled: style)" for v in args.real] + pseudo_sources,
            "domain": "synthetic+real" if args.real or args.pseudo else "synthetic", "colour_reference": colour_reference}
    if args.init:
        init_norm = torch.load(args.init, map_location="cpu", weights_only=True).get("meta", {}).get("norm", "batch")
        if init_norm == "image" and args.norm != "image":
            ap.error(f"--init {args.init} normalises with each image's statistics: add --norm image")
        if init_norm == "image":
            per_image_statistics(net)
        load_init(net, args.init, meta)
    if args.norm == "image" and not isinstance(net.encoder.bn1, ImageStatsNorm):
        per_image_statistics(net)  # after the init: its BatchNorm weights carry over, its running statistics go
    meta["norm"] = args.norm
    anchor = None
    if args.distil:
        from .adapt import load_net

        anchor, anchor_meta = load_net(Path(args.distil))
        if anchor_meta["class_ids"] != class_ids:
            ap.error(f"--distil {args.distil} has other classes than the student")
        for p in anchor.parameters():
            p.requires_grad_(False)
        meta["distilled_from"] = str(args.distil)
    run = Run(args, net, opt, meta, lr_floor=0.05, higher_is_better=True)
    if val_loader is not None:
        run.validate, run.metric = (lambda: evaluate(net, val_loader, len(class_ids))), "mean_class_acc"
    net.train()
    done = run.step >= args.steps
    while not done:
        for batch in loader:
            run.set_lr()
            x = normalise(batch["image"])
            logits = net(x)
            loss = partial_cross_entropy(logits, batch["target"], weight, group)
            if anchor is not None:
                with torch.no_grad():
                    held = anchor(x)
                pixel_weight = label_weights(batch["target"], weight) if args.distil_balance else None
                loss = loss + args.distil_weight * distillation(logits, held, ~batch["real"], pixel_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if run.after_step(float(loss.detach())):
                done = True
                break
    run.finish()


if __name__ == "__main__":
    main()
