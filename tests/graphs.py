"""Tiny ONNX graphs with known outputs, built with onnx.helper (no torch), for runtime tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _meta(model, metadata: dict) -> None:
    for k, v in metadata.items():
        e = model.metadata_props.add()
        e.key = k
        e.value = json.dumps(v)


def depthpose_graph(path: Path, N: int = 3, W: int = 32, H: int = 24, depth: float = 2.0,
                    step=(0.1, 0.0, 0.0), uncertainty: bool = True, units: str = "relative",
                    metadata: dict | None = None, frames_dtype=TensorProto.UINT8) -> Path:
    """depth = constant ``depth`` everywhere; pose = a constant translation ``step`` per frame
    (T_cam_k <- cam_k+1 moves the camera by ``step`` in its own frame); uncertainty = the pixel's
    column index (so the most uncertain 35% are the right-hand columns)."""
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = step
    pose = np.broadcast_to(T, (1, N - 1, 4, 4)).copy()
    unc = np.broadcast_to(np.arange(W, dtype=np.float32)[None, None, None, :], (1, N, H, W)).copy()
    nodes = [
        helper.make_node("Shape", ["frames"], ["shape"]),
        helper.make_node("Slice", ["shape", "s0", "s4"], ["shape4"]),
        helper.make_node("ConstantOfShape", ["shape4"], ["depth"],
                         value=helper.make_tensor("v", TensorProto.FLOAT, [1], [depth])),
        helper.make_node("Slice", ["shape", "s0", "s1"], ["batch"]),
        helper.make_node("Concat", ["batch", "pose_tail"], ["pose_shape"], axis=0),
        helper.make_node("Expand", ["pose_const", "pose_shape"], ["pose"]),
    ]
    inits = [numpy_helper.from_array(np.array([0], np.int64), "s0"),
             numpy_helper.from_array(np.array([4], np.int64), "s4"),
             numpy_helper.from_array(np.array([1], np.int64), "s1"),
             numpy_helper.from_array(np.array([N - 1, 4, 4], np.int64), "pose_tail"),
             numpy_helper.from_array(pose, "pose_const")]
    outputs = [helper.make_tensor_value_info("depth", TensorProto.FLOAT, ["B", N, H, W]),
               helper.make_tensor_value_info("pose", TensorProto.FLOAT, ["B", N - 1, 4, 4])]
    if uncertainty:
        nodes += [helper.make_node("Concat", ["batch", "unc_tail"], ["unc_shape"], axis=0),
                  helper.make_node("Expand", ["unc_const", "unc_shape"], ["uncertainty"])]
        inits += [numpy_helper.from_array(np.array([N, H, W], np.int64), "unc_tail"),
                  numpy_helper.from_array(unc, "unc_const")]
        outputs.append(helper.make_tensor_value_info("uncertainty", TensorProto.FLOAT, ["B", N, H, W]))
    graph = helper.make_graph(nodes, "depthpose_test",
                              [helper.make_tensor_value_info("frames", frames_dtype, ["B", N, H, W, 3])],
                              outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"reeffield.kind": "depthpose", "reeffield.schema": 1, "reeffield.input_size": [W, H],
            "reeffield.license": "test", "reeffield.trained_on": "nothing (test graph)", "reeffield.window": N,
            "reeffield.intrinsics": {"fx": 30.0, "fy": 30.0, "cx": W / 2, "cy": H / 2}, "reeffield.depth_units": units}
    meta.update(metadata or {})
    _meta(model, {k: v for k, v in meta.items() if v is not None})
    onnx.save(model, str(path))
    return path


def segment_graph(path: Path, W: int = 32, H: int = 24, class_ids=(5, 9), label_map: np.ndarray | None = None,
                  patch=(9600, 6400), overlap: float = 0.0, metadata: dict | None = None, channels: int | None = None) -> Path:
    """probs = a fixed one-hot map (label_map: (H, W) channel indices; default all channel 0). The
    default patch is larger than the test clips (96x64) and of their 3:2 aspect: one tile a frame."""
    from reeffield.classes import CORALSCAPES

    C = channels or len(class_ids)
    lm = np.zeros((H, W), np.int64) if label_map is None else label_map
    onehot = np.zeros((1, C, H, W), np.float32)
    for c in range(C):
        onehot[0, c] = (lm == c) * 0.9 + 0.1 / C
    nodes = [helper.make_node("Shape", ["image"], ["shape"]),
             helper.make_node("Slice", ["shape", "s0", "s1"], ["batch"]),
             helper.make_node("Concat", ["batch", "tail"], ["out_shape"], axis=0),
             helper.make_node("Expand", ["probs_const", "out_shape"], ["probs"])]
    inits = [numpy_helper.from_array(np.array([0], np.int64), "s0"),
             numpy_helper.from_array(np.array([1], np.int64), "s1"),
             numpy_helper.from_array(np.array([C, H, W], np.int64), "tail"),
             numpy_helper.from_array(onehot, "probs_const")]
    graph = helper.make_graph(nodes, "segment_test",
                              [helper.make_tensor_value_info("image", TensorProto.UINT8, ["B", H, W, 3])],
                              [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["B", C, H, W])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"reeffield.kind": "segment", "reeffield.schema": 1, "reeffield.input_size": [W, H],
            "reeffield.license": "test", "reeffield.trained_on": "nothing (test graph)",
            "reeffield.classes": CORALSCAPES.subset(class_ids).to_metadata(), "reeffield.patch": list(patch),
            "reeffield.overlap": overlap}
    meta.update(metadata or {})
    _meta(model, {k: v for k, v in meta.items() if v is not None})
    onnx.save(model, str(path))
    return path


def write_clip(path: Path, W: int = 96, H: int = 64, frames: int = 60, fps: float = 30.0, seed: int = 0) -> Path:
    """A small MPEG-4 clip of noise (content does not matter to constant graphs)."""
    import cv2

    rng = np.random.default_rng(seed)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for _ in range(frames):
        w.write(rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    w.release()
    return path


def pinhole_json(path: Path, W: int = 96, H: int = 64, f: float = 80.0) -> Path:
    path.write_text(json.dumps({"width": W, "height": H, "fx": f, "fy": f, "cx": (W - 1) / 2, "cy": (H - 1) / 2}))
    return path
