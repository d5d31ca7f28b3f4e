"""export/ (torch, CPU, small): training steps reduce the loss, the losses' warping agrees with the
runtime's geometry, ONNX export passes the contract and matches torch."""

from __future__ import annotations

import copy

import json
import shlex

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.geometry import backproject, project, transform, warp  # noqa: E402
from export.losses import LossWeights, gradient_matching, window_loss  # noqa: E402
from export.nets import DepthPoseNet, Encoder, SegNet, axis_angle_to_matrix, load_imagenet, normalise  # noqa: E402
from export.onnx_export import (DepthPoseWrapper, SegmentWrapper, depthpose_metadata, export_graph,  # noqa: E402
                                parity, segment_metadata, set_metadata)
from reeffield.camera import Camera  # noqa: E402
from reeffield.models import resolve  # noqa: E402

torch.set_num_threads(2)


def _K(W=32, H=24, f=30.0):
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])


def test_warp_agrees_with_runtime_geometry():
    """Project the target's pixels into the source with export.geometry and with reeffield's
    numpy camera maths: same pixel coordinates."""
    H, W = 24, 32
    K = _K(W, H)
    rng = np.random.default_rng(0)
    depth = 2 + rng.random((H, W))
    T = axis_angle_to_matrix(torch.tensor([[0.02, -0.01, 0.03, 0.1, -0.05, 0.2]], dtype=torch.float64))[0].numpy()
    # export side: points of the target seen from the source (T maps source -> target)
    pts = backproject(torch.from_numpy(depth)[None], torch.from_numpy(K)[None])
    src_pts = transform(torch.from_numpy(np.linalg.inv(T))[None], pts)
    uv_t, z_t = project(src_pts, torch.from_numpy(K)[None])
    # runtime side
    cam = Camera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    rays = cam.pixel_rays().astype(np.float64).reshape(-1, 3)
    p = rays * depth.reshape(-1, 1)
    Ti = np.linalg.inv(T)
    q = p @ Ti[:3, :3].T + Ti[:3, 3]
    uv_r = cam.project(q)
    assert np.allclose(uv_t[0].numpy().T, uv_r, atol=1e-6)
    assert np.allclose(z_t[0].numpy(), q[:, 2], atol=1e-9)


def test_warp_of_a_consistent_pair_is_the_identity_image():
    """A textured plane seen from two poses: warping the source with true depth and pose gives back
    the target image (where valid)."""
    H, W = 48, 64
    K = _K(W, H, 50.0)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    T = np.eye(4)
    T[0, 3] = 0.1  # source camera 10 cm to the right of the target... in the target's frame
    depth = np.full((H, W), 2.0)
    tex = lambda x, y: 0.5 + 0.25 * np.sin(7 * x) + 0.25 * np.cos(5 * y)  # noqa: E731
    xt = (u - K[0, 2]) / K[0, 0] * 2.0
    yt = (v - K[1, 2]) / K[1, 1] * 2.0
    img_t = tex(xt, yt)
    img_s = tex(xt + 0.1, yt)  # the source sees the plane shifted by its offset
    warped, z, d, valid = warp(torch.tensor(img_s)[None, None].float(), torch.tensor(depth)[None].float(),
                               torch.tensor(depth)[None].float(), torch.tensor(T)[None].float(),
                               torch.tensor(K)[None].float())
    m = valid[0].bool().numpy()
    m[:, -3:] = False
    assert m.mean() > 0.8
    assert np.abs(warped[0, 0].numpy()[m] - img_t[m]).max() < 0.02


def test_a_few_steps_reduce_the_loss():
    torch.manual_seed(0)
    net = DepthPoseNet(3, "light")
    B, N, H, W = 2, 3, 64, 96
    rng = np.random.default_rng(0)
    frames = torch.from_numpy(rng.integers(0, 255, (B, N, H, W, 3), dtype=np.uint8))
    gt = torch.full((B, N, H, W), 2.5)
    gt_pose = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.0, 0.05, 0.0, 0.0]).expand(B, N - 1, 6))
    K = torch.tensor(_K(W, H, 60.0), dtype=torch.float32).expand(B, 3, 3)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    w = LossWeights(sup_depth=1.0, sup_pose=10.0)
    losses = []
    for _ in range(12):
        depth, unc, pose = net(normalise(frames))
        loss, _ = window_loss(frames.float().permute(0, 1, 4, 2, 3) / 255, depth, unc, pose, K, w, gt, gt_pose)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.7 * losses[0]


def test_gradient_matching_ignores_a_scale_and_scores_a_blurred_depth_step():
    """A depth off by one factor everywhere has no gradient-matching error; one whose step at a
    colony's edge is spread over pixels has, and only where GT exists on both sides of a pair."""
    H, W = 32, 48
    gt = torch.full((1, H, W), 6.0)
    gt[:, :, 20:] = 2.0  # a colony's edge: 6 m seabed, 2 m colony
    mask = torch.ones(1, H, W)
    scaled = torch.log(gt * 1.3) - torch.log(gt)
    assert float(gradient_matching(scaled, mask)) < 1e-6
    blurred = gt.clone()
    blurred[:, :, 17:23] = torch.linspace(6.0, 2.0, 6)  # the step spread over six pixels
    res = torch.log(blurred) - torch.log(gt)
    assert float(gradient_matching(res, mask)) > 0.01
    # with no GT on the blurred columns, nothing is scored
    mask[:, :, 16:24] = 0
    assert float(gradient_matching(res, mask)) < 1e-6


