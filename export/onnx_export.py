"""Export trained networks to reeffield's ONNX contract (DESIGN.md), check them against torch and
write the manifest entry.

    python -m export.onnx_export depthpose runs/dp/best.pt --out models/depthpose.onnx --calib data/synth/val/*
    python -m export.onnx_export segment runs/seg/best.pt --out models/segment.onnx --calib data/synth/val/*

The wrappers take uint8 NHWC and normalise inside the graph, so the runtime feeds raw RGB. Batch is
dynamic. The parity check runs onnxruntime and torch on real frames and fails above a tolerance.
With ``--int8`` a statically quantised copy is evaluated next to the fp32 graph and kept only when
it is faster and its accuracy loss is small; a segment copy is calibrated on ``--calib-frames`` frames
of each ``--calib`` dive and of each ``--calib-real`` file (export.pseudo_label's frames of real
video), so its activation ranges are those of the footage it will run on. A kept copy sits beside
the graph and is named in its manifest entry; the runtime runs it on the CPU (``segment.int8``).

    python -m export.onnx_export segment runs/seg/best.pt --out models/segment.onnx --calib data/synth/val/dive2000 \
        --int8 --calib-real runs/pseudo/demo_t17.npz
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from reeffield import classes as C
from reeffield.models import int8_path, sha256

from .nets import DepthPoseNet, SegNet, normalise

SCHEMA = 1
LICENSE = "Apache-2.0"


class DepthPoseWrapper(nn.Module):
    """frames uint8 [B, N, H, W, 3] -> depth [B, N, H, W], pose [B, N-1, 4, 4], uncertainty [B, N, H, W]."""

    def __init__(self, net: DepthPoseNet):
        super().__init__()
        self.net = net

    def forward(self, frames):
        depth, unc, pose = self.net(normalise(frames))
        return depth, pose, unc


class SegmentWrapper(nn.Module):
    """image uint8 [B, H, W, 3] -> probs float32 [B, C, H, W] (softmax)."""

    def __init__(self, net: SegNet):
        super().__init__()
        self.net = net

    def forward(self, image):
        return channel_softmax(self.net(normalise(image)))


def channel_softmax(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over dim 1 written out: onnxruntime's Softmax on the channel axis of an NCHW
    tensor transposes internally and costs more than the whole network."""
    e = torch.exp(logits - logits.amax(dim=1, keepdim=True))
    return e / e.sum(dim=1, keepdim=True)


def set_metadata(path: Path, metadata: dict) -> None:
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for k, v in metadata.items():
        entry = model.metadata_props.add()
        entry.key = k
        entry.value = json.dumps(v)
    onnx.save(model, str(path))


def export_graph(wrapper: nn.Module, example: torch.Tensor, path: Path, input_name: str, output_names: list[str],
                 dynamic: dict) -> None:
    wrapper.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(wrapper, (example,), str(path), input_names=[input_name], output_names=output_names,
                          dynamic_axes=dynamic, opset_version=17, dynamo=False)


def depthpose_metadata(meta: dict, K: np.ndarray, trained_on: str) -> dict:
    W, H = meta["size"]
    return {"reeffield.kind": "depthpose", "reeffield.schema": SCHEMA, "reeffield.input_size": [W, H],
            "reeffield.license": LICENSE, "reeffield.trained_on": trained_on, "reeffield.window": meta["window"],
            "reeffield.intrinsics": {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])},
            "reeffield.depth_units": "relative"}


def describe_training(sources: list[str]) -> str:
    """The ``reeffield.trained_on`` text: the synthetic dives by seed, then any other sources (a
    real video used unlabelled, point labels) as the training script named them."""
    dives = [s for s in sources if s.startswith("dive")]
    other = [s for s in sources if not s.startswith("dive")]
    text = "synthetic reef dives (reeffield synth, seeds " + ", ".join(dives) + ")" if dives else ""
    return "; ".join([t for t in (text, *other) if t])


def segment_metadata(meta: dict, trained_on: str, patch, overlap: float) -> dict:
    W, H = meta["size"]
    table = C.CORALSCAPES.subset(meta["class_ids"])
    out = {"reeffield.kind": "segment", "reeffield.schema": SCHEMA, "reeffield.input_size": [W, H],
           "reeffield.license": LICENSE, "reeffield.trained_on": trained_on, "reeffield.classes": table.to_metadata(),
           "reeffield.patch": list(patch), "reeffield.overlap": overlap,
           # what footage it learnt from: the map warns when a synthetic-only net meets real video
           "reeffield.domain": meta.get("domain", "synthetic")}
    if meta.get("imagenet_init"):
        out["reeffield.init"] = meta["imagenet_init"]  # where the encoder's starting weights came from
    return out


