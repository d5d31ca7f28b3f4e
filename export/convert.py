"""Converters for public checkpoints to reeffield's ONNX contract (no downloads: bring the file).

    # Coralscapes SegFormer (transformers SegformerForSemanticSegmentation, 40 outputs)
    python -m export.convert segformer path/to/checkpoint_dir --out models/coralscapes-segformer.onnx
    # SC-SfMLearner DispResNet + PoseResNet checkpoints
    python -m export.convert scsfm dispnet_checkpoint.pth.tar exp_pose_checkpoint.pth.tar --out models/scsfm.onnx

The SC-SfMLearner networks are re-declared here with the same module layout as their release, so
their ``state_dict`` loads as is; their pose net maps target-frame points into the source frame
(``pose_net(img_k, img_k+1)`` = T_cam_k+1 <- cam_k, euler angles, translation first), which the
wrapper inverts into the contract's T_cam_k <- cam_k+1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from reeffield import classes as C

from .nets import Bottleneck, Encoder
from .onnx_export import export_graph, parity, set_metadata, SCHEMA


# --- SC-SfMLearner -------------------------------------------------------------------------------

class _ResNetBottleneck(Bottleneck):
    """ResNet-50's bottleneck (1 group of width 64), for SC-SfMLearner's 50-layer option."""

    def __init__(self, cin, planes, stride=1, groups=1, width=64):
        super().__init__(cin, planes, stride, groups=1, width=64)


class _ResnetEncoder(nn.Module):
    """SC-SfMLearner's ResnetEncoder: ``self.encoder`` is a torchvision-named ResNet."""

    def __init__(self, num_layers: int = 18, num_input_images: int = 1):
        super().__init__()
        import export.nets as nets

        name = {18: "resnet18", 34: "resnet34", 50: "_sc_resnet50"}[num_layers]
        if name == "_sc_resnet50" and name not in nets.BACKBONES:
            nets.BACKBONES[name] = (_ResNetBottleneck, (3, 4, 6, 3), 64, (64, 128, 256, 512))
        self.encoder = Encoder(name, 3 * num_input_images)
        self.encoder.relu = nn.ReLU(inplace=True)
        self.num_ch_enc = np.array(self.encoder.channels)

    def forward(self, x):
        return self.encoder(x)


class _Conv3x3(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(int(cin), int(cout), 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class _ConvBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = _Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class _DepthDecoder(nn.Module):
    """monodepth2 / SC-SfMLearner depth decoder; disparity = 10 sigmoid + 0.01 at scale 0."""

    def __init__(self, num_ch_enc):
        super().__init__()
        dec = [16, 32, 64, 128, 256]
        mods = []
        for i in range(4, -1, -1):
            mods.append(_ConvBlock(num_ch_enc[-1] if i == 4 else dec[i + 1], dec[i]))
            mods.append(_ConvBlock(dec[i] + (num_ch_enc[i - 1] if i > 0 else 0), dec[i]))
        mods += [_Conv3x3(dec[s], 1) for s in range(4)]
        self.decoder = nn.ModuleList(mods)

    def forward(self, feats):
        x = feats[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.decoder[2 * k](x), scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], 1)
            x = self.decoder[2 * k + 1](x)
        return 10.0 * torch.sigmoid(self.decoder[10](x)) + 0.01  # dispconv at scale 0


class ScDispResNet(nn.Module):
    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = _ResnetEncoder(num_layers, 1)
        self.decoder = _DepthDecoder(self.encoder.num_ch_enc)

    def forward(self, x):
        return self.decoder(self.encoder(x))


class _PoseDecoder(nn.Module):
    def __init__(self, num_ch_enc):
        super().__init__()
        self.net = nn.ModuleList([nn.Conv2d(int(num_ch_enc[-1]), 256, 1), nn.Conv2d(256, 256, 3, 1, 1),
                                  nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 6, 1)])

    def forward(self, feats):
        out = F.relu(self.net[0](feats[-1]))
        out = F.relu(self.net[1](out))
        out = F.relu(self.net[2](out))
        return 0.01 * self.net[3](out).mean(3).mean(2)


class ScPoseResNet(nn.Module):
    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = _ResnetEncoder(num_layers, 2)
        self.decoder = _PoseDecoder(self.encoder.num_ch_enc)

    def forward(self, a, b):
        return self.decoder(self.encoder(torch.cat([a, b], 1)))


