"""Pseudo-labels for real, unlabelled reef video, from a teacher segmentation net run as the map runs it.

    python -m export.pseudo_label --model runs/colour_t8/segment_rgb_demo_input.mp4.onnx \\
        --video ../shared/data/reef/demo_input.mp4 --frames 0-25,57-87,119-149,181-211,243-273 \\
        --out runs/pseudo/demo.npz
    # how the teacher's p(sand) ranks labelled points (the thresholds' evidence), choose frames only
    python -m export.pseudo_label --probe --model ... --video ... --points demo_points.csv --frames 10,72,134,196,258

A net trained on synthetic sand under-calls real sand: its argmax says rubble, but its p(sand) is
still far above what it gives hard benthos. So each pixel is labelled by class-specific thresholds
(class-balanced self-training, Zou et al. 2018):

- sand where p(sand) >= ``sand_at``;
- hard benthos where p(sand) < ``not_sand_below``, the live-coral and other-hard classes together
  have p >= ``hard_at`` and the non-benthic things in view (fish, transect tools, transect line)
  together < ``nonbenthic_below`` — a *partial* label (``HARD_GROUP``): the student's loss is -log of
  the group's summed probability, so the teacher's unsure live/dead split is not taught;
- fish, transect tools, transect line as themselves where the teacher's argmax is that class with
  p >= ``others_at`` (a real tape or fish taught as hard benthos costs the student those classes);
- background where p(background) >= ``background_at``;
- ignored (0) elsewhere.

The output ``.npz`` holds ``frames`` (F, H, W, 3) u1, the frames rectified as the map rectifies them
at ``--size``, ``labels`` (F, H, W) u1 in class-id space (0 = ignore, ``HARD_GROUP`` = the partial
label), ``indices`` (F,) the frames' decode indices, and ``provenance`` (JSON: teacher sha256,
video, thresholds, frames). ``export.train_segment --pseudo`` trains on it.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from reeffield import classes as C
from reeffield import points as P
from reeffield.models import sha256

# the partial label "any live-coral or other-hard class", in class-id space: an id no class table uses
HARD_GROUP = 254


# what a diver films besides the benthos, labelled as themselves when the teacher is sure
NON_BENTHIC = ("fish", "transect tools", "transect line")
_CORALSCAPES_ID = {c.name: c.id for c in C.CORALSCAPES}


@dataclass(frozen=True)
class Thresholds:
    """Probabilities of the teacher (docs/decisions.md, "T10"); ``nonbenthic_below`` and
    ``others_at`` above 1 switch their rules off (T9's labels)."""

    sand_at: float = 0.03
    not_sand_below: float = 0.01
    hard_at: float = 0.9
    nonbenthic_below: float = 0.05
    others_at: float = 0.5
    background_at: float = 0.8


def class_groups(names: list[str]) -> tuple[int, list[int], int | None]:
    """Channels of a model's class table: sand, the hard-benthos group (live coral + other hard),
    background (None when the table has none)."""
    sand = names.index("sand")
    hard = [i for i, n in enumerate(names) if P.coarse_of_class(n) in (P.LIVE, P.HARD_OTHER)]
    background = names.index("background") if "background" in names else None
    return sand, hard, background


def pseudo_labels(prob: np.ndarray, names: list[str], th: Thresholds = Thresholds()) -> np.ndarray:
    """Teacher probabilities (C, H, W) over the classes ``names`` -> labels (H, W) u1 in class-id
    space: ``C.SAND``, ``HARD_GROUP``, a NON_BENTHIC class, ``C.BACKGROUND`` or 0 (ignore)."""
    sand, hard, background = class_groups(names)
    others = [i for i, n in enumerate(names) if n in NON_BENTHIC]
    p_sand = prob[sand]
    out = np.zeros(p_sand.shape, np.uint8)
    p_others = prob[others].sum(0) if others else np.zeros_like(p_sand)
    out[(p_sand < th.not_sand_below) & (prob[hard].sum(0) >= th.hard_at) & (p_others < th.nonbenthic_below)] = HARD_GROUP
    if others:
        top = prob.argmax(0)
        for i in others:
            out[(top == i) & (prob[i] >= th.others_at)] = _CORALSCAPES_ID[names[i]]
    if background is not None:
        out[prob[background] >= th.background_at] = C.BACKGROUND
    out[p_sand >= th.sand_at] = C.SAND  # last: sand is what the thresholds are for
    return out


def parse_frames(spec: str) -> list[int]:
    """'0-25,57-87,100' -> the sorted frame indices (ranges inclusive)."""
    out: set[int] = set()
    for part in spec.split(","):
        a, _, b = part.strip().partition("-")
        if not a.isdigit() or (b and not b.isdigit()):
            raise ValueError(f"--frames: '{part}' is not a frame or a range A-B")
        out.update(range(int(a), int(b or a) + 1))
    return sorted(out)


class Teacher:
    """A segmentation model run as ``reeffield map`` runs it (the preset's patch and flip), giving the
    class probabilities of whole frames on the rectified canvas."""

    def __init__(self, model: str, camera: str = "hero10-linear-housing", preset: str = "balanced",
                 device: str = "cpu"):
        from reeffield.config import preset as get_preset
        from reeffield.models import create_session, resolve

        self.info = resolve(model, "segment")
        self.session = create_session(self.info, device)
        self.names = [c.name for c in self.info.classes]
        self.cfg, self.camera_spec, self._per_size = get_preset(preset).segment, camera, {}

    def canvas_and_prob(self, rgb: np.ndarray):
        """(the video's camera at the frame's size, the FrameAdapter onto the canvas, canvas (h, w, 3)
        u1, probabilities (C, h, w))."""
        from reeffield.pipeline import load_camera
        from reeffield.segment import map_segmenter

        H, W = rgb.shape[:2]
        if (W, H) not in self._per_size:
            camera = load_camera(self.camera_spec, W, H)
            self._per_size[(W, H)] = (camera, *map_segmenter(self.info, self.session, camera, self.cfg))
        camera, seg, adapter = self._per_size[(W, H)]
        canvas = adapter(rgb)
        return camera, adapter, canvas, seg.probabilities(canvas)


def label_video(teacher: Teacher, video: Path, frames: list[int], size: tuple[int, int],
                th: Thresholds = Thresholds(), progress=None) -> dict:
    """The pseudo-labelled frames of ``video`` (decoded sequentially): frames (F, H, W, 3) u1 rectified
    at ``size``, labels (F, H, W) u1, indices (F,)."""
    from reeffield.camera import FrameAdapter

    images, labels, indices = [], [], []
    student_view = None
    for n, (index, rgb) in enumerate(P.video_frames(video, set(frames))):
        camera, _, _, prob = teacher.canvas_and_prob(rgb)
        if student_view is None:
            student_view = FrameAdapter(camera, size)
        images.append(student_view(rgb))
        indices.append(index)
        # the canvas and the student's view are the same rectified image at two sizes
        up = np.stack([cv2.resize(p, size, interpolation=cv2.INTER_LINEAR) for p in prob])
        labels.append(pseudo_labels(up, teacher.names, th))
        if progress:
            progress(n + 1, len(frames))
    if not images:
        raise ValueError(f"none of the frames asked for are in {video}")
    return {"frames": np.stack(images), "labels": np.stack(labels), "indices": np.array(indices)}


def probe(teacher: Teacher, points_csv: Path, video: Path, frames: set[int], th: Thresholds = Thresholds()) -> dict:
    """How the teacher's p(sand) separates sand from hard benthos at labelled points: AUC, quantiles,
    and the coarse labels the thresholds give. Points of other groups and ``unsure`` are left out."""
    pts = [p for p in P.read_points(points_csv) if p.source in frames and p.label in (P.SAND, P.LIVE, P.HARD_OTHER)]
    sand_ch = class_groups(teacher.names)[0]
    p_sand, is_sand = [], []
    for index, rgb in P.video_frames(video, {p.source for p in pts}):
        camera, adapter, canvas, prob = teacher.canvas_and_prob(rgb)
        H, W = rgb.shape[:2]
        ch, cw = canvas.shape[:2]
        ps = [p for p in pts if p.source == index]
        rx, ry = P.rectified_pixels(camera, adapter.camera.scaled(W, H), np.array([p.x for p in ps]),
                                    np.array([p.y for p in ps]))
        for p, u, v in zip(ps, rx, ry):
            iu, iv = int(round(u * cw / W)), int(round(v * ch / H))
            if 0 <= iu < cw and 0 <= iv < ch:
                p_sand.append(float(prob[sand_ch, iv, iu]))
                is_sand.append(p.label == P.SAND)
    s, y = np.array(p_sand), np.array(is_sand)
    if not y.any() or y.all():
        raise ValueError("the probe needs sand and hard points")
    pos, neg = s[y], s[~y]
    auc = float(((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg)))
    return {"points": int(len(s)), "sand_points": int(y.sum()), "auc_sand_prob": auc,
            "sand_quantiles_10_25_50_75_90": np.quantile(pos, [.1, .25, .5, .75, .9]).round(4).tolist(),
            "hard_quantiles_50_75_90_95_100": np.quantile(neg, [.5, .75, .9, .95, 1]).round(4).tolist(),
            "sand_as_sand": int((pos >= th.sand_at).sum()), "sand_as_hard": int((pos < th.not_sand_below).sum()),
            "hard_as_sand": int((neg >= th.sand_at).sum()), "hard_as_hard": int((neg < th.not_sand_below).sum())}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="the teacher: an ONNX segmentation model or a model name")
    ap.add_argument("--video", type=Path, required=True)
    ap.add_argument("--frames", required=True, help="decode indices: '0-25,57-87,...'")
    ap.add_argument("--out", type=Path, help="the .npz to write")
    ap.add_argument("--size", default="512x288", help="W x H of the stored frames (train_segment's --source-size)")
    ap.add_argument("--camera", default="hero10-linear-housing")
    ap.add_argument("--probe", action="store_true", help="score the teacher's p(sand) on --points instead")
    ap.add_argument("--points", type=Path)
    for name, value in asdict(Thresholds()).items():
        ap.add_argument("--" + name.replace("_", "-"), type=float, default=value)
    return ap