def ort_session(path: Path, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def parity(wrapper: nn.Module, path: Path, inputs: list[np.ndarray], input_name: str) -> float:
    """Max |onnxruntime - torch| over all outputs and inputs, relative to each output's scale."""
    sess = ort_session(path)
    worst = 0.0
    with torch.no_grad():
        for x in inputs:
            ref = wrapper(torch.from_numpy(x))
            ref = ref if isinstance(ref, tuple) else (ref,)
            got = sess.run(None, {input_name: x})
            for r, g in zip(ref, got):
                r = r.numpy()
                scale = max(1e-6, float(np.abs(r).max()))
                worst = max(worst, float(np.abs(r - g).max()) / scale)
    return worst


def time_ms(fn, repeat: int = 10) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def quantize_int8(fp32: Path, out: Path, calib: list[np.ndarray], input_name: str) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(calib)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {input_name: x}

    pre = out.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)
    quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=True,
                    nodes_to_exclude=[])
    pre.unlink()


def calibration_images(clips, real: list[Path], size: tuple[int, int], per_source: int) -> list[np.ndarray]:
    """``per_source`` frames, evenly spaced, of each synthetic clip (already at ``size``) and of each
    real-frame file (``frames`` uint8 [N, H, W, 3], resized to ``size`` by pixel area): [1, H, W, 3] each."""
    import cv2

    out = []
    for frames in [c.frames for c in clips] + [np.load(p)["frames"] for p in real]:
        for i in np.linspace(0, len(frames) - 1, per_source).astype(int):
            f = frames[i]
            if f.shape[1::-1] != tuple(size):
                f = cv2.resize(f, tuple(size), interpolation=cv2.INTER_AREA)
            out.append(np.ascontiguousarray(f[None]))
    return out


