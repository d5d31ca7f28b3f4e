"""Per-class offsets on a segmentation net's logits, fitted on labelled validation dives and folded
into the bias of its last convolution (logit adjustment: the classical correction of a classifier whose
decision boundaries moved, here by self-training on real frames, for classes those frames never show).

    python -m export.class_offsets runs/seg_t21/best.pt --graph models/segment.onnx \\
        --dives data/synth/val_camera/dive21* --out runs/seg_t21o/best.pt
    python -m export.onnx_export segment runs/seg_t21o/best.pt --out runs/seg_t21o/cand.onnx

The probabilities are sampled as a CPU map computes them (``--graph``, its int8 copy where it ships
one, flip-averaged): ``--per-frame`` random labelled pixels of every ``--every``-th GT frame. The
offsets maximise pixel accuracy plus mean class accuracy of ``argmax(log p + offset)`` on that sample
by coordinate ascent over a grid. Adding them to the head's bias shifts each pass's logits before its
softmax, so the graph, its speed and its contract stay as they were; the checkpoint written keeps the
input's metadata and adds ``class_offsets`` (the values, the sample, the fit's scores).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from reeffield.models import sha256

HEAD_BIAS = "decoder.head.bias"  # SegNet's last convolution, whose outputs the graph's softmax takes


def sample_log_probs(model: str, dives: list[Path], every: int = 3, per_frame: int = 4000, seed: int = 0,
                     flip: bool = True, int8: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Log-probabilities (N, C) f4 and truth channel indices (N,) i8 of ``per_frame`` random
    labelled pixels (of the model's classes) of every ``every``-th GT frame of the dives, through the
    runtime's own segmentation path (reeffield.evaluate's frames, the Segmenter's probabilities)."""
    from reeffield.evaluate import gt_segmenter_frames
    from reeffield.models import create_session, resolve

    info = resolve(model, "segment")
    sess = create_session(info, "cpu", int8=int8)
    ids = info.classes.ids
    lut = np.full(256, -1, np.int64)
    lut[ids] = np.arange(len(ids))
    lut[0] = -1
    rng = np.random.default_rng(seed)
    logs, truths = [], []
    for seg, canvas, lab, target in gt_segmenter_frames(info, sess, dives, every, flip):
        truth = lut[lab].ravel()
        where = np.flatnonzero(truth >= 0)
        if where.size == 0:
            continue
        pick = rng.choice(where, min(per_frame, where.size), replace=False)
        probs = seg.probabilities_at(canvas, (target.width, target.height)).reshape(len(ids), -1)
        logs.append(np.log(np.maximum(probs[:, pick].T, 1e-12)).astype(np.float32))
        truths.append(truth[pick])
    if not logs:
        raise ValueError("no labelled pixel of the model's classes on those dives")
    return np.concatenate(logs), np.concatenate(truths)


def accuracies(pred: np.ndarray, truth: np.ndarray, n_classes: int) -> tuple[float, float]:
    """(pixel accuracy, mean class accuracy) of predicted against true channel indices; the mean is
    over the classes that occur in ``truth``."""
    total = np.bincount(truth, minlength=n_classes)
    right = np.bincount(truth[pred == truth], minlength=n_classes)
    present = total > 0
    return float(right.sum() / len(truth)), float(np.mean(right[present] / total[present]))


def fit_offsets(log_probs: np.ndarray, truth: np.ndarray, grid: np.ndarray | None = None,
                max_sweeps: int = 6) -> tuple[np.ndarray, list[float]]:
    """Offsets (C,) f8 maximising pixel + mean class accuracy of ``argmax(log_probs + offsets)``,
    one class at a time over ``grid`` (default -2 to 2 in steps of 0.05), sweeping the classes until a
    sweep improves nothing or ``max_sweeps`` is reached. Returns the offsets and the objective after
    each sweep (the first entry: no offsets). Zero offsets are kept unless a value does strictly better."""
    grid = np.round(np.arange(-2.0, 2.0 + 1e-9, 0.05), 6) if grid is None else np.asarray(grid, np.float64)
    N, C = log_probs.shape
    offsets = np.zeros(C)
    history = [sum(accuracies(log_probs.argmax(1), truth, C))]
    for _ in range(max_sweeps):
        current, improved = history[-1], False
        for c in range(C):
            others = log_probs + offsets
            others[:, c] = -np.inf
            best_other = others.argmax(1)
            rival = others[np.arange(N), best_other]
            best_value = offsets[c]
            for value in grid:
                pred = np.where(log_probs[:, c] + value > rival, c, best_other)
                score = sum(accuracies(pred, truth, C))
                if score > current + 1e-12:
                    best_value, current = value, score
            if best_value != offsets[c]:
                offsets[c] = best_value
                improved = True
        if not improved:
            break
        history.append(current)
    return offsets, history


