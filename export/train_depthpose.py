"""Train the depth–pose network: self-supervised SfM on any videos, supervised where GT exists.

    # on your own dives (no labels): the paper's method
    python -m export.train_depthpose --videos dives/*.MP4 --out runs/dp --camera hero10-linear-housing
    # the shipped default (synthetic dives with GT depth and poses)
    python -m export.train_depthpose --dives data/synth/train/* --val data/synth/val/* --out runs/dp \
        --sup-depth 1 --sup-pose 1

Checkpoints (``last.pt`` every ``--save-every`` steps, ``best.pt`` on validation AbsRel) make the
run resumable: the same command picks up where it stopped.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from reeffield.camera import Camera, profile

from .data import WindowDataset, load_synth_dive, load_video
from .losses import LossWeights, depthpose_distillation, window_loss
from .nets import ACTIVATIONS, DepthPoseNet, load_imagenet, normalise
from .training import Run, add_common_args, load_init, parse_size


def batch_forward(net, batch):
    frames = batch["frames"]  # [B, N, H, W, 3] uint8
    x = normalise(frames)  # [B, N, 3, H, W]
    depth, unc, pose = net(x)
    imgs = frames.float().movedim(-1, 2) / 255.0
    return imgs, depth, unc, pose


# GT depth range scored by validation, metres. Below it: a fish brushing the housing, which no depth
# network sees (relative errors in the hundreds). On the camera-like validation dive 2100 fish fill
# much of 5 of its 120 GT frames from 6 mm on (2.4% of the pixels); scored, they made the shipped
# net's validation AbsRel 2.64 instead of 0.57, and a fine-tune's checkpoints were ranked by them.
EVAL_DEPTH_M = (0.1, 15.0)


def depth_scores(depth: torch.Tensor, gt: torch.Tensor) -> tuple[float, float]:
    """(AbsRel, share of pixels with max(d/gt, gt/d) < 1.25) over the GT pixels in EVAL_DEPTH_M;
    depth and gt in metres, any shape (gt 0 = none)."""
    m = (gt > EVAL_DEPTH_M[0]) & (gt < EVAL_DEPTH_M[1])
    d, g = depth[m], gt[m]
    ratio = torch.maximum(d / g, g / d.clamp(min=1e-3))
    return float(((d - g).abs() / g).mean()), float((ratio < 1.25).float().mean())


def scaled_absrel(depth: torch.Tensor, gt: torch.Tensor, region: torch.Tensor | None = None) -> float:
    """AbsRel after scaling each frame's depth by the median of gt / depth over its scored pixels:
    the shape of the depth, which is what a map scaled by markers or a tape sees. depth, gt --
    [..., H, W] in metres (gt 0 = none); region (bool, like gt): score only these pixels (the scale
    still comes from all); frames with no scored pixel are left out."""
    d = depth.reshape(-1, *depth.shape[-2:])
    g = gt.reshape(-1, *gt.shape[-2:])
    r = None if region is None else region.reshape(-1, *gt.shape[-2:])
    errs = []
    for i, (di, gi) in enumerate(zip(d, g)):
        m = (gi > EVAL_DEPTH_M[0]) & (gi < EVAL_DEPTH_M[1])
        scored = m if r is None else m & r[i]
        if not bool(scored.any()):
            continue
        s = (gi[m] / di[m].clamp(min=1e-3)).median()
        errs.append(((s * di[scored] - gi[scored]).abs() / gi[scored]).mean())
    return float(torch.stack(errs).mean()) if errs else float("nan")


def depth_steps(gt: torch.Tensor, jump: float = 0.15, radius: int = 2) -> torch.Tensor:
    """Pixels within ``radius`` of a step in the GT depth (neighbours whose log depths differ by more
    than ``jump``: a colony's edge against the seabed behind it), bool like gt [..., H, W] (0 = none)."""
    g = gt.reshape(-1, 1, *gt.shape[-2:])
    lg = torch.log(g.clamp(min=1e-4))
    ok = g > 0
    step = torch.zeros_like(ok)
    sx = ((lg[..., :, 1:] - lg[..., :, :-1]).abs() > jump) & ok[..., :, 1:] & ok[..., :, :-1]
    sy = ((lg[..., 1:, :] - lg[..., :-1, :]).abs() > jump) & ok[..., 1:, :] & ok[..., :-1, :]
    step[..., :, 1:] |= sx
    step[..., :, :-1] |= sx
    step[..., 1:, :] |= sy
    step[..., :-1, :] |= sy
    near = torch.nn.functional.max_pool2d(step.float(), 2 * radius + 1, stride=1, padding=radius) > 0
    return near.reshape(gt.shape)


VAL_BATCHES = 50  # validation batches per checkpoint


def spread_windows(dataset, n: int):
    """At most n windows evenly spaced over the dataset, so that every validation dive is scored
    (its first n windows would be the first dive or two: a 12 s dive has 116)."""
    if len(dataset) <= n:
        return dataset
    return Subset(dataset, np.linspace(0, len(dataset) - 1, n).round().astype(int).tolist())


@torch.no_grad()
def evaluate(net, loader, max_batches: int = VAL_BATCHES) -> dict:
    """Depth AbsRel / delta<1.25 against GT (no rescaling: the net is trained in metres; see
    depth_scores), the AbsRel of each frame's depth scaled to GT (scaled_absrel), the same near
    the GT's depth steps alone (depth_steps: colony edges) and the mean relative pose translation
    error."""
    net.eval()
    absrel, delta, scaled, edges, trans = [], [], [], [], []
    for b, batch in enumerate(loader):
        if b >= max_batches:
            break
        _, depth, _, pose = batch_forward(net, batch)
        a, d1 = depth_scores(depth, batch["depth"])
        absrel.append(a)
        delta.append(d1)
        scaled.append(scaled_absrel(depth, batch["depth"]))
        edges.append(scaled_absrel(depth, batch["depth"], depth_steps(batch["depth"])))
        t_gt = batch["pose"][:, :, :3, 3]
        trans.append(((pose[:, :, :3, 3] - t_gt).norm(dim=-1) / t_gt.norm(dim=-1).clamp(min=1e-4)).mean().item())
    net.train()
    return {"absrel": float(np.mean(absrel)), "delta1": float(np.mean(delta)), "absrel_scaled": float(np.nanmean(scaled)),
            "absrel_scaled_steps": float(np.nanmean(edges)),
            "pose_trans_rel": float(np.mean(trans))}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="*", default=[], help="reeffield synth folders (with GT)")
    ap.add_argument("--videos", nargs="*", default=[], help="any dive videos (self-supervised only)")
    ap.add_argument("--val", nargs="*", default=[], help="synthetic dives for validation")
    ap.add_argument("--camera", default="hero10-linear-housing", help="profile or JSON of the videos' camera")
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--fps", type=float, default=10.0, help="frame rate of the windows from --videos")
    ap.add_argument("--seq-backbone", default=None)
    ap.add_argument("--sup-depth", type=float, default=0.0, help="weight of the GT depth term (0 = self-supervised)")
    ap.add_argument("--sup-pose", type=float, default=0.0, help="weight of the GT pose term")
    ap.add_argument("--sup-grad", type=float, default=0.0,
                    help="weight of the gradient matching of the log-depth residual against GT (sharper depth steps)")
    ap.add_argument("--rank-by", choices=("absrel", "absrel_scaled"), default="absrel",
                    help="validation score best.pt keeps: metric AbsRel, or that of each frame scaled to GT "
                         "(the depth's shape: a map takes its scale from markers or the tape)")
    ap.add_argument("--act", choices=ACTIVATIONS, default="elu",
                    help="the depth decoder's nonlinearity (relu, clamp = max(x, -1): fused into the convolutions "
                         "by onnxruntime)")
    ap.add_argument("--freeze-encoders", action="store_true",
                    help="train the depth decoder alone: both encoders and the pose decoder keep their weights "
                         "and BatchNorm statistics (the net's poses stay those of --init)")
    ap.add_argument("--distil", type=Path, default=None,
                    help="a depth-pose checkpoint whose outputs the net is also pulled towards (e.g. the net it "
                         "starts from, when --act changes it)")
    ap.add_argument("--distil-weight", type=float, default=1.0)
    add_common_args(ap, size="320x192", batch=4, lr=1e-4, steps=20000, save_every=200)
    return ap


