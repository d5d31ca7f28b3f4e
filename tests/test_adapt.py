"""Site adaptation (python -m export.adapt): a net fine-tuned on point labels learns them, keeps the
contract, and records where it came from."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export import adapt as A  # noqa: E402
from export.nets import SegNet  # noqa: E402
from export.onnx_export import SegmentWrapper, export_graph, segment_metadata, set_metadata  # noqa: E402
from reeffield import points as P  # noqa: E402
from reeffield.config import SegmentConfig  # noqa: E402
from reeffield.models import resolve  # noqa: E402
from tests.graphs import pinhole_json  # noqa: E402

torch.set_num_threads(2)


def _two_tone_clip(path, W=96, H=64, frames=12):
    """Left half sandy (bright, smooth), right half dark and textured; the net below has never seen it."""
    import cv2

    rng = np.random.default_rng(0)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (W, H))
    for _ in range(frames):
        img = np.zeros((H, W, 3), np.uint8)
        img[:, : W // 2] = (200, 190, 150)
        img[:, W // 2:] = rng.integers(0, 90, (H, W - W // 2, 3))
        w.write(img)
    w.release()
    return path


@pytest.fixture
def base(tmp_path):
    torch.manual_seed(0)
    net = SegNet(2, "light").eval()
    with torch.no_grad():  # a net that reads everything as sand, as the shipped one read nothing as sand
        net.decoder.head.bias.copy_(torch.tensor([4.0, -4.0]))
    meta = {"class_ids": [5, 12], "size": [96, 64], "backbone": "light", "act": "relu", "trained_on": ["dive1"]}
    onnx = tmp_path / "base.onnx"
    x = np.zeros((1, 64, 96, 3), np.uint8)
    export_graph(SegmentWrapper(net).eval(), torch.from_numpy(x), onnx, "image", ["probs"],
                 {"image": {0: "batch"}, "probs": {0: "batch"}})
    set_metadata(onnx, segment_metadata(meta, "synthetic reef dives (test)", (96, 64), 0.1))
    ckpt = tmp_path / "base.pt"
    torch.save({"model": net.state_dict(), "meta": meta, "step": 0}, ckpt)
    return onnx, ckpt


def test_adapting_on_points_learns_them_and_keeps_the_contract(tmp_path, base, monkeypatch):
    onnx, ckpt = base
    video = _two_tone_clip(tmp_path / "site.mp4")
    cam = pinhole_json(tmp_path / "cam.json")
    rng = np.random.default_rng(1)
    rows = []
    for frame in (2, 5, 8):
        for _ in range(20):
            x, y = int(rng.integers(4, 92)), int(rng.integers(4, 60))
            if abs(x - 48) > 4:
                rows.append([frame, x, y, "sand" if x < 48 else "hard_other", 2])
    pts = tmp_path / "pts.csv"
    with open(pts, "w", newline="") as f:
        csv.writer(f).writerows([["frame", "x", "y", "label", "confidence"], *rows])
    cfg = SegmentConfig(flip=False)
    points = P.read_points(pts)
    before = P.score(P.predict_points(points, str(onnx), cfg, str(cam), video)[0], ["sand", "unknown hard substrate"])
    out = tmp_path / "adapted.onnx"
    A.main(["--points", str(pts), "--video", str(video), "--base", str(onnx), "--init", str(ckpt), "--camera", str(cam),
            "--steps", "120", "--lr", "3e-3", "--out", str(out)])
    after = P.score(P.predict_points(points, str(out), cfg, str(cam), video)[0], ["sand", "unknown hard substrate"])
    assert after.sand_vs_hard()["accuracy"] > 0.9 > before.sand_vs_hard()["accuracy"]
    info = resolve(str(out), "segment")  # passes the contract, same classes and patch as the base
    assert list(info.classes.ids) == [5, 12] and info.metadata["reeffield.patch"] == [96, 64]
    prov = info.metadata["reeffield.adapted_from"]
    assert prov["points"] == len(rows) and prov["frames"] == [2, 5, 8] and prov["base_sha256"] == resolve(str(onnx)).sha256
    assert info.domain == "synthetic+real" and "point labels" in info.trained_on
    # its int8 copy: written beside it, installed with it, run by a CPU map of the installed name
    from reeffield.models import add_model, session_graph

    q = tmp_path / "adapted.int8.onnx"
    assert q.exists() and resolve(str(q), "segment").metadata == info.metadata
    monkeypatch.setenv("REEFFIELD_USER_MODELS", str(tmp_path / "user"))
    entry = add_model(out, "site")
    assert entry["int8"]["kept"] and entry["int8"]["file"] == "site.int8.onnx"
    graph, precision = session_graph(resolve("site", "segment"), "cpu", int8=True)
    assert precision == "int8" and graph == tmp_path / "user" / "site.int8.onnx"
    said = P.score(P.predict_points(points, "site", cfg, str(cam), video)[0], ["sand", "unknown hard substrate"])
    assert said.sand_vs_hard()["accuracy"] > 0.9
    with pytest.raises(SystemExit, match="exists"):
        A.main(["--points", str(pts), "--video", str(video), "--base", str(onnx), "--init", str(ckpt), "--out", str(out)])


def test_a_coarse_label_allows_every_class_of_its_group():
    names = ["sand", "rubble", "branching alive", "fish"]
    targets = {"hard_other": P.resolve_label("hard_other", {}), "branching alive": P.resolve_label("branching alive", {})}
    pt = P.PointLabel(0, 1, 1, "hard_other")
    coords, masks = A.target_masks([[(1.0, 1.0, pt), (2.0, 2.0, P.PointLabel(0, 2, 2, "branching alive"))]], targets, names)
    assert masks[0].tolist() == [[False, True, False, False], [False, False, True, False]]
    assert json.dumps(coords[0].tolist()) == "[[1.0, 1.0], [2.0, 2.0]]"


def test_an_int8_copy_that_disagrees_is_not_kept(tmp_path, base):
    onnx, _ = base
    images = np.random.default_rng(0).integers(0, 255, (3, 64, 96, 3), dtype=np.uint8)
    kept, agree = A.write_int8_copy(onnx, images, min_agreement=0.0)
    assert kept == tmp_path / "base.int8.onnx" and kept.exists() and 0.0 < agree <= 1.0
    assert resolve(str(kept), "segment").metadata == resolve(str(onnx), "segment").metadata
    kept.unlink()
    dropped, same = A.write_int8_copy(onnx, images, min_agreement=1.01)  # no copy can agree that well
    assert dropped is None and same == agree and not (tmp_path / "base.int8.onnx").exists()
