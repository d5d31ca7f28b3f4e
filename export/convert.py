"""Converters for public checkpoints to reeffield's ONNX contract (no downloads: bring the file).

    # Coralscapes SegFormer (transformers SegformerForSemanticSegmentation, 40 outputs)
    python -m export.convert segformer path/to/checkpoint_dir --out models/coralscapes-segformer.onnx
    # SC-SfMLearner DispResNet + PoseResNet checkpoints
    python -m export.convert scsfm dispnet_checkpoint.pth.tar exp_pose_checkpoint.pth.tar --out models/scsfm.onnx
    # DeepReefMap v2's depth-pose network (mee-deepreefmap's sfm_net.pth)
    python -m export.convert deepreefmap sfm_net.pth --out models/deepreefmap-v2.onnx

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


# --- DeepReefMap v2 (mee-deepreefmap's SfMModel) -------------------------------------------------
#
# Its ``SfMModel``: segmentation_models_pytorch's DeepLabV3Plus on a ResNeXt-50 32x4d (output stride
# 16: layer4 undilated strides, dilation 2) as ``depth_net``, and three heads on the encoder's last
# features: ``squeeze_unsqueeze`` mixes each frame's features with the window's first frame's,
# ``pose_reduction`` narrows them, ``pose_decoder`` turns every ordered pair of frames into 6 numbers.
# Re-declared here module for module, so its state_dict loads by its own keys.

class _SeparableConv2d(nn.Sequential):
    """smp's SeparableConv2d: a depthwise conv (no bias) then a 1x1 pointwise one."""

    def __init__(self, cin, cout, kernel_size, padding=0, dilation=1, bias=True):
        super().__init__(nn.Conv2d(cin, cin, kernel_size, padding=padding, dilation=dilation, groups=cin, bias=False),
                         nn.Conv2d(cin, cout, 1, bias=bias))


def _bn_relu(conv: nn.Module, c: int) -> nn.Sequential:
    return nn.Sequential(conv, nn.BatchNorm2d(c), nn.ReLU())