def accuracy_on(sess, kind: str, clips, meta: dict, max_items: int = 60) -> dict:
    """Quick accuracy of a session on calibration clips: pixel accuracy against the GT labels
    (segment) or AbsRel against GT depth (depthpose), for the int8-vs-fp32 decision."""
    if kind == "segment":
        lut = np.full(256, 255, np.int64)
        lut[meta["class_ids"]] = np.arange(len(meta["class_ids"]))
        lut[0] = 255
        hit = tot = 0
        for c in clips:
            for f in range(0, len(c.frames), max(1, len(c.frames) // max_items)):
                p = sess.run(None, {"image": np.ascontiguousarray(c.frames[f][None])})[0][0].argmax(0)
                t = lut[c.labels[f]]
                ok = t != 255
                hit += int((p[ok] == t[ok]).sum())
                tot += int(ok.sum())
        return {"pixel_accuracy": hit / max(tot, 1)}
    N = meta["window"]
    rel = []
    for c in clips:
        for s in range(0, len(c.frames) - N, max(1, (len(c.frames) - N) // max_items)):
            d = sess.run(None, {"frames": c.frames[s:s + N][None]})[0][0]
            g = c.depth[s:s + N]
            m = (g > 0) & (g < 15)
            rel.append(float((np.abs(d - g)[m] / g[m]).mean()))
    return {"absrel": float(np.mean(rel))}


def manifest_entry(path: Path, metadata: dict, extra: dict) -> dict:
    return {"file": path.name, "sha256": sha256(path), "bytes": path.stat().st_size,
            "kind": metadata["reeffield.kind"], "contract": {k: v for k, v in metadata.items()}, **extra}


def update_manifest(manifest: Path, name: str, entry: dict) -> None:
    data = json.loads(manifest.read_text()) if manifest.exists() else {"schema": SCHEMA, "models": {}}
    data["models"][name] = entry
    manifest.write_text(json.dumps(data, indent=2) + "\n")


def load_checkpoint(kind: str, path: Path):
    state = torch.load(path, map_location="cpu", weights_only=True)
    meta = state["meta"]
    if kind == "depthpose":
        net = DepthPoseNet(meta["window"], meta["backbone"], meta.get("seq_backbone"), act=meta.get("act", "elu"))
    else:
        net = SegNet(len(meta["class_ids"]), meta["backbone"], act=meta.get("act", "relu"), norm=meta.get("norm", "batch"))
    net.load_state_dict(state["model"])
    net.eval()
    return net, meta, state


def main(argv=None) -> None:
    from .data import load_synth_dive

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=["depthpose", "segment"])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--calib", nargs="*", default=[], help="synthetic dives for parity, calibration and accuracy")
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--int8", action="store_true")
    ap.add_argument("--calib-real", nargs="*", type=Path, default=[],
                    help="segment --int8: real frames to calibrate on too (export.pseudo_label's .npz files)")
    ap.add_argument("--calib-frames", type=int, default=16,
                    help="segment --int8: frames calibrated on per --calib dive and per --calib-real file")
    ap.add_argument("--tolerance", type=float, default=1e-3)
    ap.add_argument("--size", default=None,
                    help="segment: network input W x H of the graph (default: the training crops' size). The "
                         "U-Net is fully convolutional, so it can run on more pixels than it was trained on; "
                         "sides divisible by 32")
    ap.add_argument("--patch", default="5312x2988",
                    help="segment: source patch W x H in pixels of the full frame (default: the largest 16:9 "
                         "frame a GoPro records, so a net trained on whole frames sees whole frames)")
    ap.add_argument("--overlap", type=float, default=0.1)
    ap.add_argument("--manifest", type=Path, default=None)
    ap.add_argument("--name", default=None, help="manifest key (default: the file stem)")
    ap.add_argument("--command", default=None, help="the training command to record in the manifest")
    args = ap.parse_args(argv)

    net, meta, state = load_checkpoint(args.kind, args.checkpoint)
    if args.size:
        if args.kind != "segment":
            ap.error("--size is for segment graphs (the depth-pose graph's K is tied to its training size)")
        W, H = (int(v) for v in args.size.lower().split("x"))
        if W % 32 or H % 32:
            ap.error(f"--size {args.size}: both sides must be divisible by 32 (the U-Net halves them 5 times)")
        meta = {**meta, "size": [W, H], "training_size": meta["size"]}
    W, H = meta["size"]
    clips = [load_synth_dive(Path(d), (W, H), args.cache) for d in args.calib]
    trained_on = describe_training(meta.get("trained_on", []))
    if args.kind == "depthpose":
        N = meta["window"]
        wrapper = DepthPoseWrapper(net)
        inputs = [c.frames[s:s + N][None] for c in clips for s in (0, len(c.frames) // 2)] or [
            np.random.default_rng(0).integers(0, 255, (1, N, H, W, 3), dtype=np.uint8)]
        example = torch.from_numpy(inputs[0])
        export_graph(wrapper, example, args.out, "frames", ["depth", "pose", "uncertainty"],
                     {"frames": {0: "batch"}, "depth": {0: "batch"}, "pose": {0: "batch"}, "uncertainty": {0: "batch"}})
        metadata = depthpose_metadata(meta, np.asarray(meta["K"]), trained_on)
        input_name = "frames"
    else:
        wrapper = SegmentWrapper(net)
        inputs = [c.frames[s][None] for c in clips for s in (0, len(c.frames) // 2)] or [
            np.random.default_rng(0).integers(0, 255, (1, H, W, 3), dtype=np.uint8)]
        inputs = [np.ascontiguousarray(x) for x in inputs]
        example = torch.from_numpy(inputs[0])
        export_graph(wrapper, example, args.out, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
        pw, ph = (int(v) for v in args.patch.lower().split("x"))
        metadata = segment_metadata(meta, trained_on, (pw, ph), args.overlap)
        input_name = "image"
    set_metadata(args.out, metadata)
    err = parity(wrapper, args.out, inputs, input_name)
    print(f"parity onnxruntime vs torch: max relative error {err:.2e} (tolerance {args.tolerance:g})")
    if err > args.tolerance:
        args.out.unlink()
        sys.exit(f"parity check failed: {err:.2e} > {args.tolerance:g}; the graph was not kept")
    sess = ort_session(args.out)
    x0 = inputs[0]
    with torch.no_grad():
        torch_ms = time_ms(lambda: wrapper(torch.from_numpy(x0)))
    ort_ms = time_ms(lambda: sess.run(None, {input_name: x0}))
    extra = {"parity_max_rel_error": err, "ms_per_call_ort_fp32": ort_ms, "ms_per_call_torch": torch_ms,
             "val": state.get("val", {}), "training_step": state.get("step"), "training_command": args.command,
             "trained_on": trained_on}
    print(f"ms per call: onnxruntime {ort_ms:.1f}, torch eager {torch_ms:.1f}")
    if args.int8:
        q = int8_path(args.out)
        calib = (calibration_images(clips, args.calib_real, (W, H), args.calib_frames) if args.kind == "segment"
                 else inputs)
        quantize_int8(args.out, q, calib, input_name)
        set_metadata(q, metadata)
        sq = ort_session(q)
        fp = accuracy_on(sess, args.kind, clips, meta)
        i8 = accuracy_on(sq, args.kind, clips, meta)
        ms = time_ms(lambda: sq.run(None, {input_name: x0}))
        # keep int8 only when it is faster and loses little: 1 point of pixel accuracy, or 0.01 AbsRel
        loss = (fp["pixel_accuracy"] - i8["pixel_accuracy"]) if args.kind == "segment" else (i8["absrel"] - fp["absrel"])
        keep = loss <= (0.01 if args.kind == "segment" else 0.01) and ms < ort_ms
        extra["int8"] = {"file": q.name if keep else None, "kept": keep, "ms_per_call": ms, "fp32_accuracy": fp,
                         "int8_accuracy": i8, "sha256": sha256(q) if keep else None,
                         "calibration": [str(p) for p in [*args.calib, *args.calib_real]], "calibration_frames": len(calib)}
        print("int8:", extra["int8"])
        if not keep:
            q.unlink()
            print("int8 dropped: its accuracy loss or speed does not justify it")
    if args.manifest:
        update_manifest(args.manifest, args.name or args.out.stem, manifest_entry(args.out, metadata, extra))


if __name__ == "__main__":
    main()
