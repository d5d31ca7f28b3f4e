"""A segmentation net between two checkpoints of one architecture, in weight space (WiSE-FT, Wortsman
et al. 2022): ``start + alpha * (end - start)`` for every floating-point parameter and buffer, the
BatchNorm running statistics included. Meant for a fine-tune and the net it was fine-tuned from (the
self-trained students and the synthetic net they started from): both sit in one basin, and the nets
between them trade what the fine-tune gained (real footage) against what it gave up (the synthetic
world's rarer classes) without another training run.

    python -m export.interpolate runs/seg_w1/init.pt runs/seg_t21/best.pt --alpha 0.8 --out runs/seg_wise80/best.pt
    python -m export.onnx_export segment runs/seg_wise80/best.pt --out runs/seg_wise80/cand.onnx

The checkpoint written keeps ``end``'s metadata (classes, size, backbone; ``trained_on`` both ends'
data) and adds ``interpolated`` (both paths and sha256s, alpha); integer buffers (BatchNorm's batch
counters) are ``end``'s.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from reeffield.models import sha256


def interpolate_states(start: dict, end: dict, alpha: float) -> dict:
    """``start + alpha * (end - start)`` per floating-point tensor of two state dicts with the same
    names and shapes; other tensors are ``end``'s. alpha 0 gives ``start``, 1 gives ``end``."""
    if start.keys() != end.keys():
        only = sorted(set(start) ^ set(end))
        raise ValueError(f"the checkpoints hold different tensors ({', '.join(only[:3])}...): not one architecture")
    out = {}
    for name, b in end.items():
        a = start[name]
        if a.shape != b.shape:
            raise ValueError(f"{name}: {tuple(a.shape)} against {tuple(b.shape)}: not one architecture")
        # lerp is exact at both ends (alpha 0 gives start, 1 gives end, bit for bit)
        out[name] = torch.lerp(a, b, alpha) if b.is_floating_point() else b.clone()
    return out


def load_segment_state(path: Path) -> dict:
    """A checkpoint of export.train_segment (a dict with ``model`` and ``meta``), loaded safely
    (tensors only); ValueError for anything else."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not {"model", "meta"} <= state.keys():
        raise ValueError(f"{path} is not a segment checkpoint of export.train_segment (no model and meta)")
    return state


def interpolate(start: Path, end: Path, alpha: float) -> dict:
    """The checkpoint dict of the net ``alpha`` of the way from ``start`` to ``end``."""
    a, b = load_segment_state(start), load_segment_state(end)
    for key in ("class_ids", "backbone", "size"):
        if a["meta"].get(key) != b["meta"].get(key):
            raise ValueError(f"the checkpoints differ in {key}: {a['meta'].get(key)} against {b['meta'].get(key)}")
    meta = dict(b["meta"])
    trained = list(b["meta"].get("trained_on", []))
    meta["trained_on"] = trained + [t for t in a["meta"].get("trained_on", []) if t not in trained]
    meta["interpolated"] = {"start": str(start), "start_sha256": sha256(start), "end": str(end),
                            "end_sha256": sha256(end), "alpha": alpha}
    return {"model": interpolate_states(a["model"], b["model"], alpha), "step": int(b.get("step", 0)), "meta": meta}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("start", type=Path, help="the checkpoint alpha 0 gives (the net fine-tuned from)")
    ap.add_argument("end", type=Path, help="the checkpoint alpha 1 gives (the fine-tune)")
    ap.add_argument("--alpha", type=float, required=True, help="how far from start to end, 0-1")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args(argv)
    if not 0.0 <= args.alpha <= 1.0:
        raise SystemExit(f"error: --alpha {args.alpha} is outside 0-1; give how far from start to end")
    if args.out.exists() and not args.force:
        raise SystemExit(f"error: {args.out} exists; add --force to overwrite it")
    try:
        state = interpolate(args.start, args.end, args.alpha)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".part")
    torch.save(state, tmp)
    tmp.replace(args.out)
    print(f"wrote {args.out} (alpha {args.alpha:g} from {args.start} to {args.end})")


if __name__ == "__main__":
    main()