def with_offsets(state: dict, offsets: np.ndarray, provenance: dict) -> dict:
    """A segment checkpoint dict (export.train_segment's: model, meta) with ``offsets`` added to its
    head's bias and ``provenance`` in ``meta['class_offsets']``; the input is left as it was."""
    import torch

    bias = state["model"].get(HEAD_BIAS)
    if bias is None:
        raise ValueError(f"the checkpoint has no {HEAD_BIAS}: not a SegNet of export.nets")
    if bias.shape != (len(offsets),):
        raise ValueError(f"{len(offsets)} offsets for a head of {bias.shape[0]} classes")
    model = dict(state["model"])
    model[HEAD_BIAS] = bias + torch.as_tensor(offsets, dtype=bias.dtype)
    meta = dict(state["meta"])
    meta["class_offsets"] = provenance
    # the ONNX graph's reeffield.trained_on names it: the validation dives are now part of what shaped it
    dives = provenance.get("dives", [])
    meta["trained_on"] = [*meta.get("trained_on", []),
                          f"class offsets fitted on labelled synthetic validation dives {', '.join(dives)}"]
    return {**state, "model": model, "meta": meta}


def main(argv: list[str] | None = None) -> None:
    import torch

    from .interpolate import load_segment_state

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="the segment checkpoint (export.train_segment's best.pt)")
    ap.add_argument("--graph", required=True, help="that checkpoint's exported graph (file or installed name), "
                                                   "sampled as a CPU map runs it")
    ap.add_argument("--dives", nargs="+", type=Path, required=True, help="labelled validation dives")
    ap.add_argument("--every", type=int, default=3, help="every k-th GT frame")
    ap.add_argument("--per-frame", type=int, default=4000, help="random labelled pixels per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args(argv)
    if args.out.exists() and not args.force:
        raise SystemExit(f"error: {args.out} exists; add --force to overwrite it")
    try:
        state = load_segment_state(args.checkpoint)
        log_probs, truth = sample_log_probs(args.graph, args.dives, args.every, args.per_frame, args.seed)
        if log_probs.shape[1] != len(state["meta"]["class_ids"]):
            raise ValueError(f"the graph has {log_probs.shape[1]} classes, the checkpoint "
                             f"{len(state['meta']['class_ids'])}: give the checkpoint's own graph")
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    offsets, history = fit_offsets(log_probs, truth)
    C = log_probs.shape[1]
    before = accuracies(log_probs.argmax(1), truth, C)
    after = accuracies((log_probs + offsets).argmax(1), truth, C)
    names = state["meta"]["class_ids"]
    provenance = {"offsets": [float(o) for o in offsets], "class_ids": list(names),
                  "graph": str(args.graph), "checkpoint": str(args.checkpoint), "checkpoint_sha256": sha256(args.checkpoint),
                  "dives": [Path(d).name for d in args.dives], "every": args.every, "per_frame": args.per_frame,
                  "seed": args.seed, "pixels": int(len(truth)), "sample_before": before, "sample_after": after,
                  "sweeps": history}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".part")
    torch.save(with_offsets(state, offsets, provenance), tmp)
    tmp.replace(args.out)
    print(f"{len(truth):,} pixels of {len(args.dives)} dives; pixel / mean class accuracy of the sample "
          f"{100 * before[0]:.1f}% / {100 * before[1]:.1f}% -> {100 * after[0]:.1f}% / {100 * after[1]:.1f}%")
    print("offsets: " + ", ".join(f"{i}: {o:+.2f}" for i, o in zip(names, offsets) if o))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