def euler_pose_to_matrix(vec: torch.Tensor) -> torch.Tensor:
    """SC-SfMLearner's pose_vec2mat (euler): [B, 6] (tx ty tz rx ry rz) -> [B, 4, 4], R = Rx Ry Rz."""
    t = vec[:, :3]
    x, y, z = vec[:, 3], vec[:, 4], vec[:, 5]
    o, n = torch.ones_like(x), torch.zeros_like(x)
    cz, sz, cy, sy, cx, sx = torch.cos(z), torch.sin(z), torch.cos(y), torch.sin(y), torch.cos(x), torch.sin(x)
    Rz = torch.stack([cz, -sz, n, sz, cz, n, n, n, o], 1).reshape(-1, 3, 3)
    Ry = torch.stack([cy, n, sy, n, o, n, -sy, n, cy], 1).reshape(-1, 3, 3)
    Rx = torch.stack([o, n, n, n, cx, -sx, n, sx, cx], 1).reshape(-1, 3, 3)
    R = Rx @ Ry @ Rz
    top = torch.cat([R, t[:, :, None]], 2)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=vec.dtype).expand(vec.shape[0], 1, 4)
    return torch.cat([top, bottom], 1)


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    R = T[:, :3, :3]
    t = T[:, :3, 3:]
    Ri = R.transpose(1, 2)
    top = torch.cat([Ri, -Ri @ t], 2)
    return torch.cat([top, T[:, 3:4, :]], 1)


class ScSfmWrapper(nn.Module):
    """frames uint8 [B, N, H, W, 3] -> depth [B, N, H, W], pose [B, N-1, 4, 4] (contract)."""

    def __init__(self, disp: ScDispResNet, pose: ScPoseResNet, mean: float = 0.45, std: float = 0.225):
        super().__init__()
        self.disp, self.pose = disp, pose
        self.mean, self.std = mean, std

    def forward(self, frames):
        B, N, H, W, _ = frames.shape
        x = ((frames.float() / 255.0 - self.mean) / self.std).permute(0, 1, 4, 2, 3)
        depth = (1.0 / self.disp(x.reshape(B * N, 3, H, W))).reshape(B, N, H, W)
        poses = []
        for k in range(N - 1):
            T_next_this = euler_pose_to_matrix(self.pose(x[:, k], x[:, k + 1]))
            poses.append(invert_rigid(T_next_this))
        return depth, torch.stack(poses, 1)


def load_checkpoint_safely(path: Path) -> dict:
    """A third-party checkpoint's tensors, never its pickled objects: safetensors, or torch.load with
    ``weights_only=True`` (a hostile .pth cannot run code). One SystemExit line when it holds more
    than tensors and plain containers."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle.UnpicklingError and friends: what weights_only refuses
        raise SystemExit(f"{path}: not a plain weights checkpoint ({str(e).splitlines()[0][:120]}); "
                         "reeffield never unpickles arbitrary objects: save its state_dict, or convert to "
                         "safetensors") from None


def _load_state(path: Path) -> dict:
    state = load_checkpoint_safely(path)
    state = state.get("state_dict", state)
    # the release wraps whole torchvision ResNets: their classifier is never used
    return {k: v for k, v in state.items() if ".fc." not in k}


def convert_scsfm(disp_ckpt: Path | None, pose_ckpt: Path | None, out: Path, window: int = 2, size=(832, 256),
                  num_layers: int = 18, K=None, disp: ScDispResNet | None = None, pose: ScPoseResNet | None = None,
                  trained_on: str = "KITTI (SC-SfMLearner release)") -> float:
    """Export SC-SfMLearner nets (from checkpoints, or given modules) as a depthpose model; returns
    the ORT-vs-torch parity error."""
    disp = disp or ScDispResNet(num_layers)
    pose = pose or ScPoseResNet(num_layers)
    if disp_ckpt:
        disp.load_state_dict(_load_state(disp_ckpt))
    if pose_ckpt:
        pose.load_state_dict(_load_state(pose_ckpt))
    wrapper = ScSfmWrapper(disp.eval(), pose.eval()).eval()
    W, H = size
    x = np.random.default_rng(0).integers(0, 255, (1, window, H, W, 3), dtype=np.uint8)
    export_graph(wrapper, torch.from_numpy(x), out, "frames", ["depth", "pose"],
                 {"frames": {0: "batch"}, "depth": {0: "batch"}, "pose": {0: "batch"}})
    K = K if K is not None else np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]])
    set_metadata(out, {"reeffield.kind": "depthpose", "reeffield.schema": SCHEMA, "reeffield.input_size": [W, H],
                       "reeffield.license": "GPL-3.0 (SC-SfMLearner)", "reeffield.trained_on": trained_on,
                       "reeffield.window": window,
                       "reeffield.intrinsics": {"fx": float(K[0][0]), "fy": float(K[1][1]), "cx": float(K[0][2]),
                                                "cy": float(K[1][2])},
                       "reeffield.depth_units": "relative"})
    return parity(wrapper, out, [x], "frames")


# --- SegFormer (Coralscapes) -------------------------------------------------------------------------

class SegformerWrapper(nn.Module):
    """image uint8 [B, H, W, 3] -> probs [B, C, H, W]: ImageNet normalisation, logits at 1/4
    resolution upsampled bilinearly, softmax."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, image):
        from .nets import normalise

        x = normalise(image)
        logits = self.model(pixel_values=x).logits
        logits = F.interpolate(logits, size=image.shape[1:3], mode="bilinear", align_corners=False)
        from .onnx_export import channel_softmax

        return channel_softmax(logits)