def load_teacher(path: Path) -> tuple[DepthPoseNet, dict]:
    """A depth-pose checkpoint's net (the decoder its metadata names), frozen in eval mode, and its metadata."""
    from .onnx_export import load_checkpoint

    net, meta, _ = load_checkpoint("depthpose", path)
    net.requires_grad_(False)
    return net, meta


def main(argv=None) -> None:
    ap = parser()
    args = ap.parse_args(argv)
    if args.distil is not None and not args.distil.is_file():
        ap.error(f"--distil {args.distil}: not a file (give a depth-pose checkpoint)")
    if args.distil_weight < 0:
        ap.error("--distil-weight cannot be negative")

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    size = parse_size(args.size)
    cam = Camera.from_json(args.camera) if args.camera.endswith(".json") else profile(args.camera)
    clips = [load_synth_dive(Path(d), size, args.cache) for d in args.dives]
    clips += [load_video(Path(v), size, args.fps, args.cache, cam) for v in args.videos]
    if not clips:
        ap.error("give --dives and/or --videos")
    loader = DataLoader(WindowDataset(clips, args.window, augment=True, seed=args.seed), batch_size=args.batch,
                        shuffle=True, drop_last=True, num_workers=0)
    val_loader = None
    if args.val:
        val = WindowDataset([load_synth_dive(Path(d), size, args.cache) for d in args.val], args.window, augment=False)
        val_loader = DataLoader(spread_windows(val, VAL_BATCHES * args.batch), batch_size=args.batch, shuffle=False,
                                num_workers=0)

    net = DepthPoseNet(args.window, args.backbone, args.seq_backbone, act=args.act)
    if args.imagenet:
        load_imagenet(net.frame_encoder, args.imagenet)
        load_imagenet(net.seq_encoder, args.imagenet)
    frozen_names = ["frame_encoder", "seq_encoder", "pose_decoder"] if args.freeze_encoders else []
    frozen = [getattr(net, n) for n in frozen_names]
    for module in frozen:
        module.requires_grad_(False)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=args.lr)
    weights = LossWeights(sup_depth=args.sup_depth, sup_pose=args.sup_pose, sup_grad=args.sup_grad)
    meta = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "weights": asdict(weights), "K": clips[0].K.tolist(), "window": args.window, "size": list(size),
            "backbone": args.backbone, "seq_backbone": args.seq_backbone or args.backbone,
            "act": args.act, "frozen": frozen_names,
            "trained_on": [c.name for c in clips]}
    if args.init:
        load_init(net, args.init, meta)
    teacher = None
    if args.distil is not None:
        teacher, t_meta = load_teacher(args.distil)
        if (t_meta["window"], t_meta["size"]) != (args.window, list(size)):
            ap.error(f"--distil {args.distil} takes windows of {t_meta['window']} at {t_meta['size']}, "
                     f"this run {args.window} at {list(size)}")
        meta["distilled_from"] = str(args.distil)
    run = Run(args, net, opt, meta, lr_floor=0.1, higher_is_better=False)
    if val_loader is not None:
        run.validate, run.metric = (lambda: evaluate(net, val_loader)), args.rank_by
    net.train()
    done = run.step >= args.steps
    while not done:
        for batch in loader:
            run.set_lr()
            for module in frozen:  # after validation's net.train(): their BatchNorm statistics stay
                module.eval()
            imgs, depth, unc, pose = batch_forward(net, batch)
            loss, terms = window_loss(imgs, depth, unc, pose, batch["K"], weights, batch["depth"], batch["pose"],
                                      batch["has_gt"])
            if teacher is not None:
                with torch.no_grad():
                    t_depth, t_unc, t_pose = teacher(normalise(batch["frames"]))
                held = depthpose_distillation(depth, unc, pose, t_depth, t_unc, t_pose)
                terms["distil"] = float(held.detach())
                loss = loss + args.distil_weight * held
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            if run.after_step(float(loss.detach()), terms):
                done = True
                break
    run.finish()


if __name__ == "__main__":
    main()