def test_seg_crops_zoom_out_and_keep_labels_on_their_pixels():
    """With zoom_out, random resized crops below scale 1 show the frame smaller (mirrored out to the
    window); without, never smaller than the full frame; every augmented label stays on its pixels."""
    from export.data import SegDataset

    np.random.seed(0)  # the dataset draws each item's augmentation seed from numpy's global state
    img = np.full((1, 96, 160, 3), 40, np.uint8)
    lab = np.full((1, 96, 160), 1, np.uint8)
    img[0, 36:60, 68:92] = 220  # a bright square of class 2 in the middle
    lab[0, 36:60, 68:92] = 2
    full = (lab == 2).mean()
    clamped = SegDataset((160, 96), [1, 2], [(img, lab)], augment=True, seed=3)
    assert min((clamped[0]["target"].numpy() == 1).mean() for _ in range(40)) > 0.9 * full  # never smaller
    ds = SegDataset((160, 96), [1, 2], [(img, lab)], augment=True, seed=3, zoom_out=True)
    fractions = []
    for _ in range(40):
        s = ds[0]
        bright = s["image"].numpy().mean(2) > 130
        square = s["target"].numpy() == 1  # channel index of class 2
        assert (bright == square).mean() > 0.97  # only resampled edges may disagree
        fractions.append(square.mean())
    assert min(fractions) < 0.6 * full  # zoomed out: the square covers less of the crop
    assert max(fractions) > 1.2 * full  # and zoomed in
    # scale_range (train_segment --zoom): crops zoomed 2x show the square 4x larger, about
    zoomed = SegDataset((160, 96), [1, 2], [(img, lab)], augment=True, seed=3, scale_range=(2.0, 2.0))
    shares = [(zoomed[0]["target"].numpy() == 1).mean() for _ in range(40)]
    assert 2.5 * full < np.median(shares) < 5.5 * full

