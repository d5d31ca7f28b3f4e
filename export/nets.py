"""Networks of DeepReefMap, written by hand (no torchvision): encoders, U-Net decoders, the
depth–pose network over a window of N frames, and the benthic segmentation U-Net.

Shapes follow SC-SfMLearner's habit: ``-- [B, C, H, W]`` in docstrings. Encoder module names match
torchvision's ResNet/ResNeXt (conv1, bn1, layer1..layer4), so a local ImageNet checkpoint in
torchvision format loads with :func:`load_imagenet` — nothing is ever downloaded.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, cout: int, stride: int = 1, groups: int = 1, width: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(y)) + idt, inplace=True)


class Bottleneck(nn.Module):
    """ResNeXt bottleneck (groups x width per group)."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, groups: int = 32, width: int = 4):
        super().__init__()
        mid = int(planes * (width / 64.0)) * groups
        cout = planes * self.expansion
        self.conv1 = nn.Conv2d(cin, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv2 = nn.Conv2d(mid, mid, 3, stride, 1, groups=groups, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv3 = nn.Conv2d(mid, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = F.relu(self.bn2(self.conv2(y)), inplace=True)
        return F.relu(self.bn3(self.conv3(y)) + idt, inplace=True)


# name -> (block, blocks per stage, stem width, stage widths ("planes"))
BACKBONES = {
    "light": (BasicBlock, (1, 1, 1, 1), 16, (24, 40, 64, 96)),
    # twice "light"'s channels: export.widen embeds a trained "light" net in it
    "light2x": (BasicBlock, (1, 1, 1, 1), 32, (48, 80, 128, 192)),
    "resnet18": (BasicBlock, (2, 2, 2, 2), 64, (64, 128, 256, 512)),
    "resnet34": (BasicBlock, (3, 4, 6, 3), 64, (64, 128, 256, 512)),
    "resnext50_32x4d": (Bottleneck, (3, 4, 6, 3), 64, (64, 128, 256, 512)),
}


class Encoder(nn.Module):
    """ResNet-style encoder -> features at strides 2, 4, 8, 16, 32 (``self.channels``)."""

    def __init__(self, name: str = "resnet18", in_channels: int = 3):
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"unknown backbone {name!r}; choose from {sorted(BACKBONES)}")
        block, layers, stem, planes = BACKBONES[name]
        self.name = name
        self.conv1 = nn.Conv2d(in_channels, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = stem
        self.channels = [stem]
        for i, (n, p) in enumerate(zip(layers, planes)):
            blocks = []
            for b in range(n):
                stride = 2 if (b == 0 and i > 0) else 1
                blocks.append(block(cin, p, stride=stride))
                cin = p * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.channels.append(cin)

    def forward(self, x):
        """x -- [B, Cin, H, W] -> list of 5 feature maps."""
        f0 = F.relu(self.bn1(self.conv1(x)), inplace=True)
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


def load_imagenet(encoder: Encoder, path: str | Path) -> list[str]:
    """Load a local torchvision-format ImageNet checkpoint into ``encoder`` (fc ignored). A first
    conv with more input channels (the sequence encoder) gets the RGB filters tiled and scaled, as
    monodepth2 does for its pose encoder. Returns the keys that did not load."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = state.get("state_dict", state)
    w = state.get("conv1.weight")
    cin = encoder.conv1.weight.shape[1]
    if w is not None and w.shape[1] != cin:
        reps = math.ceil(cin / w.shape[1])
        state["conv1.weight"] = torch.cat([w] * reps, 1)[:, :cin] * (w.shape[1] / cin)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    result = encoder.load_state_dict(state, strict=False)
    return list(result.missing_keys)


class ClampBelow(nn.Module):
    """max(x, -1): ELU's two limits joined (exact for x >= 0, -1 far below zero), piecewise linear so
    that onnxruntime fuses it (a Clip) into the convolution before it, as it does ReLU."""

    def forward(self, x):
        return torch.clamp(x, min=-1.0)


ACTIVATIONS = ("elu", "relu", "clamp")


def conv_block(cin: int, cout: int, act: str = "elu") -> nn.Sequential:
    # ELU as monodepth2's decoder; ReLU and clamp fuse into the convolution in onnxruntime (cheaper on a
    # CPU: an ELU runs outside its blocked layout, between two reorders)
    if act not in ACTIVATIONS:
        raise ValueError(f"unknown activation {act!r}: one of {', '.join(ACTIVATIONS)}")
    nonlin = {"elu": lambda: nn.ELU(inplace=True), "relu": lambda: nn.ReLU(inplace=True), "clamp": ClampBelow}[act]()
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nonlin)


class UNetDecoder(nn.Module):
    """U-Net decoder over 5 encoder scales -> a map at full resolution with ``out`` channels."""

    def __init__(self, enc_channels: list[int], out: int, widths=(16, 32, 64, 128, 256), act: str = "elu"):
        super().__init__()
        widths = list(widths)
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        cin = enc_channels[-1]
        for i in range(4, -1, -1):
            self.up.append(conv_block(cin, widths[i], act))
            skip = enc_channels[i - 1] if i > 0 else 0
            self.fuse.append(conv_block(widths[i] + skip, widths[i], act))
            cin = widths[i]
        self.head = nn.Conv2d(widths[0], out, 3, 1, 1)

    def forward(self, feats):
        x = feats[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.up[k](x), scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], 1)
            x = self.fuse[k](x)
        return self.head(x)


def axis_angle_to_matrix(vec: torch.Tensor) -> torch.Tensor:
    """[..., 6] (axis-angle rx ry rz, translation tx ty tz) -> [..., 4, 4] rigid transform.
    Rodrigues in closed form, ONNX-exportable (no torch.linalg)."""
    r = vec[..., :3]
    t = vec[..., 3:]
    theta = torch.sqrt((r * r).sum(-1, keepdim=True) + 1e-12)
    k = r / theta
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*k.shape[:-1], 3, 3)
    s = torch.sin(theta)[..., None]
    c = torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=vec.dtype, device=vec.device).expand(*k.shape[:-1], 3, 3)
    R = eye + s * Kx + (1 - c) * (Kx @ Kx)
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=vec.dtype, device=vec.device).expand(*k.shape[:-1], 1, 4)
    return torch.cat([top, bottom], -2)


class DepthPoseNet(nn.Module):
    """DeepReefMap's depth–pose network over a window of N frames.

    A per-frame encoder sees each frame; a sequence encoder sees the N frames stacked on the channel
    axis. Depth of frame i decodes its own features concatenated with the sequence features; the
    pose of pair (i, i+1) decodes both frames' deepest features with the sequence features.

    forward(x -- [B, N, 3, H, W] normalised) ->
        depth [B, N, H, W] (positive), uncertainty [B, N, H, W] (>0, higher = less trusted),
        pose [B, N-1, 4, 4] with pose[:, i] = T_cam_i <- cam_{i+1}.
    """

    def __init__(self, window: int = 3, backbone: str = "light", seq_backbone: str | None = None,
                 min_depth: float = 0.1, max_depth: float = 40.0, dec_widths=(16, 24, 40, 64, 96), act: str = "elu"):
        super().__init__()
        if window < 2:
            raise ValueError("a window needs at least 2 frames")
        self.window = window
        self.min_disp = 1.0 / max_depth
        self.max_disp = 1.0 / min_depth
        self.frame_encoder = Encoder(backbone, 3)
        self.seq_encoder = Encoder(seq_backbone or backbone, 3 * window)
        ch = [a + b for a, b in zip(self.frame_encoder.channels, self.seq_encoder.channels)]
        # act: the depth decoder's nonlinearity ("elu" as monodepth2; "relu" and "clamp" stay in
        # onnxruntime's blocked layout, see conv_block)
        self.depth_decoder = UNetDecoder(ch, 2, dec_widths, act)
        # start near 3 m (a diver's distance to the reef), not at the middle of the disparity range
        with torch.no_grad():
            p0 = (1.0 / 3.0 - self.min_disp) / (self.max_disp - self.min_disp)
            self.depth_decoder.head.bias[0] = math.log(p0 / (1 - p0))
        c4 = self.frame_encoder.channels[-1]
        s4 = self.seq_encoder.channels[-1]
        self.pose_decoder = nn.Sequential(
            nn.Conv2d(2 * c4 + s4, 128, 1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 128, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 6, 1))

    def forward(self, x):
        B, N, C, H, W = x.shape
        frame_feats = self.frame_encoder(x.reshape(B * N, C, H, W))
        seq_feats = self.seq_encoder(x.reshape(B, N * C, H, W))
        # each frame's features next to the (shared) sequence features
        joint = []
        for f, s in zip(frame_feats, seq_feats):
            s_rep = s[:, None].expand(B, N, *s.shape[1:]).reshape(B * N, *s.shape[1:])
            joint.append(torch.cat([f, s_rep], 1))
        out = self.depth_decoder(joint)
        disp = self.min_disp + (self.max_disp - self.min_disp) * torch.sigmoid(out[:, 0])
        depth = (1.0 / disp).reshape(B, N, H, W)
        uncertainty = (F.softplus(out[:, 1]) + 1e-3).reshape(B, N, H, W)
        f4 = frame_feats[-1].reshape(B, N, *frame_feats[-1].shape[1:])
        s4 = seq_feats[-1]
        pairs = []
        for i in range(N - 1):
            p = self.pose_decoder(torch.cat([f4[:, i], f4[:, i + 1], s4], 1)).mean((2, 3))
            pairs.append(p)
        vec = 0.01 * torch.stack(pairs, 1)  # small initial motions (SfMLearner's scaling)
        return depth, uncertainty, axis_angle_to_matrix(vec)


class ImageStatsNorm(nn.Module):
    """A BatchNorm2d's affine part applied with the statistics of each image itself (mean and
    variance over H, W per channel and per sample, as instance normalisation): prediction-time
    normalisation that needs no pass over the dive, gives each image the same answer whatever else
    is in its batch, and takes out a frame's colour cast and contrast layer by layer."""

    def __init__(self, bn: nn.BatchNorm2d):
        super().__init__()
        self.weight, self.bias, self.eps = bn.weight, bn.bias, bn.eps

    def forward(self, x):
        mean = x.mean(dim=(2, 3), keepdim=True)
        var = (x - mean).pow(2).mean(dim=(2, 3), keepdim=True)
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight[None, :, None, None] + self.bias[None, :, None, None]


def swap_batchnorm(net: nn.Module, make) -> int:
    """Replace every BatchNorm2d ``bn`` of ``net`` by ``make(bn)`` in place. Returns how many."""
    n = 0
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.BatchNorm2d):
                setattr(parent, name, make(child))
                n += 1
    return n


def per_image_statistics(net: nn.Module) -> int:
    """Swap every BatchNorm2d of ``net`` for an ImageStatsNorm with the same weight and bias (their
    state-dict names stay; the running statistics go). Returns how many were swapped."""
    return swap_batchnorm(net, ImageStatsNorm)


class SegNet(nn.Module):
    """Benthic segmentation U-Net. forward(x -- [B, 3, H, W] normalised) -> logits [B, C, H, W].
    ``norm="image"`` normalises with each image's own statistics instead of BatchNorm's running ones
    (ImageStatsNorm)."""

    def __init__(self, n_classes: int, backbone: str = "light", dec_widths=(16, 32, 48, 64, 128), act: str = "relu",
                 norm: str = "batch"):
        super().__init__()
        if norm not in ("batch", "image"):
            raise ValueError(f"norm must be 'batch' or 'image', not {norm!r}")
        if backbone == "mobilenetv2":  # ImageNet-initialisable from a TFLite file (export.mobilenet)
            from .mobilenet import MobileDecoder, MobileNetV2Encoder

            self.encoder = MobileNetV2Encoder()
            self.decoder = MobileDecoder(self.encoder.channels, n_classes)
            return
        self.encoder = Encoder(backbone, 3)
        self.decoder = UNetDecoder(self.encoder.channels, n_classes, dec_widths, act)
        if norm == "image":
            per_image_statistics(self)

    def forward(self, x):
        return self.decoder(self.encoder(x))


def normalise(x_uint8_nhwc: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> ImageNet-normalised float [..., 3, H, W] (what the ONNX wrappers do)."""
    x = x_uint8_nhwc.float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype).reshape(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype).reshape(3, 1, 1)
    # explicit permutations: negative dims in movedim export as an invalid ONNX Transpose
    x = x.permute(0, 3, 1, 2) if x.dim() == 4 else x.permute(0, 1, 4, 2, 3)
    return (x - mean) / std
