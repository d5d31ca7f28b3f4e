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
import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from reeffield.camera import Camera, profile

from .data import WindowDataset, load_synth_dive, load_video
from .losses import LossWeights, window_loss
from .nets import DepthPoseNet, load_imagenet, normalise


def parse_size(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def batch_forward(net, batch):
    frames = batch["frames"]  # [B, N, H, W, 3] uint8
    x = normalise(frames)  # [B, N, 3, H, W]
    depth, unc, pose = net(x)
    imgs = frames.float().movedim(-1, 2) / 255.0
    return imgs, depth, unc, pose


@torch.no_grad()
def evaluate(net, loader, max_batches: int = 50) -> dict:
    """Depth AbsRel / delta<1.25 against GT (no rescaling: the net is trained in metres) and the
    mean relative pose translation error."""
    net.eval()
    absrel, delta, trans = [], [], []
    for b, batch in enumerate(loader):
        if b >= max_batches:
            break
        _, depth, _, pose = batch_forward(net, batch)
        gt = batch["depth"]
        m = (gt > 0) & (gt < 15)
        absrel.append(((depth - gt).abs() / gt.clamp(min=1e-3))[m].mean().item())
        ratio = torch.maximum(depth / gt.clamp(min=1e-3), gt / depth.clamp(min=1e-3))
        delta.append((ratio[m] < 1.25).float().mean().item())
        t_gt = batch["pose"][:, :, :3, 3]
        trans.append(((pose[:, :, :3, 3] - t_gt).norm(dim=-1) / t_gt.norm(dim=-1).clamp(min=1e-4)).mean().item())
    net.train()
    return {"absrel": float(np.mean(absrel)), "delta1": float(np.mean(delta)), "pose_trans_rel": float(np.mean(trans))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", nargs="*", default=[], help="reeffield synth folders (with GT)")
    ap.add_argument("--videos", nargs="*", default=[], help="any dive videos (self-supervised only)")
    ap.add_argument("--val", nargs="*", default=[], help="synthetic dives for validation")
    ap.add_argument("--camera", default="hero10-linear-housing", help="profile or JSON of the videos' camera")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--size", default="320x192")
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--fps", type=float, default=10.0, help="frame rate of the windows from --videos")
    ap.add_argument("--backbone", default="light")
    ap.add_argument("--seq-backbone", default=None)
    ap.add_argument("--imagenet", type=Path, default=None, help="local torchvision ImageNet weights")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--minutes", type=float, default=0, help="stop after this much wall time (0 = no limit)")
    ap.add_argument("--sup-depth", type=float, default=0.0)
    ap.add_argument("--sup-pose", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--save-every", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    size = parse_size(args.size)
    cam = Camera.from_json(args.camera) if args.camera.endswith(".json") else profile(args.camera)
    clips = [load_synth_dive(Path(d), size, args.cache) for d in args.dives]
    clips += [load_video(Path(v), size, args.fps, args.cache, cam) for v in args.videos]
    if not clips:
        ap.error("give --dives and/or --videos")
    train = WindowDataset(clips, args.window, augment=True, seed=args.seed)
    loader = DataLoader(train, batch_size=args.batch, shuffle=True, drop_last=True, num_workers=0)
    val_loader = None
    if args.val:
        val = WindowDataset([load_synth_dive(Path(d), size, args.cache) for d in args.val], args.window, augment=False)
        val_loader = DataLoader(val, batch_size=args.batch, shuffle=False, num_workers=0)

    net = DepthPoseNet(args.window, args.backbone, args.seq_backbone)
    if args.imagenet:
        load_imagenet(net.frame_encoder, args.imagenet)
        load_imagenet(net.seq_encoder, args.imagenet)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    weights = LossWeights(sup_depth=args.sup_depth, sup_pose=args.sup_pose)
    args.out.mkdir(parents=True, exist_ok=True)
    step, best = 0, math.inf
    ckpt = args.out / "last.pt"
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        step, best = state["step"], state["best"]
        print(f"resumed at step {step}", flush=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    meta = {"config": config, "weights": asdict(weights), "K": clips[0].K.tolist(), "window": args.window,
            "size": list(size), "backbone": args.backbone, "seq_backbone": args.seq_backbone or args.backbone,
            "trained_on": [c.name for c in clips]}
    (args.out / "meta.json").write_text(json.dumps(meta, indent=2))
    log = open(args.out / "log.jsonl", "a")
    t0 = time.time()
    net.train()
    done = False
    while not done:
        for batch in loader:
            # cosine decay over the planned steps
            for g in opt.param_groups:
                g["lr"] = args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(step, args.steps) / args.steps)))
            imgs, depth, unc, pose = batch_forward(net, batch)
            loss, terms = window_loss(imgs, depth, unc, pose, batch["K"], weights, batch["depth"], batch["pose"],
                                      batch["has_gt"])
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            step += 1
            if step % 20 == 0:
                rec = {"step": step, "loss": float(loss), **terms, "min": round((time.time() - t0) / 60, 2)}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                print(rec, flush=True)
            out_of_time = args.minutes and (time.time() - t0) / 60 > args.minutes
            if step % args.save_every == 0 or step >= args.steps or out_of_time:
                metrics = evaluate(net, val_loader) if val_loader else {}
                if metrics:
                    log.write(json.dumps({"step": step, "val": metrics}) + "\n")
                    log.flush()
                    print("val", metrics, flush=True)
                    if metrics["absrel"] < best:
                        best = metrics["absrel"]
                        torch.save({"model": net.state_dict(), "step": step, "val": metrics, "meta": meta},
                                   args.out / "best.pt")
                state = {"model": net.state_dict(), "optim": opt.state_dict(), "step": step, "best": best, "meta": meta}
                torch.save(state, args.out / "last.pt.tmp")
                (args.out / "last.pt.tmp").replace(ckpt)
            if step >= args.steps or out_of_time:
                done = True
                break
    if not (args.out / "best.pt").exists():
        torch.save({"model": net.state_dict(), "step": step, "val": {}, "meta": meta}, args.out / "best.pt")


if __name__ == "__main__":
    main()