def test_segnet_few_steps_reduce_cross_entropy():
    torch.manual_seed(0)
    net = SegNet(3, "light")
    x = torch.from_numpy(np.random.default_rng(1).integers(0, 255, (4, 64, 96, 3), dtype=np.uint8))
    y = (x[..., 0] > 127).long() + (x[..., 1] > 127).long()
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    first = last = None
    for _ in range(15):
        loss = torch.nn.functional.cross_entropy(net(normalise(x)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else float(loss)
        last = float(loss)
    assert last < 0.8 * first


def test_export_contract_and_parity(tmp_path):
    torch.manual_seed(0)
    N, W, H = 3, 96, 64  # the U-Nets need sides divisible by 32
    net = DepthPoseNet(N, "light").eval()
    wrapper = DepthPoseWrapper(net)
    x = np.random.default_rng(2).integers(0, 255, (2, N, H, W, 3), dtype=np.uint8)
    path = tmp_path / "dp.onnx"
    export_graph(wrapper, torch.from_numpy(x), path, "frames", ["depth", "pose", "uncertainty"],
                 {"frames": {0: "batch"}, "depth": {0: "batch"}, "pose": {0: "batch"}, "uncertainty": {0: "batch"}})
    set_metadata(path, depthpose_metadata({"size": [W, H], "window": N}, _K(W, H), "test"))
    assert parity(wrapper, path, [x[:1], x], "frames") < 1e-3
    info = resolve(str(path), "depthpose")
    assert info.window == N and info.input_size == (W, H) and "uncertainty" in info.outputs

    seg = SegmentWrapper(SegNet(4, "light").eval())
    img = np.random.default_rng(3).integers(0, 255, (1, H, W, 3), dtype=np.uint8)
    spath = tmp_path / "seg.onnx"
    export_graph(seg, torch.from_numpy(img), spath, "image", ["probs"], {"image": {0: "batch"}, "probs": {0: "batch"}})
    set_metadata(spath, segment_metadata({"size": [W, H], "class_ids": [5, 9, 13, 17]}, "test", (800, 500), 0.1))
    assert parity(seg, spath, [img], "image") < 1e-3
    sinfo = resolve(str(spath), "segment")
    assert list(sinfo.classes.ids) == [5, 9, 13, 17]
    import onnxruntime as ort

    probs = ort.InferenceSession(str(spath)).run(None, {"image": img})[0]
    assert np.allclose(probs.sum(1), 1.0, atol=1e-5)


def test_segment_graph_exported_at_a_larger_size_than_its_crops(tmp_path):
    """--size: the fully convolutional U-Net trained on 96x64 crops ships as a 160x96 graph, and the
    contract says so; a size the U-Net cannot halve five times is refused."""
    from export.onnx_export import main as export_main

    torch.manual_seed(0)
    ckpt = tmp_path / "seg.pt"
    torch.save({"model": SegNet(4, "light").state_dict(), "step": 7, "meta": {
        "size": [96, 64], "class_ids": [5, 9, 13, 17], "backbone": "light", "trained_on": ["dive1"]}}, ckpt)
    out = tmp_path / "seg.onnx"
    export_main(["segment", str(ckpt), "--out", str(out), "--size", "160x96"])
    info = resolve(str(out), "segment")
    assert info.input_size == (160, 96)
    import onnxruntime as ort

    img = np.zeros((1, 96, 160, 3), np.uint8)
    assert ort.InferenceSession(str(out)).run(None, {"image": img})[0].shape == (1, 4, 96, 160)
    with pytest.raises(SystemExit):
        export_main(["segment", str(ckpt), "--out", str(tmp_path / "bad.onnx"), "--size", "100x64"])
    assert not (tmp_path / "bad.onnx").exists()


def test_imagenet_weights_load_into_wider_first_conv(tmp_path):
    enc = Encoder("resnet18", 3)
    ckpt = tmp_path / "r18.pth"
    torch.save({k: v for k, v in enc.state_dict().items()}, ckpt)
    seq = Encoder("resnet18", 9)
    missing = load_imagenet(seq, ckpt)
    assert missing == []
    w = seq.conv1.weight.detach()
    assert torch.allclose(w[:, :3] * 3, enc.conv1.weight.detach())


def test_scsfm_converter(tmp_path):
    from export.convert import ScDispResNet, ScPoseResNet, ScSfmWrapper, convert_scsfm, euler_pose_to_matrix

    torch.manual_seed(0)
    disp, pose = ScDispResNet(18), ScPoseResNet(18)
    # their checkpoints carry torchvision's fc layers; a state dict with them must load
    state = {f"encoder.encoder.fc.{k}": v for k, v in {"weight": torch.zeros(1000, 512), "bias": torch.zeros(1000)}.items()}
    state.update(disp.state_dict())
    ckpt = tmp_path / "dispnet_checkpoint.pth.tar"
    torch.save({"state_dict": state}, ckpt)
    pckpt = tmp_path / "exp_pose_checkpoint.pth.tar"
    torch.save({"state_dict": pose.state_dict()}, pckpt)
    out = tmp_path / "scsfm.onnx"
    err = convert_scsfm(ckpt, pckpt, out, window=3, size=(128, 64))
    assert err < 1e-3
    info = resolve(str(out), "depthpose")
    assert info.window == 3 and info.depth_units == "relative"
    # the contract pose is the inverse of what SC-SfMLearner's pose net predicts for (k, k+1)
    w = ScSfmWrapper(disp.eval(), pose.eval())
    frames = torch.from_numpy(np.random.default_rng(4).integers(0, 255, (1, 3, 64, 128, 3), dtype=np.uint8))
    with torch.no_grad():
        _, contract_pose = w(frames)
        xn = ((frames.float() / 255 - 0.45) / 0.225).permute(0, 1, 4, 2, 3)
        predicted = euler_pose_to_matrix(pose(xn[:, 0], xn[:, 1]))
    assert torch.allclose(contract_pose[:, 0] @ predicted, torch.eye(4).expand(1, 4, 4), atol=1e-5)


def test_euler_pose_matches_the_release_convention():
    from export.convert import euler_pose_to_matrix

    v = torch.tensor([[0.1, 0.2, 0.3, 0.05, -0.02, 0.07]], dtype=torch.float64)
    T = euler_pose_to_matrix(v)[0].numpy()
    x, y, z = 0.05, -0.02, 0.07
    Rx = np.array([[1, 0, 0], [0, np.cos(x), -np.sin(x)], [0, np.sin(x), np.cos(x)]])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rz = np.array([[np.cos(z), -np.sin(z), 0], [np.sin(z), np.cos(z), 0], [0, 0, 1]])
    assert np.allclose(T[:3, :3], Rx @ Ry @ Rz) and np.allclose(T[:3, 3], [0.1, 0.2, 0.3])


def test_deepreefmap_v2_converter_keeps_the_release_layout_and_its_forward(tmp_path):
    """DeepReefMap v2's SfMModel re-declared with smp's DeepLabV3Plus key layout: a state dict of the
    release's shape loads (head widths read from it), the vectorised window forward equals a frame-by-
    frame, pair-by-pair evaluation of the same modules, and the ONNX graph matches torch."""
    from export.convert import DeepReefMapSfM, DeepReefMapWrapper, convert_deepreefmap, euler_pose_to_matrix

    torch.manual_seed(0)
    net = DeepReefMapSfM(reduction=1024).eval()  # the wider of the two head widths in the wild
    state = net.state_dict()
    for key, shape in {"depth_net.encoder.conv1.weight": (64, 3, 7, 7),
                       "depth_net.encoder.layer4.2.conv2.weight": (1024, 32, 3, 3),  # ResNeXt 32 groups
                       "depth_net.decoder.aspp.0.convs.0.0.weight": (256, 2048, 1, 1),
                       "depth_net.decoder.aspp.0.convs.1.0.0.weight": (2048, 1, 3, 3),  # separable: depthwise
                       "depth_net.decoder.aspp.0.convs.1.0.1.weight": (256, 2048, 1, 1),  # then pointwise
                       "depth_net.decoder.aspp.0.convs.4.1.weight": (256, 2048, 1, 1),  # image pooling
                       "depth_net.decoder.aspp.0.project.0.weight": (256, 1280, 1, 1),
                       "depth_net.decoder.aspp.1.0.weight": (256, 1, 3, 3),
                       "depth_net.decoder.aspp.2.running_var": (256,),
                       "depth_net.decoder.block1.0.weight": (48, 256, 1, 1),
                       "depth_net.decoder.block2.0.1.weight": (256, 304, 1, 1),
                       "depth_net.segmentation_head.0.weight": (1, 256, 1, 1),
                       "depth_net.segmentation_head.0.bias": (1,),
                       "pose_reduction.0.weight": (1024, 2048, 1, 1), "squeeze_unsqueeze.0.weight": (512, 4096, 1, 1),
                       "squeeze_unsqueeze.8.running_mean": (2048,), "pose_decoder.0.weight": (256, 2048, 1, 1),
                       "pose_decoder.9.weight": (6, 256, 3, 3)}.items():
        assert tuple(state[key].shape) == shape, key
    assert "pose_decoder.9.bias" not in state
    with torch.no_grad():  # BatchNorm statistics that are not the identity, so the heads' order shows
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    ckpt = tmp_path / "sfm_net.pth"
    torch.save(net.state_dict(), ckpt)

    # float64: with random weights the pose head's outputs for different pairs differ by little more
    # than float32's rounding; in double, an order mistake (i and j swapped) would show
    net64 = copy.deepcopy(net).double()
    x = torch.randn(3, 3, 128, 160, dtype=torch.float64)
    with torch.no_grad():
        depth, P = net64(x)
        d = net64.depth_net
        feats = [d.features(x[i:i + 1]) for i in range(3)]
        ref = feats[0][-1]
        for i in range(3):  # each frame's depth: its own features, the last mixed with frame 0's
            f = list(feats[i])
            f[-1] = f[-1] + net64.squeeze_unsqueeze(torch.cat([f[-1], ref], 1))
            one = 1 / (25 * torch.sigmoid(d.segmentation_head(d.decoder(f))) + 0.1)
            assert torch.allclose(one[0, 0], depth[i], rtol=1e-9, atol=0)
            feats[i] = f
        red = [net64.pose_reduction(f[-1]) for f in feats]
        spread = float((P - P.mean(dim=(0, 1))).abs().max())
        assert spread > 1e-9  # the pairs do differ
        for i in range(3):
            for j in range(3):
                pij = net64.pose_decoder(torch.cat([red[i], red[j]], 1)).mean(dim=(2, 3))[0] * 0.01
                assert torch.allclose(pij, P[i, j], rtol=0, atol=1e-4 * spread)
        frames = torch.from_numpy(np.random.default_rng(2).integers(0, 255, (1, 2, 128, 160, 3), dtype=np.uint8))
        _, pose = DeepReefMapWrapper(net)(frames)
        xn = ((frames[0].float() / 255 - 0.45) / 0.225).permute(0, 3, 1, 2)
        _, P2 = net(xn)
        assert torch.allclose(pose[0, 0], euler_pose_to_matrix(((P2[1, 0] - P2[0, 1]) / 2)[None])[0])

    out = tmp_path / "deepreefmap.onnx"
    assert convert_deepreefmap(ckpt, out, window=2, size=(160, 128)) < 1e-3
    info = resolve(str(out), "depthpose")
    assert info.window == 2 and info.input_size == (160, 128) and "Apache-2.0" in info.metadata["reeffield.license"]
    older = {k: v for k, v in net.state_dict().items() if not k.startswith("squeeze_unsqueeze.")}
    torch.save(older, tmp_path / "older.pth")
    with pytest.raises(SystemExit, match="squeeze_unsqueeze"):
        convert_deepreefmap(tmp_path / "older.pth", tmp_path / "older.onnx")


def test_segformer_converter(tmp_path):
    transformers = pytest.importorskip("transformers")
    from export.convert import convert_segformer

    cfg = transformers.SegformerConfig(num_labels=40, hidden_sizes=[8, 16, 24, 32], num_attention_heads=[1, 1, 1, 1],
                                       depths=[1, 1, 1, 1], decoder_hidden_size=16)
    torch.manual_seed(0)
    model = transformers.SegformerForSemanticSegmentation(cfg)
    out = tmp_path / "segformer.onnx"
    assert convert_segformer(model, out, size=(64, 64)) < 1e-3
    info = resolve(str(out), "segment")
    assert len(info.classes) == 40 and info.classes.classes[17].name == "massive/meandering alive"
    assert info.metadata["reeffield.patch"] == [1024, 1024]


def test_training_scripts_run_checkpoint_and_resume(tmp_path, capsys):

    from export import train_depthpose, train_segment
    from reeffield.synth import DiveSpec, write_dive

    dive = tmp_path / "dive"
    write_dive(DiveSpec(seed=2, width=192, height=128, duration_s=1.5, gt_every=3, lens="pinhole",
                        codec="h264"), dive)
    common = ["--cache", str(tmp_path / "cache"), "--batch", "2", "--save-every", "2", "--threads", "2"]
    train_depthpose.main(["--dives", str(dive), "--val", str(dive), "--out", str(tmp_path / "dp"), "--window", "3",
                          "--size", "128x64", "--steps", "2", "--sup-depth", "1", "--rank-by", "absrel_scaled",
                          *common])
    train_segment.main(["--dives", str(dive), "--val", str(dive), "--out", str(tmp_path / "seg"), "--size", "96x64",
                        "--steps", "2", *common])
    for run in ("dp", "seg"):
        assert (tmp_path / run / "best.pt").exists() and (tmp_path / run / "last.pt").exists()
    # the decoder alone, taught by the net it starts from: encoders, pose decoder and their BatchNorm
    # statistics stay bit for bit, the decoder (another activation) moves
    train_depthpose.main(["--dives", str(dive), "--out", str(tmp_path / "dpc"), "--window", "3", "--size", "128x64",
                          "--steps", "2", "--lr", "1e-3", "--init", str(tmp_path / "dp" / "best.pt"), "--act", "clamp",
                          "--freeze-encoders", "--distil", str(tmp_path / "dp" / "best.pt"), "--distil-weight", "5",
                          *common])
    start = torch.load(tmp_path / "dp" / "best.pt", weights_only=True)["model"]
    taught = torch.load(tmp_path / "dpc" / "last.pt", weights_only=True)
    kept = [k for k in start if not k.startswith("depth_decoder.")]
    assert kept and all(torch.equal(start[k], taught["model"][k]) for k in kept)
    assert not torch.equal(start["depth_decoder.head.weight"], taught["model"]["depth_decoder.head.weight"])
    assert taught["meta"]["act"] == "clamp" and taught["meta"]["frozen"] == ["frame_encoder", "seq_encoder", "pose_decoder"]
    # export.score_depthpose scores a checkpoint as its training's validation did
    from export import score_depthpose

    score_depthpose.main([str(tmp_path / "dp" / "best.pt"), "--dives", str(dive), "--window", "3", "--size", "128x64",
                          "--batch", "2", "--cache", str(tmp_path / "cache")])
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    val = torch.load(tmp_path / "dp" / "best.pt", weights_only=False)["val"]
    assert scored["absrel_scaled"] == pytest.approx(val["absrel_scaled"], rel=1e-4)
    assert scored["absrel"] == pytest.approx(val["absrel"], rel=1e-4)
    # the same command with more steps resumes from last.pt
    train_segment.main(["--dives", str(dive), "--out", str(tmp_path / "seg"), "--size", "96x64", "--steps", "3",
                        *common])
    state = torch.load(tmp_path / "seg" / "last.pt", weights_only=False)
    assert state["step"] == 3
    # --init fine-tunes: a new run (its own step count) that starts from the checkpoint's weights
    best = torch.load(tmp_path / "seg" / "best.pt", weights_only=False)["model"]
    train_segment.main(["--dives", str(dive), "--out", str(tmp_path / "ft"), "--size", "96x64", "--steps", "1",
                        "--lr", "0", "--init", str(tmp_path / "seg" / "best.pt"), *common])
    tuned = torch.load(tmp_path / "ft" / "last.pt", weights_only=False)
    assert tuned["step"] == 1
    assert all(torch.equal(best[k], tuned["model"][k]) for k in best if not k.endswith("num_batches_tracked")
               and "running" not in k)
    # the input-size study scores every GT pixel of the model's classes, at each size
    from export.seg_sizes import size_scores

    scores = size_scores(tmp_path / "seg" / "best.pt", [dive], [(96, 64), (128, 96)], every=1)
    assert set(scores) == {(96, 64), (128, 96)}
    assert scores[(96, 64)].pixels.sum() == scores[(128, 96)].pixels.sum() > 0.5 * 192 * 128
    assert all(0.0 <= s.pixel_accuracy <= 1.0 for s in scores.values())
    # a checkpoint of another network is refused in one line
    with pytest.raises(SystemExit, match="do not fit this network"):
        train_segment.main(["--dives", str(dive), "--out", str(tmp_path / "ft2"), "--size", "96x64", "--steps", "1",
                            "--init", str(tmp_path / "dp" / "best.pt"), *common])


def test_colour_standardised_dives_share_the_pooled_statistics_and_sand_looks_real():
    """train_segment --colour-standardise: each dive mapped onto all dives' per-channel mean and
    spread (what the run-time colour transfer gives the net); --sand-look: only sand pixels change."""
    from export.train_segment import SYNTH_CLASSES, SandLook, standardise_colours
    from export.train_transfer import SAND_CHANNEL

    rng = np.random.default_rng(0)
    murky = rng.normal([60, 110, 120], [12, 15, 12], (6, 16, 16, 3)).clip(0, 255).astype(np.uint8)
    clear = rng.normal([120, 130, 125], [20, 30, 25], (6, 16, 16, 3)).clip(0, 255).astype(np.uint8)
    mapped, ref = standardise_colours([(murky, None), (clear, None)])
    pooled = np.concatenate([murky, clear]).reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose(ref["mean"], pooled.mean(0))
    np.testing.assert_allclose(ref["std"], pooled.std(0))
    for frames, _ in mapped:
        v = frames.reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(v.mean(0), ref["mean"], atol=1.0)
        np.testing.assert_allclose(v.std(0), ref["std"], rtol=0.03)

    class Crops(torch.utils.data.Dataset):
        def __len__(self):
            return 4

        def __getitem__(self, i):
            target = np.zeros((32, 48), np.int64)
            target[:, :24] = SAND_CHANNEL
            target[:, 24:] = (SAND_CHANNEL + 1) % len(SYNTH_CLASSES)
            return {"image": torch.from_numpy(np.full((32, 48, 3), 60, np.uint8)), "target": torch.from_numpy(target)}

    always = SandLook(Crops(), 1.0)[0]["image"].numpy().astype(int)
    assert always[:, :16].mean() > 90  # the sand is lifted towards real sand's pale tone
    assert np.abs(always[:, 30:] - 60).max() == 0  # away from the sand's feathered edge nothing moves
    assert np.array_equal(SandLook(Crops(), 0.0)[0]["image"].numpy(), np.full((32, 48, 3), 60, np.uint8))


def test_training_steps_do_not_grow_memory():
    """Resident memory stays flat over training steps (in-place writes into new tensors in the
    losses once kept every step's autograd graph alive: training grew 60 MB a step)."""
    torch.manual_seed(0)
    net = DepthPoseNet(5, "light")
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    frames = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (2, 5, 128, 192, 3), dtype=np.uint8))
    K = torch.tensor(_K(192, 128, 120.0), dtype=torch.float32).expand(2, 3, 3)
    gt = torch.full((2, 5, 128, 192), 2.0)
    gt[:, :, :40] = 0  # open water: no GT depth there

    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) / 1024 for ln in f if ln.startswith("VmRSS"))

    def step():
        depth, unc, pose = net(normalise(frames))
        loss, _ = window_loss(frames.float().permute(0, 1, 4, 2, 3) / 255, depth, unc, pose, K,
                              LossWeights(sup_depth=1.0, sup_pose=1.0), gt, torch.eye(4).expand(2, 4, 4, 4),
                              torch.tensor([True, True]))
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(6):  # allocator warm-up
        step()
    before = rss_mb()
    for _ in range(12):
        step()
    # the leak grew 60 MB a step (720 MB here); allocator noise after other tests is a few tens of MB
    assert rss_mb() - before < 150


