"""export.class_offsets: per-class logit offsets, fitted on labelled pixels and folded into a net's head."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.class_offsets import accuracies, fit_offsets, sample_log_probs, with_offsets  # noqa: E402
from export.nets import SegNet  # noqa: E402
from reeffield.models import read_manifest  # noqa: E402


def _scores(n: int, C: int, shift: np.ndarray, seed: int = 0):
    """Noisy log-scores of n pixels whose truth is uniform over C classes, each class's score moved by
    ``shift`` (a classifier whose boundaries moved)."""
    rng = np.random.default_rng(seed)
    truth = rng.integers(0, C, n)
    scores = rng.normal(0.0, 1.0, (n, C))
    scores[np.arange(n), truth] += 2.0
    return (scores + shift).astype(np.float32), truth


def test_a_moved_boundary_is_moved_back():
    shift = np.array([0.0, -1.5, 0.0, 0.8])
    logp, truth = _scores(40_000, 4, shift)
    offsets, history = fit_offsets(logp, truth)
    # the fitted offsets undo the shift up to a common constant (which changes no argmax)
    assert np.allclose(offsets - offsets.mean(), -(shift - shift.mean()), atol=0.2), offsets
    assert history[-1] > history[0] + 0.05 and history == sorted(history)
    unbiased, truth2 = _scores(40_000, 4, np.zeros(4), seed=1)
    before = sum(accuracies(unbiased.argmax(1), truth2, 4))
    after = sum(accuracies((unbiased + offsets).argmax(1), truth2, 4))
    assert after < before  # fitted to the shifted classifier, they are no use to an unshifted one


def test_nothing_to_fix_keeps_zero_offsets():
    logp, truth = _scores(5_000, 3, np.zeros(3))
    logp[:, :] = np.eye(3)[truth] * 5.0  # every pixel right already: no offset does strictly better
    offsets, history = fit_offsets(logp, truth)
    assert np.all(offsets == 0.0) and history == [2.0]


def test_mean_class_accuracy_counts_only_classes_present():
    pred, truth = np.array([0, 0, 2, 2]), np.array([0, 0, 2, 1])
    pixel, mean_class = accuracies(pred, truth, 4)
    assert pixel == 0.75 and mean_class == pytest.approx((1.0 + 0.0 + 1.0) / 3)


def test_the_offsets_land_on_the_logits_and_nowhere_else():
    torch.manual_seed(0)
    net = SegNet(3, "light").eval()
    state = {"model": net.state_dict(), "meta": {"class_ids": [1, 5, 8], "trained_on": ["dive1000"]}}
    offsets = np.array([0.5, -0.25, 0.0])
    out = with_offsets(state, offsets, {"offsets": offsets.tolist(), "dives": ["dive2100"]})
    shifted = SegNet(3, "light").eval()
    shifted.load_state_dict(out["model"])
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        diff = shifted(x) - net(x)
    assert torch.allclose(diff, torch.tensor(offsets, dtype=diff.dtype)[None, :, None, None], atol=1e-5)
    assert out["meta"]["class_offsets"]["dives"] == ["dive2100"] and "class_offsets" not in state["meta"]
    assert out["meta"]["trained_on"] == ["dive1000", "class offsets fitted on labelled synthetic validation dives dive2100"]
    with pytest.raises(ValueError, match="2 offsets for a head of 3"):
        with_offsets(state, offsets[:2], {})


@pytest.mark.skipif("segment" not in read_manifest()["models"], reason="no shipped segment model")
def test_the_sample_scores_as_the_pixel_metric_does(tmp_path):
    from typer.testing import CliRunner

    from reeffield.cli import app
    from reeffield.evaluate import evaluate_segmentation

    dive = tmp_path / "dive"
    r = CliRunner().invoke(app, ["synth", "--out", str(dive), "--seed", "4344", "--size", "320x180", "--duration", "1",
                                 "--gt-every", "15", "--lens", "hero10"])
    assert r.exit_code == 0, r.output
    # every labelled pixel: the sample's accuracies are the pixel metric's, through the same path
    logp, truth = sample_log_probs("segment", [dive], every=1, per_frame=10**7)
    pixels = evaluate_segmentation("segment", [dive], every=1, flip=True)
    pixel, mean_class = accuracies(logp.argmax(1), truth, logp.shape[1])
    assert pixel == pytest.approx(pixels["pixel_accuracy"], abs=1e-4)
    assert mean_class == pytest.approx(pixels["mean_class_accuracy"], abs=1e-4)
    assert np.allclose(np.exp(logp).sum(1), 1.0, atol=1e-3)


def test_the_command_refuses_an_existing_output_and_a_file_that_is_no_checkpoint(tmp_path):
    from export.class_offsets import main

    out = tmp_path / "best.pt"
    out.write_bytes(b"kept")
    with pytest.raises(SystemExit, match="exists; add --force"):
        main([str(tmp_path / "in.pt"), "--graph", "segment", "--dives", str(tmp_path), "--out", str(out)])
    assert out.read_bytes() == b"kept"
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(SystemExit, match="not a segment checkpoint"):
        main([str(tmp_path / "list.pt"), "--graph", "segment", "--dives", str(tmp_path), "--out", str(tmp_path / "o.pt")])
    assert not (tmp_path / "o.pt").exists()