def main(argv=None) -> None:
    ap = parser()
    args = ap.parse_args(argv)
    try:
        frames = parse_frames(args.frames)
    except ValueError as e:
        ap.error(str(e))
    teacher = Teacher(args.model, args.camera)
    th = Thresholds(**{name: getattr(args, name) for name in asdict(Thresholds())})
    if args.probe:
        if not args.points:
            ap.error("--probe needs --points")
        print(json.dumps(probe(teacher, args.points, args.video, set(frames), th), indent=1))
        return
    if not args.out:
        ap.error("give --out FILE.npz")
    W, H = (int(v) for v in args.size.lower().split("x"))
    data = label_video(teacher, args.video, frames, (W, H), th,
                       progress=lambda n, t: print(f"\rframes {n}/{t}", end="", flush=True))
    labels = data["labels"]
    share = {name: float((labels == cid).mean()) for name, cid in
             (("sand", C.SAND), ("hard", HARD_GROUP), ("fish", C.FISH), ("transect tools", C.TRANSECT_TOOLS),
              ("transect line", C.TRANSECT_LINE), ("background", C.BACKGROUND), ("ignored", 0))}
    provenance = {"teacher": str(args.model), "teacher_sha256": sha256(teacher.info.path), "video": str(args.video),
                  "video_sha256": sha256(args.video), "frames": args.frames, "thresholds": asdict(th),
                  "camera": args.camera, "size": [W, H], "pixel_share": share}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **data, provenance=json.dumps(provenance))
    tmp.replace(args.out)
    print(f"\n{len(labels)} frames -> {args.out}; pixel share {json.dumps({k: round(v, 3) for k, v in share.items()})}")


if __name__ == "__main__":
    main()