def test_distorted_dives_train_rectified_like_the_runtime_sees_them(tmp_path):
    """A HERO10-lens dive loads rectified: frames, labels and K as reeffield.evaluate.gt_frames
    gives them (the runtime's rectification), so the labels stay on their pixels; the cache returns
    the same arrays."""

    from export.data import load_synth_dive
    from reeffield.evaluate import gt_frames
    from reeffield.synth import DiveSpec, write_dive

    dive = tmp_path / "dive"
    write_dive(DiveSpec(seed=4, width=256, height=144, duration_s=0.5, gt_every=3, lens="hero10",
                        codec="h264"), dive)
    size = (128, 72)
    clip = load_synth_dive(dive, size, tmp_path / "cache")
    ref = list(gt_frames(dive, size))
    assert clip.frames.shape == (len(ref), 72, 128, 3) and clip.labels.shape == (len(ref), 72, 128)
    for i, (rgb, d, lab, T, t, target) in enumerate(ref):
        assert np.array_equal(clip.frames[i], rgb) and np.array_equal(clip.labels[i], lab)
        assert np.array_equal(clip.depth[i], d) and np.allclose(clip.poses[i], T)
    np.testing.assert_allclose(clip.K, ref[0][5].K)
    # the rectified labels are not the distorted ones resized: the lens moved them
    raw = cv2.resize(cv2.imread(str(dive / "gt/labels/000000.png"), cv2.IMREAD_UNCHANGED), size,
                     interpolation=cv2.INTER_NEAREST)
    assert (raw != clip.labels[0]).mean() > 0.02
    again = load_synth_dive(dive, size, tmp_path / "cache")
    assert np.array_equal(again.labels, clip.labels) and np.array_equal(again.frames, clip.frames)


