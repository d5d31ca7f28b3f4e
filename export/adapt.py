"""Site adaptation: fine-tune a segmentation net on a reef scientist's own point labels, on a laptop CPU.

    python -m export.adapt --points my_points.csv --video GX010042.MP4 --out site.onnx
    reeffield models add site.onnx && reeffield map GX010043.MP4 --out reef.ply --segment-model site

The points are the CSVs ``reeffield eval --points`` reads (video ``frame,x,y,label[,confidence]``
or CoralNet's ``Name,Row,Column,Label`` with ``--images``). Their frames go through the map's own
path (rectified by the camera model, resized to the network input), so the net learns the pixels
it will see.

What is trained: the decoder only; the encoder is frozen and its features of each labelled frame
(and its mirror image) are computed once, so a step costs a decoder pass — minutes on two cores.
The loss of a point is -log of the probability the net gives the label: for a class name, that
class; for a coarse group (``sand``, ``live_coral``, ``hard_other``, ...), the summed probability
of the group's classes (a partial label: the net keeps its own split inside the group). A
distillation term holds every other pixel of those frames to what the starting net said, so a few
points move the classes they name and little else.

The ONNX written keeps the starting model's class table, patch and contract, and records in its
metadata where it came from (the starting model's sha256, the points file, frames, point count).
Beside it goes its int8 copy (``site.int8.onnx``, calibrated on the site's frames, kept when its
labels agree with the float graph's on 98% of their pixels; ``--no-int8``: none), which `reeffield
models add` installs with it, so that a CPU map of the installed name runs it as the shipped net's
copy is run. Given by its path (``--segment-model site.onnx``) the float graph runs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from reeffield import points as P
from reeffield.camera import FrameAdapter
from reeffield.models import int8_path, resolve
from reeffield.pipeline import load_camera
from reeffield.segment import Segmenter

from .nets import SegNet, normalise
from .onnx_export import SegmentWrapper, export_graph, parity, set_metadata

# the steps the published adaptation curve measures (bench/results/adapt_curve.md): the default is
# the setting whose accuracy the README quotes
DEFAULT_STEPS = 60


def load_net(checkpoint: Path) -> tuple[SegNet, dict]:
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    meta = state.get("meta", {})
    net = SegNet(len(meta["class_ids"]), meta["backbone"], act=meta.get("act", "relu"))
    net.load_state_dict(state["model"])
    return net.eval(), meta


def prepare_frames(points: list[P.PointLabel], info, camera: str, video: Path | None):
    """(network inputs (F, h, w, 3) u1, per frame the points as (u, v, target) in input pixels,
    skipped count) through the map's segmentation path for a one-tile patch."""
    by_source: dict = {}
    for p in points:
        by_source.setdefault(p.source, []).append(p)
    frames = P.labelled_frames(set(by_source), video)
    iw, ih = info.input_size
    images, labelled, skipped = [], [], 0
    for source, rgb in frames:
        H, W = rgb.shape[:2]
        cam = load_camera(camera, W, H)
        seg = Segmenter(info, None, (W, H))
        if len(seg.tiles()) != 1:
            raise SystemExit("site adaptation supports models whose patch is the whole frame (one tile)")
        adapter = FrameAdapter(cam, seg.canvas_size)
        canvas = adapter(rgb)
        images.append(cv2.resize(canvas, (iw, ih), interpolation=cv2.INTER_LINEAR))
        cw, ch = seg.canvas_size
        rect = adapter.camera
        ps = by_source[source]
        u, v = P.rectified_pixels(cam, rect, np.array([p.x for p in ps]), np.array([p.y for p in ps]))
        row = []
        for p, uu, vv in zip(ps, u * iw / cw, v * ih / ch):
            if 0 <= uu < iw - 0.5 and 0 <= vv < ih - 0.5:
                row.append((float(uu), float(vv), p))
            else:
                skipped += 1
        labelled.append(row)
    return np.stack(images), labelled, skipped


def target_masks(labelled, targets: dict, class_names: list[str]) -> tuple[list, list]:
    """Per frame: pixel coordinates (n, 2) and a (n, C) 0/1 mask of the classes each point's label
    allows (one class for a class name, the group's classes for a coarse label)."""
    groups = np.array([P.coarse_of_class(n) for n in class_names])
    coords, masks = [], []
    for row in labelled:
        xy, m = [], []
        for u, v, p in row:
            t = targets[p.label]
            if t.coarse == P.UNSURE:
                continue
            if t.fine is not None and t.fine in class_names:
                allow = np.array([n == t.fine for n in class_names])
            else:
                allow = groups == t.coarse
            if not allow.any():
                continue  # the net has no class for this label: nothing to learn from it
            xy.append((u, v))
            m.append(allow)
        coords.append(np.array(xy, np.float32).reshape(-1, 2))
        masks.append(np.array(m, bool).reshape(-1, len(class_names)))
    return coords, masks


