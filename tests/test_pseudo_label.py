"""Self-training on real, unlabelled video: class-thresholded pseudo-labels from a teacher run as the
map runs it (export.pseudo_label), and the partial "hard benthos" label the student learns from."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

torch = pytest.importorskip("torch")

from reeffield import classes as C  # noqa: E402
from reeffield.cli import app  # noqa: E402
from reeffield.models import read_manifest  # noqa: E402

runner = CliRunner()
torch.set_num_threads(2)
needs_models = pytest.mark.skipif("segment" not in read_manifest()["models"], reason="no shipped segment model")
NAMES = ["sand", "rubble", "branching alive", "background", "fish"]


def _prob(*columns):
    """(C, 1, N) probabilities from per-pixel columns over NAMES."""
    return np.array(columns, np.float32).T[:, None, :]


def test_pixels_are_labelled_by_the_class_thresholds_not_the_argmax():
    from export.pseudo_label import HARD_GROUP, Thresholds, pseudo_labels

    prob = _prob([0.05, 0.90, 0.05, 0, 0],   # argmax rubble, but p(sand) >= 0.03: sand
                 [0.005, 0.6, 0.39, 0, 0.005],  # p(sand) < 0.01, hard group 0.99: hard
                 [0.02, 0.9, 0.08, 0, 0],   # between the sand thresholds: ignored
                 [0.0, 0.1, 0.0, 0.9, 0],   # background
                 [0.0, 0.2, 0.1, 0.0, 0.7],  # fish, sure of it: fish
                 [0.0, 0.8, 0.12, 0.0, 0.08],  # hard 0.92 but fish 0.08: not taught as hard
                 [0.0, 0.6, 0.2, 0.0, 0.2])  # hard group 0.8: below 0.9, ignored
    labels = pseudo_labels(prob, NAMES, Thresholds())
    assert labels[0].tolist() == [C.SAND, HARD_GROUP, 0, C.BACKGROUND, C.FISH, 0, 0]
    # stricter thresholds take pixels away, never turn one into another class
    strict = pseudo_labels(prob, NAMES, Thresholds(sand_at=0.1, not_sand_below=0.001, others_at=0.8))
    assert strict[0].tolist() == [0, 0, 0, C.BACKGROUND, 0, 0, 0]
    # T9's labels: the non-benthic rules off, hard at 0.5
    t9 = pseudo_labels(prob, NAMES, Thresholds(hard_at=0.5, nonbenthic_below=1.01, others_at=1.01))
    assert t9[0].tolist() == [C.SAND, HARD_GROUP, 0, C.BACKGROUND, 0, HARD_GROUP, HARD_GROUP]


def test_frame_ranges_are_parsed_and_bad_ones_refused():
    from export.pseudo_label import parse_frames

    assert parse_frames("0-3, 10,12-12") == [0, 1, 2, 3, 10, 12]
    with pytest.raises(ValueError, match="not a frame"):
        parse_frames("5-x")


def test_the_partial_loss_is_cross_entropy_on_classes_and_the_groups_log_probability():
    import torch.nn.functional as F

    from export.train_segment import PARTIAL_TARGET, partial_cross_entropy

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 4, 6, generator=g)
    target = torch.randint(0, 5, (2, 4, 6), generator=g)
    target[0, 0, :3] = 255
    weight = torch.rand(5, generator=g) + 0.5
    plain = partial_cross_entropy(logits, target, weight, None)
    assert torch.allclose(plain, F.cross_entropy(logits, target, weight=weight, ignore_index=255))
    # one pixel, labelled "channel 1 or 2": -log(p1 + p2)
    one = torch.full((1, 1, 1), PARTIAL_TARGET)
    lg = logits[:1, :, :1, :1]
    p = lg.softmax(1)[0, :, 0, 0]
    got = partial_cross_entropy(lg, one, weight, torch.tensor([1, 2]))
    assert torch.allclose(got, -torch.log(p[1] + p[2]), atol=1e-6)
    # a group of every channel says nothing: zero loss
    assert float(partial_cross_entropy(lg, one, None, torch.arange(5))) == pytest.approx(0.0, abs=1e-6)


def test_distillation_holds_only_the_synthetic_samples():
    from export.train_segment import distillation

    g = torch.Generator().manual_seed(1)
    student, anchor = torch.randn(3, 4, 2, 2, generator=g), torch.randn(3, 4, 2, 2, generator=g)
    keep = torch.tensor([True, False, True])
    assert float(distillation(anchor, anchor, keep)) == pytest.approx(0.0, abs=1e-6)  # its own answers: nothing
    moved = student.clone()
    moved[1] += 5 * torch.randn(4, 2, 2, generator=g)  # a real sample may go anywhere
    assert float(distillation(moved, anchor, keep)) == pytest.approx(float(distillation(student, anchor, keep)))
    assert float(distillation(student, anchor, keep)) > 0
    assert float(distillation(student, anchor, torch.zeros(3, dtype=torch.bool))) == 0.0


def test_class_balanced_distillation_weighs_each_pixel_by_its_labelled_class():
    """--distil-balance: a pixel of a rare class holds the student as its --balance weight says;
    ignored and group pixels weigh 1; equal weights give the plain mean."""
    from export.train_segment import PARTIAL_TARGET, distillation, label_weights

    g = torch.Generator().manual_seed(2)
    student, anchor = torch.randn(2, 3, 1, 2, generator=g), torch.randn(2, 3, 1, 2, generator=g)
    keep = torch.tensor([True, True])
    weight = torch.tensor([0.5, 1.0, 8.0])
    target = torch.tensor([[[2, 0]], [[255, PARTIAL_TARGET]]])
    w = label_weights(target, weight)
    assert w.tolist() == [[[8.0, 0.5]], [[1.0, 1.0]]]
    plain = distillation(student, anchor, keep)
    assert float(distillation(student, anchor, keep, torch.full((2, 1, 2), 3.0))) == pytest.approx(float(plain))
    # only the rare pixel differs from the anchor: its weight raises the mean over the plain one
    moved = anchor.clone()
    moved[0, :, 0, 0] += torch.tensor([2.0, -1.0, 0.5])
    kl_one = float(distillation(moved, anchor, keep)) * 4  # the plain mean spreads it over four pixels
    assert float(distillation(moved, anchor, keep, w)) == pytest.approx(kl_one * 8.0 / w.sum().item(), rel=1e-5)


def test_pseudo_labelled_frames_keep_the_partial_code_through_augmentation(tmp_path):
    from export.pseudo_label import HARD_GROUP
    from export.train_segment import PARTIAL_TARGET, SYNTH_CLASSES, mixed_loader, pseudo_dataset

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 36, 64, 3), dtype=np.uint8)
    labels = np.zeros((3, 36, 64), np.uint8)
    labels[:, :18] = C.SAND
    labels[:, 18:, :32] = HARD_GROUP
    prov = {"video": "real.mp4", "frames": "0-2", "teacher": "t.onnx", "teacher_sha256": "ab" * 32}
    np.savez(tmp_path / "p.npz", frames=frames, labels=labels, indices=np.arange(3), provenance=json.dumps(prov))
    real, sources = pseudo_dataset([str(tmp_path / "p.npz")], (48, 32), SYNTH_CLASSES, (0.8, 1.2), 0)
    assert "real, pseudo-labelled by t.onnx" in sources[0]
    sand = SYNTH_CLASSES.index(C.SAND)
    for i in range(len(real)):
        t = real[i]["target"].numpy()
        assert set(np.unique(t)) <= {sand, PARTIAL_TARGET, 255} and (t == PARTIAL_TARGET).any()
    # the mixed loader draws the real frames at about their share
    synth = [{"image": torch.zeros(1)}] * 200
    real_ids = [{"image": torch.ones(1)}] * 4
    loader = mixed_loader(synth, real_ids, 0.25, 8)
    batches = list(loader)
    drawn = torch.cat([b["image"][:, 0] for b in batches])
    assert 0.15 < float(drawn.mean()) < 0.35
    assert torch.equal(torch.cat([b["real"] for b in batches]), drawn.bool())  # tagged by where they came from


@needs_models
def test_a_video_is_pseudo_labelled_through_the_maps_path(tmp_path):
    """The shipped net as teacher on a synthetic dive with a lens: the frames come back rectified at
    the asked size, and where the thresholds call sand, the dive's truth mostly is sand."""
    import cv2

    from dataclasses import asdict

    from export.pseudo_label import HARD_GROUP, Teacher, Thresholds, label_video, main
    from reeffield.camera import FrameAdapter
    from reeffield.pipeline import load_camera

    d = tmp_path / "dive"
    r = runner.invoke(app, ["synth", "--out", str(d), "--seed", "4343", "--size", "640x360", "--duration", "2",
                            "--gt-every", "15", "--lens", "hero10"])
    assert r.exit_code == 0, r.output
    gt = sorted(int(p.stem) for p in (d / "gt/labels").glob("*.png"))
    # sand where the teacher is sure of it (T13's thresholds): the defaults were read off another
    # teacher's calibration; what this checks is that the labels land on the pixels they describe
    sure = Thresholds(sand_at=0.5, not_sand_below=0.05)
    data = label_video(Teacher("segment", "hero10-linear-housing"), d / "dive.mp4", gt, (256, 144), sure)
    assert data["frames"].shape == (len(gt), 144, 256, 3) and data["indices"].tolist() == gt
    # the command writes the same labels, with the thresholds it was given in its provenance
    out = tmp_path / "p.npz"
    main(["--model", "segment", "--video", str(d / "dive.mp4"), "--frames", ",".join(map(str, gt)),
          "--size", "256x144", "--out", str(out), "--sand-at", "0.5", "--not-sand-below", "0.05",
          "--nonbenthic-below", "0.2"])
    z = np.load(out)
    prov = json.loads(str(z["provenance"]))
    assert prov["thresholds"] == {**asdict(sure), "nonbenthic_below": 0.2}
    assert z["labels"].shape == data["labels"].shape and not list(tmp_path.glob("*.tmp.npz"))
    adapter = FrameAdapter(load_camera("hero10-linear-housing", 640, 360), (256, 144))
    sand_right = sand_called = 0
    for k, lab in zip(gt, data["labels"]):
        truth = cv2.imread(str(d / f"gt/labels/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        # the truth rectified like the frames (nearest: labels are ids)
        mx, my = adapter.maps if adapter.maps is not None else (None, None)
        rect = cv2.remap(truth, mx, my, cv2.INTER_NEAREST) if mx is not None else truth
        rect = cv2.resize(rect, (256, 144), interpolation=cv2.INTER_NEAREST)
        sand_called += int((lab == C.SAND).sum())
        sand_right += int(((lab == C.SAND) & (rect == C.SAND)).sum())
        assert set(np.unique(lab)) <= {0, C.SAND, HARD_GROUP, C.BACKGROUND, C.FISH, C.TRANSECT_TOOLS, C.TRANSECT_LINE}
    assert sand_called > 0 and sand_right / sand_called > 0.6


def test_training_on_pseudo_labels_with_distillation_records_both_and_refuses_bad_options(tmp_path, capsys):
    from export import train_segment
    from export.pseudo_label import HARD_GROUP
    from reeffield.synth import DiveSpec, write_dive

    dive = tmp_path / "dive"
    write_dive(DiveSpec(seed=2, width=192, height=128, duration_s=1.0, gt_every=3, lens="pinhole", codec="h264"), dive)
    common = ["--dives", str(dive), "--cache", str(tmp_path / "cache"), "--size", "96x64", "--batch", "2",
              "--threads", "2", "--source-size", "192x128"]
    train_segment.main([*common, "--out", str(tmp_path / "base"), "--steps", "1"])
    frames = np.random.default_rng(0).integers(0, 255, (2, 128, 192, 3), dtype=np.uint8)
    labels = np.full((2, 128, 192), HARD_GROUP, np.uint8)
    labels[:, :64] = C.SAND
    prov = {"video": "real.mp4", "frames": "0-1", "teacher": "t.onnx", "teacher_sha256": "cd" * 32}
    np.savez(tmp_path / "p.npz", frames=frames, labels=labels, indices=np.arange(2), provenance=json.dumps(prov))
    base = str(tmp_path / "base" / "best.pt")
    student = [*common, "--init", base, "--pseudo", str(tmp_path / "p.npz"), "--pseudo-share", "0.5",
               "--distil", base]
    train_segment.main([*student, "--out", str(tmp_path / "st"), "--steps", "2"])
    meta = torch.load(tmp_path / "st" / "best.pt", weights_only=False)["meta"]
    assert meta["domain"] == "synthetic+real" and meta["distilled_from"] == base
    train_segment.main([*student, "--balance", "0.5", "--distil-balance", "--out", str(tmp_path / "stb"), "--steps", "1"])
    assert torch.load(tmp_path / "stb" / "best.pt", weights_only=False)["meta"]["config"]["distil_balance"]
    assert any("pseudo-labelled by t.onnx" in t for t in meta["trained_on"])
    for bad, says in ((["--pseudo-share", "1.5"], "fraction"), (["--distil", str(tmp_path / "none.pt")], "not a file"),
                      (["--distil-weight", "-1"], "negative"), (["--distil-balance"], "--balance")):
        with pytest.raises(SystemExit):
            train_segment.main([*student, *bad, "--out", str(tmp_path / "bad"), "--steps", "1"])
        assert says in capsys.readouterr().err and not (tmp_path / "bad").exists()  # refused before any work