def test_seg_choice_scores_each_model_in_one_pass_and_flipped(tmp_path, capsys):
    """The model choice table: a row per model, zoom and pass, accuracies from the runtime's path;
    zoom 2 (tiles of half the frame's width and height) is another Segmenter, so another score."""

    from export import seg_choice
    from reeffield.synth import DiveSpec, write_dive

    dive = tmp_path / "dive"
    write_dive(DiveSpec(seed=5, width=320, height=180, duration_s=0.2, gt_every=3, lens="hero10",
                        codec="h264"), dive)
    seg_choice.main(["segment", "--dives", str(dive), "--zooms", "1,2"])
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| segment")]
    cells = [[c.strip() for c in r.split("|")[2:6]] for r in rows]
    assert [c[:2] for c in cells] == [["1", "one"], ["1", "flip"], ["2", "one"], ["2", "flip"]]
    for c in cells:
        pixel, mean_class = (float(v.rstrip("%")) for v in c[2:4])
        assert 30.0 < pixel <= 100.0 and 0.0 < mean_class <= 100.0
    assert cells[0][2:] != cells[2][2:]


def test_dataset_draws_are_reproducible_and_oblique_dives_stay_oblique():
    """The dive parameters are drawn from the seed alone: the recorded test dive 3001 comes out as
    it was rendered (data/synth/commands_test.json), and the oblique held-out dives are drawn with
    the same draws but a pitch 10-20 degrees down."""
    from export.make_dataset import OBLIQUE_PITCH, TEST_OBLIQUE_SEEDS, dive_args

    a = dive_args(3001, 20.0, "1280x720", "hero10")
    assert a[a.index("--pitch") + 1] == "-28.2" and a[a.index("--altitude") + 1] == "2.40"
    for seed in TEST_OBLIQUE_SEEDS:
        steep = dive_args(seed, 20.0, "1280x720", "hero10")
        oblique = dive_args(seed, 20.0, "1280x720", "hero10", pitch=OBLIQUE_PITCH)
        pitch = float(oblique[oblique.index("--pitch") + 1])
        assert -20.0 <= pitch <= -10.0
        # only the pitch differs
        assert [x for i, x in enumerate(oblique) if i != oblique.index("--pitch") + 1] == \
               [x for i, x in enumerate(steep) if i != steep.index("--pitch") + 1]


