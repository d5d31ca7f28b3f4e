"""MobileNetV2 (width 1.0) as a U-Net encoder, initialised from an ImageNet TFLite flatbuffer.

The ImageNet weights at hand are Google's int8/uint8-quantised TFLite MobileNetV2s (Apache-2.0,
``../shared/data/pretrained``): batch norm already folded into each convolution's weights and bias.
:func:`load_tflite` dequantises them (real = scale x (q - zero_point), per tensor or per output
channel) and copies them, in operator order, into :class:`MobileNetV2Encoder`'s convolutions, which
therefore carry biases and no batch norm of their own. The TFLite graph expects ``x / 127.5 - 1``;
the encoder is fed ImageNet-normalised input (``nets.normalise``, as every reeffield graph is), so
the first convolution absorbs that change of input range exactly.

TensorFlow pads a stride-2 3x3 convolution 0 before / 1 after (SAME), PyTorch 1 / 1: features
shift by half a pixel per stride-2 layer against the TFLite graph, which fine-tuning absorbs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .nets import IMAGENET_MEAN, IMAGENET_STD

# (expansion t, output channels c, repeats n, first stride s): the MobileNetV2 paper's Table 2
INVERTED_RESIDUALS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2),
                      (6, 320, 1, 1))


class InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        mid = cin * expand
        self.expand = nn.Conv2d(cin, mid, 1) if expand != 1 else None
        self.depthwise = nn.Conv2d(mid, mid, 3, stride, 1, groups=mid)
        self.project = nn.Conv2d(mid, cout, 1)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = F.relu6(self.expand(x)) if self.expand is not None else x
        y = self.project(F.relu6(self.depthwise(y)))
        return x + y if self.residual else y


class MobileNetV2Encoder(nn.Module):
    """forward(x -- [B, 3, H, W] ImageNet-normalised) -> features at strides 2, 4, 8, 16, 32 with
    ``channels`` = [16, 24, 32, 96, 320] (the last 1x1 to 1280 and the classifier are not kept)."""

    # index (into self.blocks) of the block whose output is each returned feature map
    TAPS = (0, 2, 5, 12, 16)

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 32, 3, 2, 1)
        blocks, cin = [], 32
        for t, c, n, s in INVERTED_RESIDUALS:
            for i in range(n):
                blocks.append(InvertedResidual(cin, c, s if i == 0 else 1, t))
                cin = c
        self.blocks = nn.ModuleList(blocks)
        self.channels = [16, 24, 32, 96, 320]

    def convolutions(self) -> list[nn.Conv2d]:
        """Every convolution in the order the TFLite graph runs them."""
        out = [self.stem]
        for b in self.blocks:
            out += [m for m in (b.expand, b.depthwise, b.project) if m is not None]
        return out

    def forward(self, x):
        x = F.relu6(self.stem(x))
        feats = []
        for i, b in enumerate(self.blocks):
            x = b(x)
            if i in self.TAPS:
                feats.append(x)
        return feats


def _dequantise(model, g, index: int, buf: bytes) -> np.ndarray:
    """A TFLite tensor's values as float32 (dequantised when it is quantised)."""
    import tflite

    t = g.Tensors(index)
    raw = model.Buffers(t.Buffer()).DataAsNumpy()
    dtype = {tflite.TensorType.UINT8: np.uint8, tflite.TensorType.INT8: np.int8, tflite.TensorType.INT32: np.int32,
             tflite.TensorType.FLOAT32: np.float32}[t.Type()]
    values = np.frombuffer(raw.tobytes(), dtype=dtype).reshape(t.ShapeAsNumpy())
    q = t.Quantization()
    if dtype == np.float32 or q is None or q.ScaleLength() == 0:
        return values.astype(np.float32)
    scale = q.ScaleAsNumpy().astype(np.float64)
    zero = q.ZeroPointAsNumpy().astype(np.float64) if q.ZeroPointLength() else np.zeros_like(scale)
    if scale.size > 1:  # per channel along quantized_dimension
        shape = [1] * values.ndim
        shape[q.QuantizedDimension()] = -1
        scale, zero = scale.reshape(shape), zero.reshape(shape)
    return (scale * (values.astype(np.float64) - zero)).astype(np.float32)


