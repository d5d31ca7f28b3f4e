"""Segmentation scored on point labels of real footage (``reeffield eval --points``).

Reef scientists label random points, CoralNet-style, rather than whole masks. Two files are read:

- video points: ``frame,x,y,label[,confidence]`` — ``frame`` the 0-based decode index, ``x, y``
  integer pixels of the video's own (distorted) frame;
- CoralNet's export: ``Name,Row,Column,Label`` — ``Name`` an image file, ``Row, Column`` pixels.

Each frame goes through the same path as ``reeffield map`` (rectified and resized by the camera's
``FrameAdapter``, cut into the model's patches, optionally flip-averaged by the same ``Segmenter``);
a point is moved into the rectified canvas with the camera model and reads the label there.

Labels are compared in two vocabularies. A label that is a Coralscapes class name (or id) scores
per class; every label, and every predicted class, also maps to a coarse group (``sand``,
``live_coral``, ``hard_other``, ``water``, ``tape``, ``other``), which is what a by-eye label on blue
video can promise. ``unsure`` (and anything mapped to it) is skipped. A mapping table CSV
(``label,target``) renames a project's own labels into either vocabulary.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import classes as C
from .errors import InputError

SAND, LIVE, HARD_OTHER, WATER, TAPE, OTHER, UNSURE = "sand", "live_coral", "hard_other", "water", "tape", "other", "unsure"
COARSE = (SAND, LIVE, HARD_OTHER, WATER, TAPE, OTHER)
HARD = "hard"  # live_coral + hard_other: "hard benthos", the firm half of a sand/hard call

# Coralscapes class -> coarse group. Bleached coral is alive (tissue without its algae); dead
# coral, rubble, algae-covered and unknown hard substrate are the "other hard" a diver sees.
_COARSE_OF_CLASS = {
    SAND: ("sand",),
    LIVE: ("other coral alive", "massive/meandering alive", "millepora", "branching alive", "acropora alive",
           "turbinaria", "table acropora alive", "pocillopora alive", "stylophora alive", "meandering alive",
           "other coral bleached", "massive/meandering bleached", "branching bleached", "meandering bleached"),
    HARD_OTHER: ("other coral dead", "branching dead", "massive/meandering dead", "table acropora dead",
                 "meandering dead", "rubble", "algae covered substrate", "unknown hard substrate", "dead clam"),
    WATER: ("background",),
    TAPE: ("transect tools", "transect line"),
}
# common spellings of the coarse groups in point-label files
_ALIASES = {"live": LIVE, "coral": LIVE, "live coral": LIVE, "hard": HARD_OTHER, "hard other": HARD_OTHER,
            "dead coral": HARD_OTHER, "rock": HARD_OTHER, "sediment": SAND, "transect": TAPE, "unknown": UNSURE,
            "unclear": UNSURE, "?": UNSURE}


def coarse_of_class(name: str) -> str:
    """The coarse group of a class name (any model's table; unknown names are ``other``)."""
    for group, names in _COARSE_OF_CLASS.items():
        if name in names:
            return group
    return OTHER


@dataclass(frozen=True)
class PointLabel:
    """One labelled point: ``source`` is a frame index (video) or an image path (CoralNet); x, y
    pixels of that frame or image; label as written; confidence 0 when not given."""

    source: int | str
    x: float
    y: float
    label: str
    confidence: int = 0


def read_points(path: Path, images: Path | None = None) -> list[PointLabel]:
    """Either point format, told apart by its header. CoralNet names are resolved against
    ``images`` (default: the CSV's folder)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise InputError(f"point labels not found: {path}", "give the CSV of labelled points") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{path} is not a readable CSV ({e})", "save the point labels as UTF-8 CSV") from None
    if not rows:
        raise InputError(f"{path} has no labelled points", "give a CSV with a header and one row per point")
    cols = {c.strip().lower(): c for c in rows[0] if c}
    video = {"frame", "x", "y", "label"} <= set(cols)
    coralnet = {"name", "row", "column", "label"} <= set(cols)
    if not (video or coralnet):
        raise InputError(f"{path}: columns {sorted(cols)} are neither frame,x,y,label[,confidence] nor CoralNet's "
                         "Name,Row,Column,Label", "rename the columns to one of those forms")
    root = Path(images) if images else path.parent
    out = []
    for n, r in enumerate(rows, start=2):
        try:
            label = (r[cols["label"]] or "").strip()
            conf = int(float(r[cols["confidence"]])) if "confidence" in cols and r[cols["confidence"]] else 0
            if video:
                p = PointLabel(int(r[cols["frame"]]), float(r[cols["x"]]), float(r[cols["y"]]), label, conf)
                if p.source < 0:
                    raise ValueError("negative frame")
            else:
                p = PointLabel(str(root / r[cols["name"]].strip()), float(r[cols["column"]]), float(r[cols["row"]]),
                               label, conf)
        except (TypeError, ValueError) as e:
            raise InputError(f"{path}, line {n}: not a point ({e})", "fix or remove that row") from None
        if not (np.isfinite(p.x) and np.isfinite(p.y)):
            raise InputError(f"{path}, line {n}: the point's pixel is not a number", "fix or remove that row")
        out.append(p)
    return out


def read_mapping(path: Path | None) -> dict[str, str]:
    """A ``label,target`` CSV (lower-cased keys); empty without a file."""
    if path is None:
        return {}
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise InputError(f"label mapping not found: {path}", "give a CSV of label,target rows") from None
    out = {}
    for r in rows:
        if len(r) >= 2 and r[0].strip() and r[0].strip().lower() != "label":
            out[r[0].strip().lower()] = r[1].strip()
    return out


@dataclass(frozen=True)
class Target:
    """What a label means: its coarse group and, when it names one, a Coralscapes class name."""

    coarse: str
    fine: str | None = None


def resolve_label(label: str, mapping: dict[str, str], table: C.ClassTable = C.CORALSCAPES) -> Target | None:
    """A label (after the mapping) as a Target; None for a label that means nothing known, which the
    caller reports; ``unsure`` maps to Target(UNSURE)."""
    text = mapping.get(label.strip().lower(), label).strip()
    key = text.lower().replace("-", "_")
    if key in COARSE or key == UNSURE:
        return Target(key)
    alias = _ALIASES.get(key.replace("_", " "))
    if alias:
        return Target(alias)
    by_name = {c.name.lower(): c.name for c in table}
    name = by_name.get(text.lower().replace("_", " ")) or by_name.get(text.lower())
    if name is None and text.isdigit():
        try:
            name = table.by_id(int(text)).name
        except KeyError:
            name = None
    if name is None:
        return None
    return Target(coarse_of_class(name), name)


@dataclass
class PointScores:
    """Counts behind the numbers: ``coarse`` is a confusion table over COARSE (rows truth, columns
    predicted), ``fine`` one over the model's class names for points labelled with a class."""

    coarse: np.ndarray
    fine: np.ndarray
    fine_names: list[str]
    skipped: int = 0

    @property
    def points(self) -> int:
        return int(self.coarse.sum())

    def coarse_accuracy(self) -> float:
        return _ratio(np.trace(self.coarse), self.coarse.sum())

    def sand_vs_hard(self) -> dict:
        """Points labelled sand or hard benthos (live coral + other hard): accuracy of the call sand /
        hard / anything else (counted wrong), sand recall and precision, hard recall."""
        s, l, h = (COARSE.index(k) for k in (SAND, LIVE, HARD_OTHER))
        rows = self.coarse[[s, l, h]]
        pred_sand = rows[:, s]
        pred_hard = rows[:, l] + rows[:, h]
        n = rows.sum()
        right = pred_sand[0] + pred_hard[1] + pred_hard[2]
        return {"points": int(n), "accuracy": _ratio(right, n), "sand_points": int(rows[0].sum()),
                "sand_recall": _ratio(pred_sand[0], rows[0].sum()),
                "sand_precision": _ratio(self.coarse[s, s], self.coarse[:, s].sum()),
                "hard_recall": _ratio(pred_hard[1:].sum(), rows[1:].sum()),
                "always_hard": _ratio(rows[1:].sum(), n)}

    def live_vs_other_hard(self) -> dict:
        """Points labelled live coral or other hard that the model called hard: which of the two."""
        l, h = COARSE.index(LIVE), COARSE.index(HARD_OTHER)
        sub = self.coarse[np.ix_([l, h], [l, h])]
        return {"points": int(sub.sum()), "accuracy": _ratio(np.trace(sub), sub.sum()),
                "live_recall": _ratio(sub[0, 0], sub[0].sum()), "other_hard_recall": _ratio(sub[1, 1], sub[1].sum())}

    def fine_accuracy(self) -> float:
        return _ratio(np.trace(self.fine), self.fine.sum())

    def summary(self) -> dict:
        return {"points": self.points, "skipped": self.skipped, "coarse_accuracy": self.coarse_accuracy(),
                "sand_vs_hard": self.sand_vs_hard(), "live_vs_other_hard": self.live_vs_other_hard(),
                "coarse_confusion": {"classes": list(COARSE), "rows_truth": self.coarse.tolist()},
                "fine_points": int(self.fine.sum()), "fine_accuracy": self.fine_accuracy(),
                "fine_confusion": {"classes": self.fine_names, "rows_truth": self.fine.tolist()}}


def _ratio(a, b) -> float:
    return float(a) / float(b) if b else float("nan")


@dataclass(frozen=True)
class ScoredPoint:
    """A point with what the model said there (for overlays and per-frame splits)."""

    point: PointLabel
    target: Target
    predicted: str  # class name
    predicted_coarse: str


def score(scored: list[ScoredPoint], class_names: list[str], skipped: int = 0) -> PointScores:
    """Confusion tables of scored points."""
    coarse = np.zeros((len(COARSE), len(COARSE)), np.int64)
    fine = np.zeros((len(class_names), len(class_names)), np.int64)
    index = {n: i for i, n in enumerate(class_names)}
    for s in scored:
        coarse[COARSE.index(s.target.coarse), COARSE.index(s.predicted_coarse)] += 1
        if s.target.fine in index:
            fine[index[s.target.fine], index[s.predicted]] += 1
    return PointScores(coarse, fine, list(class_names), skipped)


def by_confidence(scored: list[ScoredPoint], class_names: list[str], levels=(2, 3)) -> dict:
    """{c: PointScores.summary() of only the points whose label confidence is at least c} for each c
    of ``levels`` (a points file's 1-3, 3 = certain): how the net does on the labels the labeller was
    surer of. Empty when no point carries a confidence (0: not given)."""
    if not any(s.point.confidence for s in scored):
        return {}
    return {c: score([s for s in scored if s.point.confidence >= c], class_names).summary() for c in levels}


def rectified_pixels(camera, target, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (x, y) of the source camera's frame -> pixels of the rectified pinhole ``target``
    (a FrameAdapter's camera at any size)."""
    if camera.is_pinhole:
        xn, yn = (x - camera.cx) / camera.fx, (y - camera.cy) / camera.fy
    else:
        xn, yn = camera.undistort_normalized((x - camera.cx) / camera.fx, (y - camera.cy) / camera.fy)
    return target.fx * xn + target.cx, target.fy * yn + target.cy


# --- running the segmentation on the labelled frames -------------------------------------------

COARSE_COLORS = {SAND: (230, 200, 120), LIVE: (240, 90, 170), HARD_OTHER: (140, 140, 140), WATER: (40, 150, 230),
                 TAPE: (20, 230, 20), OTHER: (255, 255, 255)}


@dataclass
class LabelledFrame:
    """What the overlay of one frame needs: the source frame (H, W, 3) u1, the rectified frame and
    its predicted class ids (h, w) at the same size, and the points with their rectified pixels."""

    source: int | str
    rgb: np.ndarray
    rectified: np.ndarray
    labels: np.ndarray
    points: list[tuple[ScoredPoint, float, float]]


def video_frames(video: Path, wanted: set[int]):
    """(index, rgb) of the wanted frames, decoded in order (never by seeking)."""
    from .video import Dive

    dive = Dive.open([video])
    last = max(wanted)
    seen = set()
    for f in dive.frames(1):
        if f.index in wanted:
            seen.add(f.index)
            yield f.index, f.rgb
        if f.index >= last:
            break
    missing = sorted(wanted - seen)
    if missing:
        raise InputError(f"{len(missing)} labelled frame(s) are not in {video} (first: frame {missing[0]}; the "
                         f"video has {dive.expected_frames(1)})", "are the labels for this video? frames count from 0")


def image_frames(paths: set[str]):
    import cv2

    for p in sorted(paths):
        bgr = cv2.imread(p, cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"labelled image not found or not readable: {p}", "give --images the folder of the images")
        yield p, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def labelled_frames(sources: set, video: Path | None = None):
    """(source, rgb) of the frames points are on: decoded from ``video`` for frame indices, read
    from their files for CoralNet image paths; a mix-up of the two is one clear error."""
    if video is not None:
        if not all(isinstance(s, int) for s in sources):
            raise InputError("these are CoralNet image points, not video points", "give --images DIR, not a video")
        return video_frames(Path(video), sources)
    if not all(isinstance(s, str) for s in sources):
        raise InputError("these points are on video frames", "give the video they were labelled on")
    return image_frames(sources)


def predict_points(points: list[PointLabel], model: str, segment_cfg, camera_spec: str, video: Path | None = None,
                   mapping: dict[str, str] | None = None, device: str = "cpu", keep_frames: bool = False,
                   progress=None):
    """Run ``model`` as ``reeffield map`` runs it (``segment_cfg``: patch, zoom, overlap, flip) on the
    frames the points are on. Returns (scored points, points skipped, the model's class names,
    LabelledFrames when ``keep_frames``). Labels that resolve to nothing raise one InputError
    naming them, so a typo is never silently dropped."""
    from .models import create_session, resolve
    from .pipeline import load_camera
    from .segment import map_segmenter

    mapping = mapping or {}
    targets = {p.label: resolve_label(p.label, mapping) for p in points}
    unknown = sorted(k for k, v in targets.items() if v is None)
    if unknown:
        raise InputError(f"point labels not understood: {', '.join(repr(u) for u in unknown[:8])}",
                         "name a Coralscapes class or one of " + ", ".join(COARSE + (UNSURE,))
                         + ", or give --mapping label,target rows")
    info = resolve(model, "segment")
    sess = create_session(info, device, int8=segment_cfg.int8)
    names = [c.name for c in info.classes]
    by_source: dict = {}
    skipped = 0
    for p in points:
        if targets[p.label].coarse == UNSURE:
            skipped += 1
        else:
            by_source.setdefault(p.source, []).append(p)
    if not by_source:
        raise InputError("every labelled point is 'unsure'", "label some points with a class or group")
    frames = labelled_frames(set(by_source), video)
    scored: list[ScoredPoint] = []
    kept: list[LabelledFrame] = []
    seg = None
    for n, (source, rgb) in enumerate(frames):
        H, W = rgb.shape[:2]
        if seg is None or seg[0] != (W, H):  # once per frame size: the camera, its rectification, the tiles
            camera = load_camera(camera_spec, W, H)
            seg = ((W, H), camera, *map_segmenter(info, sess, camera, segment_cfg))
        _, camera, segmenter, adapter = seg
        canvas = adapter(rgb)
        rect = adapter.camera.scaled(W, H)  # the rectified camera at the video's own size
        labels = segmenter(canvas, (W, H)).labels
        ps = by_source[source]
        rx, ry = rectified_pixels(camera, rect, np.array([p.x for p in ps]), np.array([p.y for p in ps]))
        frame_points = []
        for p, u, v in zip(ps, rx, ry):
            iu, iv = int(round(u)), int(round(v))
            if not (0 <= iu < W and 0 <= iv < H):
                skipped += 1  # outside the rectified view (the lens' far corners)
                continue
            cls = info.classes.by_id(int(labels[iv, iu])).name
            s = ScoredPoint(p, targets[p.label], cls, coarse_of_class(cls))
            scored.append(s)
            frame_points.append((s, float(u), float(v)))
        if keep_frames:
            import cv2

            kept.append(LabelledFrame(source, rgb, cv2.resize(canvas, (W, H), interpolation=cv2.INTER_LINEAR),
                                      labels, frame_points))
        if progress:
            progress("frames", n + 1, len(by_source))
    return scored, skipped, names, kept


def overlay_png(frame: LabelledFrame, table: C.ClassTable, path: Path) -> None:
    """One PNG: the frame with its points (filled with the label's group colour; a green ring where
    the model agrees with the label's group, red where not) beside the model's classes blended on
    the rectified frame, with the same points; a legend of the groups and the classes shown."""
    import cv2

    H, W = frame.rgb.shape[:2]
    colours = table.color_lut()[frame.labels]
    right = (0.45 * frame.rectified + 0.55 * colours).astype(np.uint8)
    left = frame.rgb.copy()
    r = max(4, round(W / 200))
    for s, u, v in frame.points:
        ok = s.predicted_coarse == s.target.coarse
        ring = (40, 220, 40) if ok else (235, 30, 30)
        for img, (px, py) in ((left, (s.point.x, s.point.y)), (right, (u, v))):
            c = (int(round(px)), int(round(py)))
            cv2.circle(img, c, r + 3, ring, 3, cv2.LINE_AA)
            cv2.circle(img, c, r, COARSE_COLORS[s.target.coarse], -1, cv2.LINE_AA)
    shown = [table.by_id(int(i)) for i in np.unique(frame.labels)]
    legend_h = 28 * (1 + (len(shown) + len(COARSE) + 3) // 4)
    legend = np.full((legend_h, 2 * W, 3), 255, np.uint8)
    entries = [(f"label: {g}", COARSE_COLORS[g]) for g in COARSE] + \
              [("agrees", (40, 220, 40)), ("disagrees", (235, 30, 30))] + [(c.name, c.color) for c in shown]
    for i, (text, col) in enumerate(entries):
        x, y = 10 + (i % 4) * (W // 2), 20 + 28 * (i // 4)
        cv2.rectangle(legend, (x, y - 14), (x + 18, y + 4), tuple(int(v) for v in col), -1)
        cv2.rectangle(legend, (x, y - 14), (x + 18, y + 4), (0, 0, 0), 1)
        cv2.putText(legend, text, (x + 26, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    n_ok = sum(s.predicted_coarse == s.target.coarse for s, _, _ in frame.points)
    title = np.full((36, 2 * W, 3), 255, np.uint8)
    name = f"frame {frame.source}" if isinstance(frame.source, int) else Path(frame.source).name
    cv2.putText(title, f"{name}: {n_ok} of {len(frame.points)} points in the labelled group   |   left: the frame and "
                "its labels   right: the model's classes (rectified)", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 1, cv2.LINE_AA)
    img = np.vstack([title, np.hstack([left, right]), legend])
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    Path(path).write_bytes(buf.tobytes())  # inside the overlay folder's atomic_dir


def report_lines(summary: dict) -> list[str]:
    """The terminal report of PointScores.summary(): the firm number first, then the rough ones and
    the coarse confusion table (rows: the label, columns: what the model said)."""
    sh, lh = summary["sand_vs_hard"], summary["live_vs_other_hard"]

    def pct(v):
        return "  n/a" if v != v else f"{100 * v:5.1f}%"

    lines = [f"model: {summary['model']} ({summary.get('precision', 'fp32')})"] if "model" in summary else []
    lines += [f"points: {summary['points']} scored, {summary['skipped']} skipped (unsure, or outside the rectified view)",
             f"sand vs hard benthos: {pct(sh['accuracy'])} of {sh['points']} points (always answering 'hard': "
             f"{pct(sh['always_hard'])}); sand recall {pct(sh['sand_recall'])} of {sh['sand_points']}, "
             f"sand precision {pct(sh['sand_precision'])}, hard recall {pct(sh['hard_recall'])}",
             f"live coral vs other hard (rough: such labels are often a guess): {pct(lh['accuracy'])} of "
             f"{lh['points']} points called hard",
             f"coarse groups: {pct(summary['coarse_accuracy'])}"]
    cc = summary["coarse_confusion"]
    lines.append("  label \\ model  " + "".join(f"{c:>11s}" for c in cc["classes"]))
    for name, row in zip(cc["classes"], cc["rows_truth"]):
        if sum(row):
            lines.append(f"  {name:14s} " + "".join(f"{v:11d}" for v in row))
    if summary["fine_points"]:
        lines.append(f"classes (points labelled with a class name): {pct(summary['fine_accuracy'])} of "
                     f"{summary['fine_points']}")
    for c, cs in summary.get("by_label_confidence", {}).items():
        s = cs["sand_vs_hard"]
        lines.append(f"labels of confidence >= {c}: sand vs hard {pct(s['accuracy'])} of {s['points']} points, "
                     f"sand recall {pct(s['sand_recall'])} of {s['sand_points']}, hard recall {pct(s['hard_recall'])}")
    return lines
