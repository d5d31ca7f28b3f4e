"""A segmentation net's encoder made wider without changing what it computes (Net2WiderNet, Chen et
al. 2016, with zero outgoing weights): the trained net's weights sit in the leading channels of a
wider one, every weight from a new channel into an old one is zero, so the wide net's logits are the
trained net's exactly until training moves those weights. Capacity added where two training worlds
compete for one set of features, from a net that already knows one of them.

    python -m export.widen models/torch/segment_synthetic.pt --backbone light2x --out runs/seg_w1/init.pt
    python -m export.train_segment --init runs/seg_w1/init.pt --backbone light2x ...

Only the encoder widens: the decoder keeps its widths (and so the map's full-resolution cost), its
convolutions that read encoder features take the new channels in with zero weights. The checkpoint
written has the narrow one's metadata with the new backbone and ``widened_from`` (path, sha256, the
largest logit difference measured on random images).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from reeffield.models import sha256

from .nets import BACKBONES, SegNet


def embed_weights(narrow: nn.Module, wide: nn.Module) -> int:
    """Copy every parameter and buffer of ``narrow`` into the leading slice of the same-named tensor
    of ``wide`` (same module tree, each dimension at least as large), and zero what the old output
    channels would read from the new input channels. New output channels keep ``wide``'s own
    initialisation: nothing old reads them, so they change no output. Returns the tensors copied.

    The leading slice is where an old channel sits in the wide net only where every concatenation
    puts the widened tensor last (the U-Net's fuse convolutions: decoder channels, then the encoder's
    skip): true here because the decoder's widths do not change."""
    small = dict(narrow.state_dict())
    copied = 0
    with torch.no_grad():
        for name, big in wide.state_dict().items():
            if name not in small:
                raise ValueError(f"{name} is in the wide net but not in the narrow one: not the same architecture")
            old = small[name]
            if old.dim() != big.dim() or any(o > b for o, b in zip(old.shape, big.shape)):
                raise ValueError(f"{name}: {tuple(old.shape)} does not fit in {tuple(big.shape)}")
            if old.dim() >= 2:  # conv weight [out, in, k, k]: old outputs read nothing from new inputs
                big[:old.shape[0]] = 0
            big[tuple(slice(0, s) for s in old.shape)] = old  # a 0-d buffer: the empty index, the whole
            copied += 1
    return copied


def widen(checkpoint: Path, backbone: str, seed: int = 0) -> tuple[dict, float]:
    """(checkpoint dict of ``backbone`` holding ``checkpoint``'s net, the largest |logit difference|
    between the two on random images). The difference is float rounding, or the widening is wrong."""
    if backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {backbone!r}; choose from {sorted(BACKBONES)}")
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not {"model", "meta"} <= state.keys():
        raise ValueError(f"{checkpoint} is not a segment checkpoint of export.train_segment (no model and meta)")
    meta = dict(state["meta"])
    n = len(meta["class_ids"])
    act = meta.get("act", "relu")
    narrow = SegNet(n, meta["backbone"], act=act)
    narrow.load_state_dict(state["model"])
    torch.manual_seed(seed)
    wide = SegNet(n, backbone, act=act)
    embed_weights(narrow, wide)
    narrow.eval()
    wide.eval()
    W, H = meta.get("size", (384, 224))
    with torch.no_grad():
        x = torch.randn(2, 3, H, W)
        diff = float((narrow(x) - wide(x)).abs().max())
    meta.update(backbone=backbone, widened_from={"checkpoint": str(checkpoint), "sha256": sha256(checkpoint),
                                                 "backbone": state["meta"]["backbone"], "max_logit_diff": diff})
    return {"model": wide.state_dict(), "step": int(state.get("step", 0)), "meta": meta}, diff


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="a segment checkpoint (export.train_segment's .pt)")
    ap.add_argument("--backbone", required=True, help=f"the wider encoder ({', '.join(sorted(BACKBONES))})")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    if not args.checkpoint.is_file():
        ap.error(f"not a file: {args.checkpoint}")
    if args.out.exists() and not args.force:
        ap.error(f"{args.out} exists; add --force to replace it")
    try:
        state, diff = widen(args.checkpoint, args.backbone)
    except ValueError as e:
        ap.error(str(e))
    if diff > 1e-3:
        raise SystemExit(f"error: the widened net's logits differ by {diff:.3g} from the narrow one's; not written")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, args.out)
    print(f"{args.out}: {args.backbone} holding {args.checkpoint} (largest logit difference {diff:.2e})")


if __name__ == "__main__":
    main()