def test_dataset_sets_never_share_a_seed_and_keep_their_roles():
    """A seed is one reef: rendered into two sets it would put a validation or test reef into
    training. Training seeds are 1000+, validation 2000+, held-out 3000+ (the docstring's rule), no
    two sets overlap, and the shipped fine-tune's dives (export.defaults.TRAIN_FT) do not take in
    train_camera2, which the shipped net never saw."""
    from export import defaults
    from export.make_dataset import CAMERA_SETS, OBLIQUE_PITCH, dive_plan

    sets = {None: dive_plan(None), **{flag: dive_plan(flag) for flag in CAMERA_SETS}}
    seeds = [seed for plan in sets.values() for _, seed, *_ in plan]
    assert len(seeds) == len(set(seeds))
    for plan in sets.values():
        for folder, seed, *_ in plan:
            role = folder.split("_")[0]
            assert {"train": 1, "val": 2, "test": 3}[role] == seed // 1000, (folder, seed)
    assert [(f, s) for f, s, *_ in dive_plan("camera_train2")][::15] == [("train_camera2", 1108),
                                                                        ("train_camera2", 1123)]
    assert "train_camera2" not in defaults.TRAIN_FT and "train_camera2" in defaults.SEGMENT_CAM2_TRIED
    # only the oblique held-out dives are drawn 10-20 degrees down
    assert {flag for flag, plan in sets.items() if plan[0][-1] == OBLIQUE_PITCH} == {"test_oblique"}


def test_validation_depth_scores_leave_out_what_brushes_the_housing():
    from export.train_depthpose import depth_scores

    gt = torch.full((2, 3, 48, 64), 2.0)
    est = gt * 1.1  # 10% too far everywhere
    gt[1, 2, :4] = 0.0  # no GT (open water, the rectified corners)
    assert depth_scores(est, gt) == (pytest.approx(0.1, rel=1e-5), 1.0)
    # a fish 6 mm from the lens, predicted 2.2 m away: left out (scored, this one pixel's 366
    # would raise the mean of the other 18 000 by a fifth)
    gt[0, 0, 5, 7] = 0.006
    assert depth_scores(est, gt)[0] == pytest.approx(0.1, rel=1e-5)
    # a colony 20 cm away is scored
    gt[0, 0, 5, 7] = 0.2
    absrel, delta1 = depth_scores(est, gt)
    assert absrel > 0.1005 and delta1 < 1.0


def test_scaled_depth_score_sees_shape_not_scale():
    from export.train_depthpose import scaled_absrel

    gt = torch.full((2, 3, 48, 64), 2.0)
    gt[..., 24:, :] = 4.0  # a step: the near half 2 m, the far half 4 m
    assert scaled_absrel(gt * 1.7, gt) == pytest.approx(0.0, abs=1e-6)  # wrong scale, right shape
    flat = torch.full_like(gt, 3.0)  # right mean, no shape
    assert scaled_absrel(flat, gt) > 0.2
    gt[1] = 0.0  # frames without GT are left out, not scored as zero error
    assert scaled_absrel(flat, gt) == pytest.approx(scaled_absrel(flat[:1], gt[:1]))


def test_depth_step_score_looks_at_colony_edges_only():
    from export.train_depthpose import depth_steps, scaled_absrel

    gt = torch.full((1, 2, 48, 64), 6.0)
    gt[..., 20:30, 20:40] = 2.0  # a colony 2 m away on seabed 6 m away
    steps = depth_steps(gt, radius=2)
    assert bool(steps[0, 0, 20, 30]) and bool(steps[0, 0, 17, 30])  # its edge and 2 px beyond it
    assert not bool(steps[0, 0, 25, 30]) and not bool(steps[0, 0, 5, 5])  # its middle, open seabed
    blurred = torch.nn.functional.avg_pool2d(gt.reshape(2, 1, 48, 64), 5, stride=1, padding=2,
                                             count_include_pad=False).reshape(gt.shape)
    # blurring the step is a small error over the frame and a large one at the edges
    assert scaled_absrel(blurred, gt, steps) > 3 * scaled_absrel(blurred, gt)


