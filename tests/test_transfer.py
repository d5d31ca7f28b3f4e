"""The pieces behind a segmentation net that transfers to real video, and the paths that bring a
published model in: the TFLite ImageNet encoder, Fourier style transfer, the exact Coralscapes
SegFormer architecture, safe checkpoint loading, ``reeffield models add``."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

torch = pytest.importorskip("torch")

from reeffield.cli import app  # noqa: E402
from reeffield.models import resolve  # noqa: E402

runner = CliRunner()
torch.set_num_threads(2)
PRETRAINED = Path(__file__).resolve().parents[2] / "shared/data/pretrained"


@pytest.mark.skipif(not (PRETRAINED / "mobilenet_v2_1.0_224_quant.tflite").exists(), reason="no pretrained weights")
@pytest.mark.parametrize("name", ["mobilenet_v2_1.0_224_quant.tflite", "tf2_mobilenet_v2_1.0_224_ptq.tflite"])
def test_the_tflite_mobilenet_loads_and_its_first_conv_absorbs_the_input_range(name):
    import torch.nn.functional as F

    from export.mobilenet import MobileNetV2Encoder, load_tflite, read_tflite_convolutions
    from export.nets import normalise

    enc = MobileNetV2Encoder()
    info = load_tflite(enc, PRETRAINED / name)
    assert info["convolutions"] == 51 and info["of"] == 53  # stem + 17 blocks; the 1280-wide conv and logits are left
    # the stem on ImageNet-normalised input equals the TFLite stem on x / 127.5 - 1 (same padding)
    kind, w, b = read_tflite_convolutions(PRETRAINED / name)[0]
    img = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (1, 32, 32, 3), dtype=np.uint8))
    ours = enc.stem(normalise(img))
    theirs = F.conv2d(img.permute(0, 3, 1, 2).float() / 127.5 - 1, torch.from_numpy(w), torch.from_numpy(b), 2, 1)
    assert torch.allclose(ours[..., 1:-1, 1:-1], theirs[..., 1:-1, 1:-1], atol=1e-3)  # padding differs at the rim
    feats = enc(normalise(img))
    assert [f.shape[1] for f in feats] == enc.channels and feats[-1].shape[-1] == 1  # stride 32


def test_the_mobilenet_segnet_exports_to_the_contract(tmp_path):
    from export.nets import SegNet
    from export.onnx_export import SegmentWrapper, export_graph, parity, segment_metadata, set_metadata

    torch.manual_seed(0)
    net = SegNet(3, "mobilenetv2").eval()
    x = np.random.default_rng(1).integers(0, 255, (1, 64, 96, 3), dtype=np.uint8)
    out = tmp_path / "seg.onnx"
    wrapper = SegmentWrapper(net).eval()
    export_graph(wrapper, torch.from_numpy(x), out, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
    meta = {"class_ids": [5, 9, 13], "size": [96, 64]}
    set_metadata(out, segment_metadata(meta, "test", (96, 64), 0.1))
    assert parity(wrapper, out, [x], "image") < 1e-3
    assert resolve(str(out), "segment").metadata["reeffield.domain"] == "synthetic"


def test_fourier_style_takes_the_low_frequencies_of_the_real_frame():
    from export.train_transfer import fda

    rng = np.random.default_rng(0)
    src = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    blue = np.clip(np.array([60, 120, 200]) + rng.normal(0, 10, src.shape), 0, 255).astype(np.uint8)
    out = fda(src, blue, 0.05)
    # the mean colour (the zero frequency) is the style's; the fine texture is the source's
    assert np.allclose(out.reshape(-1, 3).mean(0), [60, 120, 200], atol=12)
    hp = lambda im: im.astype(float) - __import__("cv2").GaussianBlur(im.astype(float), (0, 0), 2)  # noqa: E731
    assert np.corrcoef(hp(out[..., 2]).ravel(), hp(src[..., 2]).ravel())[0, 1] > 0.8


def test_real_looking_sand_changes_only_the_sand_and_makes_it_the_brightest_smoothest_surface():
    from export.train_transfer import real_sand

    rng = np.random.default_rng(0)
    img = np.clip(110 + rng.normal(0, 30, (64, 96, 3)), 0, 255).astype(np.uint8)
    sand = np.zeros((64, 96), bool)
    sand[:, 48:] = True
    out = real_sand(img, sand, np.random.default_rng(1))
    # away from the feathered edge the other pixels are untouched
    assert np.array_equal(out[:, :40], img[:, :40])
    inner = out[:, 56:].astype(float)
    assert inner.mean() > img[:, :40].astype(float).mean() + 20  # lifted above the rest of the frame
    assert inner.std(axis=(0, 1)).max() < 0.5 * img[:, 56:].astype(float).std(axis=(0, 1)).min()  # fine texture gone
    assert np.array_equal(real_sand(img, np.zeros_like(sand), rng), img)


def test_image_statistics_normalisation_is_per_image_exports_and_takes_batchnorm_weights(tmp_path):
    from export.nets import ImageStatsNorm, SegNet, per_image_statistics
    from export.onnx_export import SegmentWrapper, export_graph, parity

    torch.manual_seed(0)
    net = SegNet(3, "light")
    with torch.no_grad():
        net.encoder.bn1.weight.uniform_(0.5, 1.5)
    w = net.encoder.bn1.weight.detach().clone()
    n = per_image_statistics(net)
    assert n > 10 and isinstance(net.encoder.bn1, ImageStatsNorm)
    assert torch.equal(net.encoder.bn1.weight, w)
    assert not any("running_mean" in k for k in net.state_dict())
    # the same keys as SegNet(norm="image") builds, so its checkpoints load back for export
    assert net.state_dict().keys() == SegNet(3, "light", norm="image").state_dict().keys()
    net.eval()
    rng = np.random.default_rng(1)
    a = rng.integers(0, 255, (1, 64, 96, 3), dtype=np.uint8)
    b = rng.integers(0, 255, (3, 64, 96, 3), dtype=np.uint8)
    wrapper = SegmentWrapper(net).eval()
    with torch.no_grad():
        alone = wrapper(torch.from_numpy(a))
        batched = wrapper(torch.from_numpy(np.concatenate([a, b])))[:1]
        # a colour cast (a per-channel gain) is what the first normalisation takes out
        cast = wrapper(torch.from_numpy(np.clip(a * np.array([0.8, 1.0, 1.0]), 0, 255).astype(np.uint8)))
    assert torch.allclose(alone, batched, atol=1e-5)  # whatever else is in the batch
    assert (alone - cast).abs().max() < (alone - wrapper(torch.from_numpy(b[:1]))).abs().max()
    out = tmp_path / "seg.onnx"
    export_graph(wrapper, torch.from_numpy(a), out, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
    assert parity(wrapper, out, [a, b], "image") < 1e-3
    with pytest.raises(ValueError, match="norm"):
        SegNet(3, "light", norm="group")


def test_the_coralscapes_segformer_is_the_published_architecture(tmp_path):
    transformers = pytest.importorskip("transformers")
    from export.convert import CORALSCAPES_SEGFORMER, convert_segformer, coralscapes_segformer_config

    cfg = coralscapes_segformer_config()
    assert (cfg.depths, cfg.hidden_sizes, cfg.decoder_hidden_size, cfg.num_labels) == ([3, 4, 6, 3], [64, 128, 320, 512],
                                                                                        768, 40)
    torch.manual_seed(0)
    model = transformers.SegformerForSemanticSegmentation(cfg)
    assert 27.0e6 < sum(p.numel() for p in model.parameters()) < 28.0e6  # MiT-B2 with its decoder: 27.4 M
    # six blocks in stage 3, 40 classes out of a 768-wide fuse (key names follow the installed transformers,
    # whose from_pretrained reads the release's layout)
    sd = model.state_dict()
    stage3 = {k.split(".")[4] for k in sd if ".2.blocks." in k or ".block.2." in k}
    assert len(stage3) == 6 and tuple(sd["decode_head.classifier.weight"].shape[:2]) == (40, 768)
    out = tmp_path / "b2.onnx"
    # parity at a small input: the graph is the same at the published 1024x1024 (bench.peer_models times that)
    assert convert_segformer(model, out, size=(128, 128)) < 1e-3
    info = resolve(str(out), "segment")
    assert len(info.classes) == 40 and CORALSCAPES_SEGFORMER["input_size"] == (1024, 1024)


class _Evil:
    def __reduce__(self):
        return (print, ("unpickled code ran",))


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path, capsys):
    from export.convert import load_checkpoint_safely

    bad = tmp_path / "bad.pth"
    with open(bad, "wb") as f:
        pickle.dump({"state_dict": _Evil()}, f)
    with pytest.raises(SystemExit, match="never unpickles"):
        load_checkpoint_safely(bad)
    assert "unpickled code ran" not in capsys.readouterr().out
    good = tmp_path / "good.pth"
    torch.save({"state_dict": {"w": torch.ones(2)}}, good)
    assert torch.equal(load_checkpoint_safely(good)["state_dict"]["w"], torch.ones(2))


def test_models_add_installs_a_converted_model_and_lists_it(tmp_path, monkeypatch):
    transformers = pytest.importorskip("transformers")
    from export.convert import convert_segformer

    monkeypatch.setenv("REEFFIELD_USER_MODELS", str(tmp_path / "user"))
    cfg = transformers.SegformerConfig(num_labels=40, hidden_sizes=[8, 16, 24, 32], num_attention_heads=[1, 1, 1, 1],
                                       depths=[1, 1, 1, 1], decoder_hidden_size=16)
    torch.manual_seed(0)
    onnx = tmp_path / "coralscapes-b2.onnx"
    convert_segformer(transformers.SegformerForSemanticSegmentation(cfg), onnx, size=(64, 64))
    r = runner.invoke(app, ["models", "add", str(onnx)])
    assert r.exit_code == 0, r.output
    assert "added coralscapes-b2" in r.output and "--segment-model coralscapes-b2" in r.output
    entry = json.loads((tmp_path / "user/manifest.json").read_text())["models"]["coralscapes-b2"]
    assert len(entry["classes"]) == 40 and entry["license"] and len(entry["sha256"]) == 64
    info = resolve("coralscapes-b2", "segment")  # found by name, its sha256 checked
    assert info.sha256 == entry["sha256"] and info.domain == "real"
    r = runner.invoke(app, ["models"])
    assert r.exit_code == 0 and "coralscapes-b2" in r.output and "segment" in r.output
    # again without --force: refused; a shipped name: refused; a broken file: refused, nothing added
    r = runner.invoke(app, ["models", "add", str(onnx)])
    assert r.exit_code == 1 and "--force" in r.output
    r = runner.invoke(app, ["models", "add", str(onnx), "--name", "segment"])
    assert r.exit_code == 1 and "shipped model" in r.output
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    r = runner.invoke(app, ["models", "add", str(junk)])
    assert r.exit_code == 1 and "error:" in r.output and "Traceback" not in r.output
    assert sorted(p.name for p in (tmp_path / "user").iterdir()) == ["coralscapes-b2.onnx", "manifest.json"]
    # a changed file fails its sha256 when used by name
    (tmp_path / "user/coralscapes-b2.onnx").write_bytes(onnx.read_bytes() + b"\0")
    from reeffield.errors import ModelError

    with pytest.raises(ModelError, match="sha256"):
        resolve("coralscapes-b2", "segment")
