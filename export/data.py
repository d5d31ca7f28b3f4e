"""Training data: windows of consecutive frames (any video, or synthetic dives with GT) and
segmentation samples (synthetic dives, Cityscapes/Coralscapes layout, image + mask folders).

Frames are decoded once, sequentially (never by seeking), resized to the training size and cached
as .npz next to the cache root, so epochs read arrays rather than video.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from reeffield.camera import Camera, FrameAdapter, profile
from reeffield.io.trajectory import read_tum


@dataclass
class Clip:
    """A decoded, resized clip: frames (F, H, W, 3) u1, K at that size, frame times (F,), and
    optionally GT depth (F, H, W) f4 (0 = none), labels (F, H, W) u1 and poses (F, 4, 4)."""

    frames: np.ndarray
    K: np.ndarray
    times: np.ndarray
    depth: np.ndarray | None = None
    labels: np.ndarray | None = None
    poses: np.ndarray | None = None
    name: str = ""


def _cache_path(cache: Path, key: str) -> Path:
    return cache / (hashlib.sha1(key.encode()).hexdigest()[:16] + ".npz")


def read_frames(video: Path, size: tuple[int, int], every: int = 1, camera: Camera | None = None):
    """Decode ``video`` sequentially, keep every ``every``-th frame, undistort with ``camera`` if it
    has distortion, resize to ``size`` (W, H). Returns (frames, kept indices, fps, pinhole camera)."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise FileNotFoundError(f"cannot open video {video}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    W0 = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    H0 = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    cam = (camera or profile("hero10-linear-housing-rectified")).scaled(W0, H0)
    adapt = FrameAdapter(cam, size)
    frames, kept = [], []
    k = 0
    while True:
        if k % every:
            if not cap.grab():
                break
            k += 1
            continue
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(adapt(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
        kept.append(k)
        k += 1
    cap.release()
    return np.stack(frames), np.array(kept), fps, adapt.camera


def load_synth_dive(folder: Path, size: tuple[int, int], cache: Path) -> Clip:
    """A ``reeffield synth`` dive at its GT frames, resized to ``size``. A dive with lens
    distortion (``--lens hero10``) is rectified as the runtime rectifies it, its GT maps remapped
    with nearest neighbours (``reeffield.evaluate.gt_frames``), so K is the rectified pinhole's."""
    folder = Path(folder)
    scene = json.loads((folder / "scene.json").read_text())
    key = f"synth:{folder.resolve()}:{size}:{scene['spec']['seed']}:{scene['frames']}"
    path = _cache_path(cache, key)
    if path.exists():
        z = np.load(path)
        return Clip(z["frames"], z["K"], z["times"], z["depth"], z["labels"], z["poses"], folder.name)
    cam = Camera.from_dict(json.loads((folder / "gt/intrinsics.json").read_text()))
    clip = _read_synth(folder, size, scene, cam) if cam.is_pinhole else _read_synth_rectified(folder, size)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, frames=clip.frames, K=clip.K, times=clip.times, depth=clip.depth, labels=clip.labels,
             poses=clip.poses)
    return clip


def _read_synth_rectified(folder: Path, size: tuple[int, int]) -> Clip:
    from reeffield.evaluate import gt_frames

    frames, depth, labels, poses, times = [], [], [], [], []
    target = None
    for rgb, d, lab, T, t, target in gt_frames(folder, size):
        frames.append(rgb)
        depth.append(d.astype(np.float32))
        labels.append(lab.astype(np.uint8))
        poses.append(T)
        times.append(t)
    return Clip(np.stack(frames), target.K, np.array(times), np.stack(depth), np.stack(labels), np.stack(poses),
                folder.name)


def _read_synth(folder: Path, size: tuple[int, int], scene: dict, cam: Camera) -> Clip:
    every = scene["spec"]["gt_every"]
    frames, kept, fps, _ = read_frames(folder / "dive.mp4", size, every, cam)
    times, poses = read_tum(folder / "gt/trajectory.txt")
    W, H = size
    depth = np.zeros((len(kept), H, W), np.float32)
    labels = np.zeros((len(kept), H, W), np.uint8)
    for i, k in enumerate(kept):
        d = cv2.imread(str(folder / f"gt/depth/{k:06d}.tiff"), cv2.IMREAD_UNCHANGED)
        lab = cv2.imread(str(folder / f"gt/labels/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        depth[i] = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
        labels[i] = cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST)
    return Clip(frames, cam.scaled(W, H).K, times[kept], depth, labels, poses[kept], folder.name)


def load_video(video: Path, size: tuple[int, int], fps: float, cache: Path, camera: Camera | None = None) -> Clip:
    """Any dive video (no labels), at about ``fps`` frames per second."""
    cap = cv2.VideoCapture(str(video))
    native = cap.get(cv2.CAP_PROP_FPS) or 30.0
    cap.release()
    every = max(1, int(round(native / fps)))
    key = f"video:{Path(video).resolve()}:{size}:{every}"
    path = _cache_path(cache, key)
    if path.exists():
        z = np.load(path)
        return Clip(z["frames"], z["K"], z["times"], name=Path(video).name)
    frames, kept, native, target = read_frames(Path(video), size, every, camera)
    clip = Clip(frames, target.K, kept / native, name=Path(video).name)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, frames=frames, K=target.K, times=clip.times)
    return clip


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_world_cam -> (N-1, 4, 4) T_cam_i <- cam_i+1."""
    return np.stack([np.linalg.inv(poses[i]) @ poses[i + 1] for i in range(len(poses) - 1)])


class WindowDataset(Dataset):
    """Windows of N consecutive (kept) frames from clips, with colour jitter and flips.

    Item: frames uint8 [N, H, W, 3], K [3, 3], and where the clip has GT: depth [N, H, W],
    pose [N-1, 4, 4], has_gt (bool).
    """

    def __init__(self, clips: list[Clip], window: int, augment: bool = True, seed: int = 0):
        self.clips = clips
        self.window = window
        self.augment = augment
        self.index = [(c, s) for c, clip in enumerate(clips) for s in range(len(clip.frames) - window + 1)]
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i):
        c, s = self.index[i]
        clip = self.clips[c]
        N = self.window
        frames = clip.frames[s:s + N].copy()
        K = clip.K.copy()
        H, W = frames.shape[1:3]
        has_gt = clip.depth is not None
        depth = clip.depth[s:s + N].astype(np.float32) if has_gt else np.zeros((N, H, W), np.float32)
        pose = relative_poses(clip.poses[s:s + N]) if has_gt else np.tile(np.eye(4), (N - 1, 1, 1))
        if self.augment:
            rng = np.random.default_rng(self.rng.integers(1 << 31) + i)
            if rng.random() < 0.5:  # mirror: x -> -x in every camera frame
                frames = frames[:, :, ::-1].copy()
                depth = depth[:, :, ::-1].copy()
                K[0, 2] = W - 1 - K[0, 2]
                F = np.diag([-1.0, 1.0, 1.0, 1.0])
                pose = np.stack([F @ p @ F for p in pose])
            if rng.random() < 0.5:  # time reversal: the diver swims the other way
                frames = frames[::-1].copy()
                depth = depth[::-1].copy()
                pose = np.stack([np.linalg.inv(p) for p in pose[::-1]])
            frames = colour_jitter(frames, rng)
        return {"frames": torch.from_numpy(np.ascontiguousarray(frames)), "K": torch.from_numpy(K).float(),
                "depth": torch.from_numpy(np.ascontiguousarray(depth)), "pose": torch.from_numpy(pose).float(),
                "has_gt": torch.tensor(has_gt)}


def colour_jitter(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The same brightness / contrast / per-channel gain for all frames of a window [N, H, W, 3]."""
    x = frames.astype(np.float32)
    gain = rng.uniform(0.85, 1.15) * rng.uniform(0.9, 1.1, size=3)
    contrast = rng.uniform(0.85, 1.15)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * contrast + mean
    x = x * gain
    return np.clip(x, 0, 255).astype(np.uint8)


# --- segmentation -----------------------------------------------------------------------------

def label_lut(class_ids: list[int]) -> np.ndarray:
    """(256,) uint8: class id -> channel index, 255 = ignore (unlabeled or not in the table)."""
    lut = np.full(256, 255, np.uint8)
    for i, cid in enumerate(class_ids):
        lut[cid] = i
    lut[0] = 255
    return lut


def cityscapes_pairs(root: Path) -> list[tuple[Path, Path]]:
    """Coralscapes / Cityscapes layout: leftImg8bit/<split>/<city>/*_leftImg8bit.png with
    gtFine/<split>/<city>/*_gtFine_labelIds.png."""
    root = Path(root)
    pairs = []
    for img in sorted((root / "leftImg8bit").rglob("*_leftImg8bit.png")):
        rel = img.relative_to(root / "leftImg8bit")
        mask = root / "gtFine" / rel.parent / img.name.replace("_leftImg8bit.png", "_gtFine_labelIds.png")
        if mask.exists():
            pairs.append((img, mask))
    return pairs


def folder_pairs(images: Path, masks: Path) -> list[tuple[Path, Path]]:
    """Image and mask PNGs with the same stem in two folders."""
    out = []
    for img in sorted(Path(images).iterdir()):
        m = Path(masks) / (img.stem + ".png")
        if img.suffix.lower() in (".png", ".jpg", ".jpeg") and m.exists():
            out.append((img, m))
    return out


class SegDataset(Dataset):
    """Image + class-id mask samples with flips and random resized crops (scale ``scale_range``,
    default 0.5–1.4, of a full-frame fit; aspect 0.7–1.4). Sources: in-memory arrays (synthetic
    dives) and file pairs.
    Item: image uint8 [H, W, 3], target int64 [H, W] (channel index, 255 = ignore).

    A crop cannot be larger than the frame: scales below 1 show the whole frame, unless
    ``zoom_out``, where the window grows past the frame and is filled by mirroring it (the shipped
    model was trained without it)."""

    def __init__(self, size: tuple[int, int], class_ids: list[int], arrays=(), files=(), augment=True, seed=0,
                 zoom_out: bool = False, scale_range: tuple[float, float] = (0.5, 1.4), restyle=None,
                 passthrough: dict[int, int] | None = None):
        self.size = size
        # restyle(image (H, W, 3) u1 at the output size, rng) -> image: a look of another domain
        # (export.train_transfer's Fourier style of real frames and underwater augmentation)
        self.restyle = restyle
        self.zoom_out = zoom_out
        self.scale_range = scale_range
        self.lut = label_lut(class_ids)
        # label ids that are not classes but codes the loss reads (a partial label), id -> target code
        for label_id, code in (passthrough or {}).items():
            self.lut[label_id] = code
        self.arrays = list(arrays)  # (images [F, H, W, 3], labels [F, H, W])
        self.items = [("a", a, f) for a, (imgs, _) in enumerate(self.arrays) for f in range(len(imgs))]
        self.items += [("f", p, None) for p in files]
        self.augment = augment
        self.seed = seed

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, i):
        kind, a, f = self.items[i]
        if kind == "a":
            return self.arrays[a][0][f], self.arrays[a][1][f]
        img = cv2.cvtColor(cv2.imread(str(a[0]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        mask = cv2.imread(str(a[1]), cv2.IMREAD_UNCHANGED)
        if mask.ndim == 3:
            mask = mask[..., 0]
        return img, mask

    def __getitem__(self, i):
        img, mask = self._load(i)
        W, H = self.size
        if self.augment:
            rng = np.random.default_rng((self.seed, i, np.random.randint(1 << 30)))
            scale = rng.uniform(*self.scale_range)
            aspect = math.exp(rng.uniform(math.log(0.7), math.log(1.4)))
            h0, w0 = img.shape[:2]
            # crop of (scale x output size) in source pixels relative to a full-frame fit
            fit = min(w0 / W, h0 / H)
            cw = max(8, int(W * fit / scale * math.sqrt(aspect)))
            ch = max(8, int(H * fit / scale / math.sqrt(aspect)))
            if not self.zoom_out:
                cw, ch = min(w0, cw), min(h0, ch)
            elif cw > w0 or ch > h0:
                # zoom out (scale < 1): a window larger than the frame, filled by mirroring it, so
                # the network also sees objects smaller than the training videos show them (a
                # wider lens or a higher swim); mirrored labels stay consistent with the pixels
                px, py = max(0, cw - w0), max(0, ch - h0)
                img = cv2.copyMakeBorder(np.ascontiguousarray(img), py // 2, py - py // 2, px // 2, px - px // 2,
                                         cv2.BORDER_REFLECT_101)
                mask = cv2.copyMakeBorder(np.ascontiguousarray(mask), py // 2, py - py // 2, px // 2, px - px // 2,
                                          cv2.BORDER_REFLECT_101)
                h0, w0 = img.shape[:2]
            x0 = int(rng.integers(0, w0 - cw + 1))
            y0 = int(rng.integers(0, h0 - ch + 1))
            img = img[y0:y0 + ch, x0:x0 + cw]
            mask = mask[y0:y0 + ch, x0:x0 + cw]
            if rng.random() < 0.5:
                img = img[:, ::-1]
                mask = mask[:, ::-1]
            img = colour_jitter(img[None], rng)[0]
        img = cv2.resize(np.ascontiguousarray(img), (W, H), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(np.ascontiguousarray(mask), (W, H), interpolation=cv2.INTER_NEAREST)
        if self.augment and self.restyle is not None:
            img = self.restyle(img, rng)
        return {"image": torch.from_numpy(img), "target": torch.from_numpy(self.lut[mask].astype(np.int64))}


def read_class_csv(path: Path) -> list[dict]:
    """A class table CSV (id,name,r,g,b[,roles]) -> [{id, name, color}]."""
    with open(path, newline="") as f:
        return [{"id": int(r["id"]), "name": r["name"], "color": [int(r["r"]), int(r["g"]), int(r["b"])]}
                for r in csv.DictReader(f)]