# The published Coralscapes SegFormer (EPFL-ECEO/segformer-b2-finetuned-coralscapes-1024-1024, its model
# card): a MiT-B2 encoder, the all-MLP decoder of width 768, 40 outputs (Coralscapes ids 0-39, 0 =
# unlabeled), trained and run on 1024x1024 crops with ImageNet normalisation.
CORALSCAPES_SEGFORMER = {"checkpoint": "EPFL-ECEO/segformer-b2-finetuned-coralscapes-1024-1024", "encoder": "MiT-B2",
                         "num_labels": 40, "input_size": (1024, 1024)}


def coralscapes_segformer_config():
    """transformers' SegformerConfig of exactly that architecture (MiT-B2 + 768-wide decoder)."""
    from transformers import SegformerConfig

    table = coralscapes_table()
    return SegformerConfig(num_channels=3, num_encoder_blocks=4, depths=[3, 4, 6, 3], sr_ratios=[8, 4, 2, 1],
                           hidden_sizes=[64, 128, 320, 512], patch_sizes=[7, 3, 3, 3], strides=[4, 2, 2, 2],
                           num_attention_heads=[1, 2, 5, 8], mlp_ratios=[4, 4, 4, 4], decoder_hidden_size=768,
                           num_labels=CORALSCAPES_SEGFORMER["num_labels"],
                           id2label={e["id"]: e["name"] for e in table}, label2id={e["name"]: e["id"] for e in table})


def coralscapes_table() -> list[dict]:
    """Channel i = Coralscapes id i (0 = unlabeled), 40 outputs."""
    return C.CORALSCAPES.to_metadata()


def convert_segformer(model, out: Path, size=(1024, 1024), patch=(1024, 1024), overlap: float = 0.25,
                      trained_on: str = "Coralscapes (EPFL-ECEO SegFormer)") -> float:
    n_out = model.config.num_labels
    table = coralscapes_table()
    if n_out != len(table):
        raise ValueError(f"the SegFormer has {n_out} outputs; the Coralscapes table has {len(table)}")
    wrapper = SegformerWrapper(model.eval()).eval()
    W, H = size
    x = np.random.default_rng(0).integers(0, 255, (1, H, W, 3), dtype=np.uint8)
    export_graph(wrapper, torch.from_numpy(x), out, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
    set_metadata(out, {"reeffield.kind": "segment", "reeffield.schema": SCHEMA, "reeffield.input_size": [W, H],
                       "reeffield.license": "see the checkpoint's model card", "reeffield.trained_on": trained_on,
                       "reeffield.classes": table, "reeffield.patch": list(patch), "reeffield.overlap": overlap})
    return parity(wrapper, out, [x], "image")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("segformer")
    a.add_argument("checkpoint", type=Path, help="a local transformers checkpoint folder")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--size", default="1024x1024")
    b = sub.add_parser("scsfm")
    b.add_argument("disp", type=Path)
    b.add_argument("pose", type=Path)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--layers", type=int, default=18)
    b.add_argument("--window", type=int, default=2)
    b.add_argument("--size", default="832x256")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    if args.what == "segformer":
        from transformers import SegformerForSemanticSegmentation

        model = SegformerForSemanticSegmentation.from_pretrained(str(args.checkpoint), local_files_only=True)
        err = convert_segformer(model, args.out, (w, h))
    else:
        err = convert_scsfm(args.disp, args.pose, args.out, args.window, (w, h), args.layers)
    print(f"wrote {args.out}; parity onnxruntime vs torch: max relative error {err:.2e}")


if __name__ == "__main__":
    main()