def read_tflite_convolutions(path: str | Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(kind, weight, bias) of every CONV_2D / DEPTHWISE_CONV_2D in operator order, as float32
    in PyTorch's layouts: conv [out, in, kh, kw], depthwise [channels, 1, kh, kw]."""
    import tflite

    buf = Path(path).read_bytes()
    model = tflite.Model.GetRootAsModel(buf, 0)
    g = model.Subgraphs(0)
    out = []
    for i in range(g.OperatorsLength()):
        op = g.Operators(i)
        code = model.OperatorCodes(op.OpcodeIndex())
        builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
        if builtin not in (tflite.BuiltinOperator.CONV_2D, tflite.BuiltinOperator.DEPTHWISE_CONV_2D):
            continue
        w = _dequantise(model, g, op.Inputs(1), buf)
        b = _dequantise(model, g, op.Inputs(2), buf)
        if builtin == tflite.BuiltinOperator.CONV_2D:
            out.append(("conv", np.ascontiguousarray(w.transpose(0, 3, 1, 2)), b))  # OHWI -> OIHW
        else:
            out.append(("depthwise", np.ascontiguousarray(w.transpose(3, 0, 1, 2)), b))  # 1HWC -> C1HW
    return out


def load_tflite(encoder: MobileNetV2Encoder, path: str | Path) -> dict:
    """Copy a TFLite MobileNetV2's (dequantised) convolutions into ``encoder``; the first one is
    rescaled from the graph's ``x / 127.5 - 1`` input to ImageNet-normalised input. Returns what
    was loaded (for the model's provenance). Raises ValueError for a graph of another shape."""
    convs = read_tflite_convolutions(path)
    targets = encoder.convolutions()
    if len(convs) < len(targets):
        raise ValueError(f"{path}: {len(convs)} convolutions, a MobileNetV2 encoder needs {len(targets)}")
    std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    with torch.no_grad():
        for k, (conv, (kind, w, b)) in enumerate(zip(targets, convs)):
            w, b = torch.from_numpy(w), torch.from_numpy(b)
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{path}: convolution {k} is {tuple(w.shape)}, the encoder's "
                                 f"{tuple(conv.weight.shape)}: not a width-1.0 MobileNetV2")
            if k == 0:
                # x/255 = n * std + mean, and the graph wants 2 x/255 - 1 = 2 std n + (2 mean - 1)
                b = b + (w * (2 * mean - 1)).sum((1, 2, 3))
                w = w * 2 * std
            conv.weight.copy_(w)
            conv.bias.copy_(b)
    return {"file": Path(path).name, "convolutions": len(targets), "of": len(convs),
            "note": "ImageNet MobileNetV2 (Google Coral test data, Apache-2.0), dequantised"}


class MobileDecoder(nn.Module):
    """A light U-Net decoder over the MobileNetV2 features: up from stride 32 through 16 and 8 to 4
    with a skip at each, logits at stride 4, upsampled bilinearly to the input. Full-resolution
    stages cost most of a U-Net's CPU time; the runtime resizes the probabilities to the depth map's
    size (a stride of ~1.2 of a 384-pixel input) anyway, and a 5 cm ortho cell is coarser still."""

    def __init__(self, enc_channels: list[int], out: int, widths=(32, 48, 96)):
        super().__init__()
        from .nets import conv_block

        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        cin = enc_channels[-1]
        for k, i in enumerate((3, 2, 1)):  # target strides 16, 8, 4 = feature index i
            w = widths[2 - k]
            self.up.append(conv_block(cin, w, "relu"))
            self.fuse.append(conv_block(w + enc_channels[i], w, "relu"))
            cin = w
        self.head = nn.Conv2d(cin, out, 3, 1, 1)

    def forward(self, feats, upsample: bool = True):
        """Logits at the input size (or, ``upsample=False``, at stride 4)."""
        x = feats[-1]
        for k, i in enumerate((3, 2, 1)):
            x = F.interpolate(self.up[k](x), size=feats[i].shape[2:], mode="nearest")
            x = self.fuse[k](torch.cat([x, feats[i]], 1))
        x = self.head(x)
        return F.interpolate(x, scale_factor=4.0, mode="bilinear", align_corners=False) if upsample else x

    def forward_from(self, encoder, f4, f8, upsample: bool = False):
        """The upper encoder (blocks 6 on) and this decoder on cached stride-4 and stride-8 features
        of the frozen lower encoder: what training on a feature cache runs (logits at stride 4)."""
        x = f8
        feats = [None, f4, f8]
        for i in range(6, len(encoder.blocks)):
            x = encoder.blocks[i](x)
            if i in encoder.TAPS:
                feats.append(x)
        return self.forward(feats, upsample)


def freeze_below(encoder: MobileNetV2Encoder, block: int) -> list[nn.Parameter]:
    """Freeze the stem and blocks[:block] (their ImageNet features are kept as they are: they
    describe real textures better than the synthetic world can teach); returns the frozen ones."""
    frozen = list(encoder.stem.parameters())
    for b in encoder.blocks[:block]:
        frozen += list(b.parameters())
    for p in frozen:
        p.requires_grad_(False)
    return frozen
