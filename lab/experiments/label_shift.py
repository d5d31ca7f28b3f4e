"""A label-shift correction for a real dive, without labels: the class prior of the dive's own
frames estimated by EM (Saerens, Latinne & Decaestecker 2002), the net's probabilities reweighted by
target prior / training prior, then scored on the real clip's eye-labelled points.

    python -m lab.experiments.label_shift runs/seg_t1/cand.onnx --source data/synth/train_camera/dive1100

The training prior is the net's mean probability over the frames of the given synthetic dives (what
it predicts where it was trained); the target prior is EM's fixed point on every ``--every``-th
frame of the real video. The points only score the result (choose and report frames apart).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from reeffield import points as P
from reeffield.camera import FrameAdapter
from reeffield.models import create_session, resolve
from reeffield.pipeline import load_camera
from reeffield.segment import Segmenter

REEF = Path(__file__).resolve().parents[3] / "shared/data/reef"
SPLIT = {"choose": (10, 72, 134, 196, 258), "report": (41, 103, 165, 227, 289)}


def frame_probs(seg: Segmenter, adapter: FrameAdapter, rgb: np.ndarray, size) -> np.ndarray:
    """Flip-averaged probabilities (C, H, W) of one frame at ``size`` (W, H), one tile."""
    iw, ih = seg.input_size
    x = cv2.resize(adapter(rgb), (iw, ih), interpolation=cv2.INTER_LINEAR)[None]
    p = seg._run(x)[0]
    W, H = size
    return cv2.resize(p.transpose(1, 2, 0), (W, H), interpolation=cv2.INTER_LINEAR).reshape(H, W, -1).transpose(2, 0, 1)


def em_prior(mean_probs_pixels: np.ndarray, source: np.ndarray, iterations: int = 100) -> np.ndarray:
    """Saerens' EM: pixels' posteriors (n, C) under the training prior ``source`` (C,) -> the
    target prior (C,)."""
    target = source.copy()
    for _ in range(iterations):
        w = target / np.maximum(source, 1e-12)
        post = mean_probs_pixels * w
        post /= post.sum(1, keepdims=True)
        new = post.mean(0)
        if np.abs(new - target).max() < 1e-6:
            return new
        target = new
    return target


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--source", nargs="+", type=Path, required=True, help="synthetic dives the net was trained on")
    ap.add_argument("--video", type=Path, default=REEF / "demo_input.mp4")
    ap.add_argument("--points", type=Path, default=REEF / "demo_points.csv")
    ap.add_argument("--every", type=int, default=10, help="real frames for the prior: every k-th")
    args = ap.parse_args(argv)
    from reeffield.video import Dive

    info = resolve(args.model, "segment")
    sess = create_session(info, "cpu")
    names = [c.name for c in info.classes]
    small = (96, 56)  # priors from a coarse grid of pixels

    def probs_of(video: Path, camera: str, every: int, keep=None):
        dive = Dive.open([video])
        W, H = dive.width, dive.height
        seg = Segmenter(info, sess, (W, H), flip=True)
        adapter = FrameAdapter(load_camera(camera, W, H), seg.canvas_size)
        out = {}
        for f in dive.frames(1):
            if (keep is None and f.index % every == 0) or (keep is not None and f.index in keep):
                out[f.index] = frame_probs(seg, adapter, f.rgb, (W, H) if keep is not None else small)
        return out

    src = []
    for d in args.source:  # each synthetic dive through its own lens (gt/intrinsics.json)
        src += list(probs_of(d / "dive.mp4", str(d / "gt/intrinsics.json"), args.every).values())
    source = np.mean([p.reshape(len(names), -1).mean(1) for p in src], 0)
    real = probs_of(args.video, "hero10-linear-housing", args.every)
    pixels = np.concatenate([p.reshape(len(names), -1).T for p in real.values()])
    target = em_prior(pixels, source)
    w = target / np.maximum(source, 1e-12)
    print("class prior, training -> this video (EM), largest first:")
    for i in np.argsort(-target)[:8]:
        print(f"  {names[i]:28s} {100 * source[i]:5.1f}% -> {100 * target[i]:5.1f}%")
    pts = P.read_points(args.points)
    labelled = probs_of(args.video, "hero10-linear-housing", 1, keep={p.source for p in pts})
    dive = Dive.open([args.video])
    cam = load_camera("hero10-linear-housing", dive.width, dive.height)
    rect = FrameAdapter(cam, Segmenter(info, None, (dive.width, dive.height)).canvas_size).camera.scaled(
        dive.width, dive.height)
    for tag, weights in (("as trained", np.ones_like(w)), ("prior-corrected", w)):
        for split, frames in SPLIT.items():
            scored = []
            for p in pts:
                t = P.resolve_label(p.label, {})
                if p.source not in frames or t is None or t.coarse == P.UNSURE:
                    continue
                u, v = P.rectified_pixels(cam, rect, np.array([p.x]), np.array([p.y]))
                iu, iv = int(round(u[0])), int(round(v[0]))
                if not (0 <= iu < dive.width and 0 <= iv < dive.height):
                    continue
                c = names[int(np.argmax(labelled[p.source][:, iv, iu] * weights))]
                scored.append(P.ScoredPoint(p, t, c, P.coarse_of_class(c)))
            sh = P.score(scored, names).sand_vs_hard()
            print(f"{tag:16s} {split:6s}: sand vs hard {100 * sh['accuracy']:.1f}% of {sh['points']}, sand recall "
                  f"{100 * sh['sand_recall']:.1f}%, sand precision {100 * sh['sand_precision']:.1f}%, "
                  f"hard recall {100 * sh['hard_recall']:.1f}%")


if __name__ == "__main__":
    main()