def sample_logits(logits: torch.Tensor, xy: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """logits (C, h, w) of an input of ``size`` (W, H) (at its resolution or a stride of it), xy
    (n, 2) input pixels -> (n, C), bilinear (pixel centres at integers)."""
    W, H = size
    grid = torch.stack([(xy[:, 0] + 0.5) / W * 2 - 1, (xy[:, 1] + 0.5) / H * 2 - 1], -1)
    return F.grid_sample(logits[None], grid[None, None], mode="bilinear", align_corners=False)[0, :, 0].T


def adapt(net: SegNet, images: np.ndarray, coords, masks, steps: int = DEFAULT_STEPS, lr: float = 1e-3,
          distill: float = 0.1, seed: int = 0, log=print) -> SegNet:
    """Fine-tune ``net``'s decoder in place on the points (and their mirror images)."""
    torch.manual_seed(seed)
    x = normalise(torch.from_numpy(np.ascontiguousarray(images)))
    xf = x.flip(3)
    H, W = images.shape[1:3]

    def decode(feats):
        # a decoder with a coarse output (MobileDecoder) is trained before its upsampling: the
        # same points, a sixteenth of the pixels for the distillation
        try:
            return net.decoder(feats, upsample=False)
        except TypeError:
            return net.decoder(feats)

    with torch.no_grad():
        feats = net.encoder(torch.cat([x, xf]))
        teacher = torch.softmax(decode(feats), 1)
    n = len(images)
    pts = [torch.from_numpy(c) for c in coords]
    pts_f = [torch.stack([W - 1 - p[:, 0], p[:, 1]], 1) if len(p) else p for p in pts]
    allow = [torch.from_numpy(m) for m in masks]
    for p in net.encoder.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(net.decoder.parameters(), lr=lr)
    net.decoder.train()
    for m in net.decoder.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    t0 = time.time()
    for step in range(1, steps + 1):
        logits = decode(feats)
        logp = torch.log_softmax(logits, 1)
        point_terms = []
        for k in range(2 * n):
            i = k % n
            if not len(pts[i]):
                continue
            lp = sample_logits(logp[k], (pts if k < n else pts_f)[i], (W, H))
            # -log P(label) = -log sum over the classes the label allows
            point_terms.append(-(torch.logsumexp(lp.masked_fill(~allow[i], -1e4), 1)))
        loss = torch.cat(point_terms).mean() if point_terms else logits.sum() * 0
        if distill > 0:
            loss = loss + distill * F.kl_div(logp, teacher, reduction="batchmean") / logp[0, 0].numel()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps:
            log({"step": step, "loss": round(float(loss.detach()), 4), "s": round(time.time() - t0, 1)})
    net.eval()
    return net


def export(net: SegNet, base, out: Path, provenance: dict) -> float:
    """Write the adapted net as ONNX with the base model's contract and the provenance added."""
    iw, ih = base.input_size
    wrapper = SegmentWrapper(net).eval()
    x = np.random.default_rng(0).integers(0, 255, (1, ih, iw, 3), dtype=np.uint8)
    export_graph(wrapper, torch.from_numpy(x), out, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
    meta = dict(base.metadata)
    meta["reeffield.trained_on"] = (f"{base.trained_on}; adapted to a site on {provenance['points']} point labels "
                                    f"({provenance['points_file']}, {len(provenance['frames'])} frames)")
    meta["reeffield.domain"] = "synthetic+real" if base.domain != "real" else "real"
    meta["reeffield.adapted_from"] = provenance
    set_metadata(out, meta)
    return parity(wrapper, out, [x], "image")


def write_int8_copy(fp32: Path, images: np.ndarray, min_agreement: float = 0.98) -> tuple[Path | None, float]:
    """An int8 copy of the adapted graph beside it (``SITE.int8.onnx``, the file `reeffield models add`
    installs with it so that a CPU map runs it), calibrated on the site's own frames (``images``
    (F, h, w, 3) u1 at the net's input size); kept only if its labels agree with the float graph's on
    at least ``min_agreement`` of those frames' pixels. Returns (the copy or None, the agreement)."""
    import onnxruntime as ort

    from .onnx_export import quantize_int8

    q = int8_path(fp32)
    batches = [np.ascontiguousarray(f[None]) for f in images]
    quantize_int8(fp32, q, batches, "image")
    set_metadata(q, resolve(str(fp32), "segment").metadata)  # the same contract: models add checks it
    a, b = (ort.InferenceSession(str(f), providers=["CPUExecutionProvider"]) for f in (fp32, q))
    agree = float(np.mean([np.mean(a.run(None, {"image": x})[0].argmax(1) == b.run(None, {"image": x})[0].argmax(1))
                           for x in batches]))
    if agree < min_agreement:
        q.unlink()
        return None, agree
    return q, agree


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=Path, required=True)
    ap.add_argument("--video", type=Path, default=None, help="the video the points were labelled on")
    ap.add_argument("--images", type=Path, default=None, help="the folder of CoralNet's images")
    ap.add_argument("--frames", default=None, help="use only these frames' points (comma-separated)")
    ap.add_argument("--max-points", type=int, default=0, help="use at most this many points (random; 0 = all)")
    ap.add_argument("--mapping", type=Path, default=None, help="label,target CSV (as reeffield eval --points)")
    ap.add_argument("--base", default="segment", help="the starting ONNX model (name or path): its contract")
    ap.add_argument("--init", type=Path, default=Path("models/torch/segment.pt"), help="its torch checkpoint")
    ap.add_argument("--camera", default="hero10-linear-housing")
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--distill", type=float, default=0.1,
                    help="weight of the pull towards the starting net on unlabelled pixels")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="the adapted model (.onnx)")
    ap.add_argument("--no-int8", dest="int8", action="store_false",
                    help="do not write the int8 copy (OUT.int8.onnx) that `reeffield models add` installs beside it")
    return ap