def test_validation_windows_reach_every_dive():
    from export.train_depthpose import spread_windows

    windows = list(range(12 * 116))  # twelve 12-second dives
    picked = [windows[i] for i in spread_windows(windows, 200).indices]
    assert len(picked) == 200 and {w // 116 for w in picked} == set(range(12))
    assert spread_windows(windows[:50], 200) == windows[:50]


def test_the_recorded_depthpose_commands_still_parse():
    """export.defaults keeps the exact commands of the shipped and the tried depth-pose runs; an
    option renamed since would make them unrepeatable."""
    from export import defaults
    from export.train_depthpose import parser

    commands = [defaults.DEPTHPOSE, *(c for cmds in defaults.TRIED.values() for c in cmds)]
    # a chained run lists the run it starts from again: each training once
    trainings = sorted({c for c in commands if "export.train_depthpose" in c})
    assert len(trainings) == 8
    for cmd in trainings:
        args = parser().parse_args(shlex.split(defaults.shown(cmd))[3:])
        # supervised, or (DP-C) taught by the shipped net alone
        assert (args.sup_depth == 1 or args.distil is not None) and args.window == 5


def test_the_recorded_segmentation_commands_still_parse():
    """The same for the segmentation runs: the shipped net's two, the fine-tune tried on it, the
    per-image normalisation tried (T5), the self-training's teacher (T8) and students (T9-T19, T21,
    T22, T23), and the students' pseudo-labels."""
    from export import defaults
    from export.pseudo_label import parser as pseudo_parser
    from export.train_segment import parser

    commands = [defaults.SEGMENT, defaults.SEGMENT_FT, *(c for cmds in defaults.TRIED.values() for c in cmds)]
    trainings = sorted({c for c in commands if "export.train_segment" in c})
    assert len(trainings) == 19
    for cmd in trainings:
        args = parser().parse_args(shlex.split(defaults.shown(cmd))[3:])
        assert args.size == "384x224" and args.backbone in ("light", "light2x") and args.balance == 0.5
    students = [parser().parse_args(shlex.split(defaults.shown(c))[3:]) for c in trainings if "--pseudo " in c]
    assert len(students) == 14
    # each starts from the synthetic net shipped before T14, T14 through export.widen's checkpoint of it;
    # T21 from T18, T22 from T21, T23 from T22
    assert {str(a.init) for a in students} == {"models/torch/segment_synthetic.pt", "runs/seg_w1/init.pt",
                                               "runs/seg_t18/best.pt", "runs/seg_t21/best.pt", "runs/seg_t22/best.pt"}
    wide = [str(a.init) for a in students if a.backbone == "light2x"]
    for run in ("runs/seg_t18/best.pt", "runs/seg_t21/best.pt", "runs/seg_t22/best.pt"):
        assert wide.count(run) == 1
    assert set(wide) == {"runs/seg_w1/init.pt", "runs/seg_t18/best.pt", "runs/seg_t21/best.pt", "runs/seg_t22/best.pt"}
    for init, out in (("runs/seg_t21/best.pt", "runs/seg_t22"), ("runs/seg_t22/best.pt", "runs/seg_t23")):
        t = next(a for a in students if str(a.init) == init)
        assert t.distil_weight == 4 and t.lr == 1e-4 and t.pseudo == ["runs/pseudo/demo_t17.npz"] and str(t.out) == out
    assert defaults.WIDEN_T14_TRIED.split()[3] == "models/torch/segment_synthetic.pt"
    labellings = sorted({c for c in commands if "export.pseudo_label" in c})
    assert len(labellings) == 6
    for cmd in labellings:
        args = pseudo_parser().parse_args(shlex.split(cmd)[3:])
        assert args.frames == defaults.CHOOSE_HALF and args.out.suffix == ".npz"


def test_the_shipped_segmentation_chain_is_t21_from_the_synthetic_fine_tune():
    """`export.defaults train` ends with three self-training rounds (T14, T15, T18), started from the
    synthetic fine-tune's own output (not from a file in the repo), and T18 trained on (T21); each
    round's labels come from the round before's exported student, never from the installed `segment`
    (which changes when a net ships), and `ship` exports the last student."""
    from export import defaults
    from export.pseudo_label import parser as pseudo_parser
    from export.train_segment import parser

    chain = [defaults.shown(c) for c in defaults.SELFTRAIN]
    assert not any("models/torch" in c for c in chain)
    widen = next(c for c in chain if "export.widen" in c)
    assert widen.split()[3] == "runs/segment_cam/best.pt" and "--backbone light2x" in widen
    students = [parser().parse_args(shlex.split(c)[3:]) for c in chain if "export.train_segment" in c]
    assert [a.out.name for a in students] == ["seg_t8", "seg_t14", "seg_t15", "seg_t18", "seg_t21"]
    for a in students[1:]:
        assert a.backbone == "light2x" and a.distil == "runs/segment_cam/best.pt" and a.pseudo_share == 0.1
    assert [str(a.init) for a in students[1:]] == ["runs/seg_w1/init.pt"] * 3 + ["runs/seg_t18/best.pt"]
    t18, t21 = students[-2:]
    assert t18.distil_balance and t18.distil_weight == 2
    # T21 is T18's own recipe from T18's weights: the same labels and hold, another seed
    assert {k: v for k, v in vars(t21).items() if k not in ("init", "out", "seed")} == \
        {k: v for k, v in vars(t18).items() if k not in ("init", "out", "seed")}
    assert chain.index(next(c for c in chain if "--out runs/seg_t18 " in c)) < chain.index(
        next(c for c in chain if "--init runs/seg_t18/best.pt" in c))
    teachers = [pseudo_parser().parse_args(shlex.split(c)[3:]).model for c in chain if "export.pseudo_label" in c]
    assert teachers[1:] == ["runs/seg_t14/cand.onnx", "runs/seg_t15/cand.onnx"]
    exported = [c.split()[-1] for c in chain if "export.onnx_export" in c]
    assert "runs/seg_t14/cand.onnx" in exported and "runs/seg_t15/cand.onnx" in exported
    assert chain.index(next(c for c in chain if c.endswith("runs/seg_t15/cand.onnx"))) < chain.index(
        next(c for c in chain if "demo_t17.npz" in c))
    assert str(students[-1].out) in defaults.EXPORT_SEGMENT
    # the int8 copy is calibrated on real frames the chain labelled, not on a report frame's neighbours
    assert "--int8 --calib-real runs/pseudo/demo_t17.npz" in defaults.EXPORT_SEGMENT
    assert any("--out runs/pseudo/demo_t17.npz" in c for c in chain)
    assert '("segment", "seg_t21")' in defaults._SAVE_TORCH
    # no tried command labels with the installed net: it is not the teacher it was
    assert not any("export.pseudo_label --model segment " in c for cmds in defaults.TRIED.values() for c in cmds)


def test_set_patch_changes_the_metadata_only(tmp_path):
    from export.set_patch import main as set_patch_main
    from reeffield.models import sha256

    from .graphs import segment_graph

    g = segment_graph(tmp_path / "seg.onnx", patch=(1920, 1080))
    before = g.read_bytes()
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"schema": 1, "models": {"seg": {"file": "seg.onnx", "sha256": "x", "bytes": 0,
                                                                     "contract": {}}}}))
    set_patch_main([str(g), "--patch", "5312x2988", "--manifest", str(manifest), "--name", "seg"])
    assert resolve(str(g), "segment").metadata["reeffield.patch"] == [5312, 2988]
    # the same graph: only the metadata's digits differ
    after = g.read_bytes()
    assert len(after) == len(before) and sum(a != b for a, b in zip(after, before)) <= 8
    entry = json.loads(manifest.read_text())["models"]["seg"]
    assert entry["sha256"] == sha256(g) and entry["contract"]["reeffield.patch"] == [5312, 2988]
    assert entry["metadata_command"].endswith("--patch 5312x2988 --manifest " + str(manifest) + " --name seg")


