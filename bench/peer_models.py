"""The published peer architectures a user can convert (issue 34, item 4), at their published input
sizes, against the shipped networks: ms per call in torch eager and in onnxruntime (fp32, batch 1,
2 threads), and what that costs a map.

    python -m bench.peer_models            # writes bench/results/peer_models.md

Peers, randomly initialised (their speed does not depend on the weights; no checkpoint is
downloaded): the Coralscapes SegFormer (MiT-B2, 768-wide decoder, 40 classes, 1024x1024;
export.convert.coralscapes_segformer_config), SC-SfMLearner's ResNet-18 DispResNet + PoseResNet
at 832x256 as a 2-frame depthpose graph, and DeepReefMap v2's SfMModel (DeepLabV3+ on a ResNeXt-50,
its pose heads) at its 640x384 over its 2-frame buffer (export.convert). "map cost" is ms of network time per second
of video under the balanced preset's rates: 3.75 segmented keyframes a second, flip-averaged (two
calls each; a 1024x1024 patch over a 16:9 frame is one tile at the shipped patch rule) and 7.5 depth
frames a second (windows sharing a frame: 7.5 / (N - 1) calls).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from .common import write_section

MODELS = Path(__file__).resolve().parents[1] / "models"
SEG_PER_S = 3.75 * 2  # balanced: every second depth frame at 7.5 fps, flip-averaged
DEPTH_FPS = 7.5


def torch_and_ort_ms(wrapper, onnx_path: Path, input_name: str | None, x: np.ndarray,
                     repeat: int) -> tuple[float, float]:
    """ms per call of ``wrapper`` (torch eager, no grad) and of its exported graph (onnxruntime) on
    ``x``, fed as ``input_name`` (None: the graph's first input)."""
    import torch

    from export.onnx_export import ort_session, time_ms

    wrapper.eval()
    with torch.no_grad():
        t_ms = time_ms(lambda: wrapper(torch.from_numpy(x)), repeat)
    session = ort_session(onnx_path)
    name = input_name or session.get_inputs()[0].name
    return t_ms, time_ms(lambda: session.run(None, {name: x}), repeat)


def main(argv=None) -> None:
    import torch
    import transformers

    from export.convert import (DeepReefMapSfM, DeepReefMapWrapper, ScDispResNet, ScPoseResNet, ScSfmWrapper,
                                SegformerWrapper, convert_deepreefmap, convert_scsfm, convert_segformer,
                                coralscapes_segformer_config)
    from export.onnx_export import DepthPoseWrapper, SegmentWrapper, load_checkpoint

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        torch.manual_seed(0)
        seg = transformers.SegformerForSemanticSegmentation(coralscapes_segformer_config()).eval()
        x = rng.integers(0, 255, (1, 1024, 1024, 3), dtype=np.uint8)
        convert_segformer(seg, tmp / "segformer.onnx", size=(1024, 1024))
        t_ms, o_ms = torch_and_ort_ms(SegformerWrapper(seg), tmp / "segformer.onnx", "image", x, args.repeat)
        rows.append(("Coralscapes SegFormer (MiT-B2), segment", "1024x1024", t_ms, o_ms, SEG_PER_S * o_ms))

        disp, pose = ScDispResNet(18), ScPoseResNet(18)
        convert_scsfm(None, None, tmp / "scsfm.onnx", window=2, size=(832, 256), disp=disp, pose=pose)
        frames = rng.integers(0, 255, (1, 2, 256, 832, 3), dtype=np.uint8)
        t_ms, o_ms = torch_and_ort_ms(ScSfmWrapper(disp.eval(), pose.eval()), tmp / "scsfm.onnx", "frames", frames,
                                      args.repeat)
        rows.append(("SC-SfMLearner ResNet-18 (disp + pose), depthpose N=2", "2 x 832x256", t_ms, o_ms,
                     DEPTH_FPS / (2 - 1) * o_ms))

        v2 = DeepReefMapSfM()
        convert_deepreefmap(None, tmp / "deepreefmap.onnx", window=2, size=(640, 384), net=v2)
        frames = rng.integers(0, 255, (1, 2, 384, 640, 3), dtype=np.uint8)
        t_ms, o_ms = torch_and_ort_ms(DeepReefMapWrapper(v2.eval()), tmp / "deepreefmap.onnx", "frames", frames,
                                      args.repeat)
        rows.append(("DeepReefMap v2 SfMModel (DeepLabV3+ ResNeXt-50), depthpose N=2", "2 x 640x384", t_ms, o_ms,
                     DEPTH_FPS / (2 - 1) * o_ms))

    for name, kind in (("segment", "segment"), ("depthpose", "depthpose")):
        net, meta, _ = load_checkpoint(kind, MODELS / "torch" / f"{name}.pt")
        W, H = meta["size"]
        if kind == "segment":
            wrapper, feed = SegmentWrapper(net).eval(), rng.integers(0, 255, (1, H, W, 3), dtype=np.uint8)
            per_s, label = SEG_PER_S, f"shipped `{name}` (light U-Net)"
        else:
            N = meta["window"]
            wrapper = DepthPoseWrapper(net).eval()
            feed = rng.integers(0, 255, (1, N, H, W, 3), dtype=np.uint8)
            per_s, label = DEPTH_FPS / (N - 1), f"shipped `{name}` (light, window {N})"
        t_ms, o_ms = torch_and_ort_ms(wrapper, MODELS / f"{name}.onnx", None, feed, args.repeat)
        size = f"{W}x{H}" if kind == "segment" else f"{N} x {W}x{H}"
        rows.append((label, size, t_ms, o_ms, per_s * o_ms))

    lines = ["| network | input | torch eager ms | onnxruntime ms | map cost: network ms per video second (balanced) |",
             "|---|---|---|---|---|"]
    for name, size, t_ms, o_ms, cost in rows:
        lines.append(f"| {name} | {size} | {t_ms:.0f} | {o_ms:.0f} | {cost:.0f}{' (> 1000: slower than real time)' if cost > 1000 else ''} |")
    body = ("Batch 1, 2 threads, median of the repeats; peers randomly initialised at their published architecture "
            "and input size. The two networks of a map run side by side on one thread each, so a map keeps up with "
            "the video only while each network's cost stays well under 1000 ms per video second on its thread "
            "(the 2-thread figures here are a lower bound of that).\n\n" + "\n".join(lines))
    write_section("peer_models", "Published peer architectures against the shipped networks",
                  f"python -m bench.peer_models --repeat {args.repeat}", body)


if __name__ == "__main__":
    main()