def select_points(points, frames: str | None, max_points: int, seed: int):
    if frames:
        keep = {int(f) for f in frames.split(",") if f.strip()}
        points = [p for p in points if p.source in keep]
    if max_points and len(points) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points = [points[i] for i in idx]
    return points


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    for f in (args.out, int8_path(args.out)):
        if f.exists():
            raise SystemExit(f"{f} exists; choose another --out")
    base = resolve(args.base, "segment")
    net, meta = load_net(args.init)
    names = [c.name for c in base.classes]
    if [int(i) for i in meta["class_ids"]] != [int(i) for i in base.classes.ids]:
        raise SystemExit(f"{args.init} and {args.base} have different class tables: give the checkpoint of that model")
    mapping = P.read_mapping(args.mapping)
    usable = [p for p in P.read_points(args.points, args.images)
              if (t := P.resolve_label(p.label, mapping)) is not None and t.coarse != P.UNSURE]
    points = select_points(usable, args.frames, args.max_points, args.seed)
    if not points:
        raise SystemExit("no usable point labels (all unsure, unknown or on other frames)")
    targets = {p.label: P.resolve_label(p.label, mapping) for p in points}
    t0 = time.time()
    images, labelled, skipped = prepare_frames(points, base, args.camera, args.video)
    coords, masks = target_masks(labelled, targets, names)
    n = sum(len(c) for c in coords)
    print(f"{n} points on {len(images)} frames ({skipped} outside the rectified view)", flush=True)
    adapt(net, images, coords, masks, args.steps, args.lr, args.distill, args.seed)
    provenance = {"base_sha256": base.sha256, "points_file": args.points.name, "points": n,
                  "frames": sorted({p.source for p in points}, key=lambda v: (isinstance(v, str), v)),
                  "steps": args.steps, "command": "python -m export.adapt " + " ".join(argv or __import__("sys").argv[1:])}
    err = export(net, base, args.out, provenance)
    print(f"wrote {args.out} in {time.time() - t0:.0f} s; parity onnxruntime vs torch {err:.1e}; use it with "
          f"reeffield map VIDEO --segment-model {args.out}")
    if args.int8:
        q, agree = write_int8_copy(args.out, images)
        print(f"wrote {q} (labels agree with the float graph's on {100 * agree:.1f}% of the site's pixels); "
              f"`reeffield models add {args.out}` installs both, and a CPU map of --segment-model "
              f"{args.out.stem} runs the copy" if q else
              f"int8 copy dropped: it agrees with the float graph on only {100 * agree:.1f}% of the site's pixels")
    ckpt = args.out.with_suffix(".pt")
    torch.save({"model": net.state_dict(), "meta": {**meta, "adapted_from": provenance}, "step": args.steps},
               ckpt)


if __name__ == "__main__":
    main()