def test_the_recorded_transfer_commands_still_parse():
    """The transfer candidates tried on 2026-12-22 (export.train_transfer), as recorded."""
    from export import defaults
    from export.train_transfer import parser

    for cmd in (defaults.SEGMENT_TRANSFER_T1_TRIED, defaults.SEGMENT_TRANSFER_T2_TRIED):
        args = parser().parse_args(shlex.split(defaults.shown(cmd))[3:])
        assert len(args.dives) == 8 and args.steps == 1200 and args.samples == 3000 and args.real
    assert "--pseudo-rounds 2" in defaults.SEGMENT_TRANSFER_T2_TRIED
    assert "pseudo" not in defaults.SEGMENT_TRANSFER_T1_TRIED


def test_calibration_images_take_even_frames_of_each_source_at_the_net_size(tmp_path):
    from types import SimpleNamespace

    from export.onnx_export import calibration_images

    synth = SimpleNamespace(frames=np.stack([np.full((64, 96, 3), i, np.uint8) for i in range(10)]))
    real = tmp_path / "real.npz"
    np.savez(real, frames=np.stack([np.full((72, 128, 3), 100 + i, np.uint8) for i in range(5)]))
    out = calibration_images([synth], [real], (96, 64), 3)
    assert [x.shape for x in out] == [(1, 64, 96, 3)] * 6 and all(x.flags["C_CONTIGUOUS"] for x in out)
    assert [int(x[0, 0, 0, 0]) for x in out] == [0, 4, 9, 100, 102, 104]  # first, middle, last of each


def test_a_relu_depth_decoder_takes_the_elu_nets_weights_and_leaves_no_elu_in_the_graph(tmp_path):
    """act="relu": the same parameters as the ELU net (so it fine-tunes from the shipped weights), no ELU
    in its exported graph, and export.onnx_export builds the decoder its checkpoint names."""
    from export.onnx_export import load_checkpoint

    torch.manual_seed(0)
    elu, relu = DepthPoseNet(3, "light"), DepthPoseNet(3, "light", act="relu")
    relu.load_state_dict(elu.state_dict())
    assert not any(isinstance(m, torch.nn.ELU) for m in relu.modules())
    assert sum(isinstance(m, torch.nn.ELU) for m in elu.modules()) == 10
    ckpt = tmp_path / "dp.pt"
    torch.save({"model": relu.state_dict(), "step": 1, "meta": {"window": 3, "backbone": "light", "act": "relu"}}, ckpt)
    net, _, _ = load_checkpoint("depthpose", ckpt)
    x = normalise(torch.from_numpy(np.random.default_rng(0).integers(0, 255, (1, 3, 64, 96, 3), dtype=np.uint8)))
    with torch.no_grad():
        assert torch.equal(net(x)[0], relu.eval()(x)[0]) and not torch.allclose(net(x)[0], elu.eval()(x)[0])
    path = tmp_path / "dp.onnx"
    export_graph(DepthPoseWrapper(net), torch.from_numpy(np.zeros((1, 3, 64, 96, 3), np.uint8)), path, "frames",
                 ["depth", "pose", "uncertainty"], {"frames": {0: "batch"}})
    import onnx

    assert "Elu" not in {n.op_type for n in onnx.load(str(path)).graph.node}


def test_depthpose_distillation_is_zero_on_the_teachers_own_answers():
    from export.losses import depthpose_distillation

    torch.manual_seed(0)
    d, u = torch.rand(1, 3, 8, 8) + 0.5, torch.rand(1, 3, 8, 8) + 0.1
    p = axis_angle_to_matrix(torch.tensor([0.01, 0.0, 0.0, 0.05, 0.0, 0.0]).expand(1, 2, 6))
    assert float(depthpose_distillation(d, u, p, d, u, p)) == 0.0
    # depth twice the teacher's: log 2 of L1 in the depth term alone
    assert float(depthpose_distillation(2 * d, u, p, d, u, p)) == pytest.approx(np.log(2.0), rel=1e-5)
    moved = p.clone()
    moved[..., 0, 3] += 0.12  # one of the twelve [R | t] entries, by 12 cm: 10 x 0.12 / 12
    assert float(depthpose_distillation(d, u, moved, d, u, p)) == pytest.approx(0.1, rel=1e-4)


@pytest.mark.parametrize("extra, says", [(["--distil", "none.pt"], "not a file"),
                                         (["--distil-weight", "-1"], "cannot be negative")])
def test_depthpose_training_refuses_a_missing_teacher_and_a_negative_weight(tmp_path, capsys, extra, says):
    from export import train_depthpose

    extra = [str(tmp_path / a) if a.endswith(".pt") else a for a in extra]
    with pytest.raises(SystemExit) as e:
        train_depthpose.main(["--dives", str(tmp_path), "--out", str(tmp_path / "dp"), *extra])
    assert e.value.code == 2 and says in capsys.readouterr().err