class _AsppPooling(nn.Sequential):
    def __init__(self, cin, cout):
        super().__init__(nn.AdaptiveAvgPool2d(1), nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    def forward(self, x):
        size = x.shape[-2:]
        for m in self:
            x = m(x)
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class _Aspp(nn.Module):
    """smp's ASPP with separable atrous branches (DeepLabV3Plus's default) at rates 12, 24, 36."""

    def __init__(self, cin, cout, rates=(12, 24, 36)):
        super().__init__()
        self.convs = nn.ModuleList(
            [_bn_relu(nn.Conv2d(cin, cout, 1, bias=False), cout)]
            + [_bn_relu(_SeparableConv2d(cin, cout, 3, padding=r, dilation=r, bias=False), cout) for r in rates]
            + [_AsppPooling(cin, cout)])
        self.project = nn.Sequential(nn.Conv2d(5 * cout, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(),
                                     nn.Dropout(0.5))

    def forward(self, x):
        return self.project(torch.cat([c(x) for c in self.convs], 1))


class _DeepLabV3PlusDecoder(nn.Module):
    def __init__(self, encoder_channels, out=256):
        super().__init__()
        self.aspp = nn.Sequential(_Aspp(encoder_channels[-1], out),
                                  _SeparableConv2d(out, out, 3, padding=1, bias=False), nn.BatchNorm2d(out), nn.ReLU())
        self.up = nn.UpsamplingBilinear2d(scale_factor=4)
        self.block1 = _bn_relu(nn.Conv2d(encoder_channels[2], 48, 1, bias=False), 48)
        self.block2 = _bn_relu(_SeparableConv2d(48 + out, out, 3, padding=1, bias=False), out)

    def forward(self, features):
        """features: smp's encoder list [input, stride 2, 4, 8, 16, 16 (dilated)]."""
        high = self.block1(features[2])
        return self.block2(torch.cat([self.up(self.aspp(features[-1])), high], 1))


class _DeepLabV3Plus(nn.Module):
    """smp.DeepLabV3Plus(encoder_name="resnext50_32x4d", classes=1, activation=None)."""

    def __init__(self):
        super().__init__()
        self.encoder = Encoder("resnext50_32x4d", 3)
        for m in self.encoder.layer4.modules():  # smp's make_dilated(16): every conv of layer4
            if isinstance(m, nn.Conv2d):
                m.stride, m.dilation = (1, 1), (2, 2)
                m.padding = ((m.kernel_size[0] // 2) * 2, (m.kernel_size[1] // 2) * 2)
        self.decoder = _DeepLabV3PlusDecoder([3] + self.encoder.channels)
        self.segmentation_head = nn.Sequential(nn.Conv2d(256, 1, 1), nn.UpsamplingBilinear2d(scale_factor=4),
                                               nn.Identity())

    def features(self, x):
        return [x] + self.encoder(x)


class DeepReefMapSfM(nn.Module):
    """DeepReefMap v2's SfMModel (``reduction``: pose_reduction's width, 512 in the release)."""

    def __init__(self, reduction: int = 512):
        super().__init__()
        self.depth_net = _DeepLabV3Plus()
        r = reduction
        self.pose_reduction = nn.Sequential(nn.Conv2d(2048, r, 1), nn.ReLU(), nn.BatchNorm2d(r))
        self.squeeze_unsqueeze = nn.Sequential(
            nn.Conv2d(4096, 512, 1), nn.ReLU(), nn.BatchNorm2d(512), nn.Conv2d(512, 512, 1), nn.ReLU(),
            nn.BatchNorm2d(512), nn.Conv2d(512, 2048, 1), nn.ReLU(), nn.BatchNorm2d(2048))
        self.pose_decoder = nn.Sequential(
            nn.Conv2d(2 * r, 256, 1), nn.ReLU(), nn.BatchNorm2d(256), nn.Conv2d(256, 256, 3), nn.ReLU(),
            nn.BatchNorm2d(256), nn.Conv2d(256, 256, 3), nn.ReLU(), nn.BatchNorm2d(256),
            nn.Conv2d(256, 6, 3, bias=False))

    def forward(self, x):
        """x [N, 3, H, W] normalised frames of one window -> depth [N, H, W], pose vectors [N, N, 6]
        (its get_depths_and_poses with batch 1; frame 0 is the reference)."""
        feats = self.depth_net.features(x)
        last = feats[-1]
        ref = last[:1].expand_as(last)
        feats = feats[:-1] + [last + self.squeeze_unsqueeze(torch.cat([last, ref], 1))]
        raw = self.depth_net.segmentation_head(self.depth_net.decoder(feats))[:, 0]
        depth = 1.0 / (25.0 * torch.sigmoid(raw) + 0.1)
        red = self.pose_reduction(feats[-1])
        N, C, h, w = red.shape
        a = red[:, None].expand(N, N, C, h, w)  # [i, j] = frame i
        pairs = torch.cat([a, a.transpose(0, 1)], 2).reshape(N * N, 2 * C, h, w)  # [i, j] = (frame i, frame j)
        return depth, self.pose_decoder(pairs).mean(dim=(2, 3)).reshape(N, N, 6) * 0.01


class DeepReefMapWrapper(nn.Module):
    """frames uint8 [1, N, H, W, 3] -> depth [1, N, H, W], pose [1, N-1, 4, 4] (contract). The pose
    between frames k and k+1 is DeepReefMap's own: (P[k+1, k] - P[k, k+1]) / 2 as translation and
    Euler angles, which its reconstruction chains as T_world_cam[k+1] = T_world_cam[k] @ T — the
    contract's T_cam_k <- cam_k+1 already."""

    def __init__(self, net: DeepReefMapSfM, mean: float = 0.45, std: float = 0.225):
        super().__init__()
        self.net, self.mean, self.std = net, mean, std

    def forward(self, frames):
        _, N, H, W, _ = frames.shape
        x = ((frames[0].float() / 255.0 - self.mean) / self.std).permute(0, 3, 1, 2)
        depth, P = self.net(x)
        k = torch.arange(N - 1)
        vec = (P[k + 1, k] - P[k, k + 1]) / 2
        return depth[None], euler_pose_to_matrix(vec)[None]


def deepreefmap_reduction(state: dict) -> int:
    """The release's head widths differ between versions: pose_reduction's from its weights."""
    if "squeeze_unsqueeze.0.weight" not in state:
        raise SystemExit("this checkpoint has no squeeze_unsqueeze head: an earlier DeepReefMap SfMModel, whose "
                         "forward differs; convert the release with src/sfm/model.py's current SfMModel")
    return int(state["pose_reduction.0.weight"].shape[0])


def convert_deepreefmap(ckpt: Path | None, out: Path, window: int = 2, size=(640, 384),
                        net: DeepReefMapSfM | None = None,
                        trained_on: str = "real reef video (DeepReefMap v2 release, sfm_net.pth)") -> float:
    """Export DeepReefMap v2's SfMModel (from its checkpoint, or a given module) as a depthpose model;
    returns the ORT-vs-torch parity error. Its inference sets every BatchNorm's eps to 1e-4 after
    loading (reconstruct.py), and so does this."""
    if ckpt:
        state = _load_state(ckpt)
        net = DeepReefMapSfM(deepreefmap_reduction(state))
        net.load_state_dict(state)
    net = net or DeepReefMapSfM()
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eps = 1e-4
    wrapper = DeepReefMapWrapper(net.eval()).eval()
    W, H = size
    x = np.random.default_rng(0).integers(0, 255, (1, window, H, W, 3), dtype=np.uint8)
    export_graph(wrapper, torch.from_numpy(x), out, "frames", ["depth", "pose"], {})
    # the release's pinhole intrinsics at 640x384 (example_inputs/intrinsics.json), scaled to size
    sx, sy = W / 640, H / 384
    set_metadata(out, {"reeffield.kind": "depthpose", "reeffield.schema": SCHEMA, "reeffield.input_size": [W, H],
                       "reeffield.license": "Apache-2.0 (DeepReefMap)", "reeffield.trained_on": trained_on,
                       "reeffield.window": window,
                       "reeffield.intrinsics": {"fx": 317.0 * sx, "fy": 327.0 * sy, "cx": 304.0 * sx, "cy": 176.0 * sy},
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
    c = sub.add_parser("deepreefmap")
    c.add_argument("checkpoint", type=Path, help="the release's sfm_net.pth")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--window", type=int, default=2)
    c.add_argument("--size", default="640x384")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    if args.what == "segformer":
        from transformers import SegformerForSemanticSegmentation

        model = SegformerForSemanticSegmentation.from_pretrained(str(args.checkpoint), local_files_only=True)
        err = convert_segformer(model, args.out, (w, h))
    elif args.what == "deepreefmap":
        err = convert_deepreefmap(args.checkpoint, args.out, args.window, (w, h))
    else:
        err = convert_scsfm(args.disp, args.pose, args.out, args.window, (w, h), args.layers)
    print(f"wrote {args.out}; parity onnxruntime vs torch: max relative error {err:.2e}")


if __name__ == "__main__":
    main()
