"""export.widen: a trained segmentation net embedded in a wider encoder computes the same logits, and
the new channels can still learn."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from export.nets import SegNet  # noqa: E402
from export.widen import embed_weights, main, widen  # noqa: E402

torch.set_num_threads(2)


def _trained_like(n_classes: int = 4) -> SegNet:
    """A light net with non-trivial weights and BatchNorm statistics (as a trained one has)."""
    torch.manual_seed(3)
    net = SegNet(n_classes, "light")
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
    return net.eval()


def test_the_wide_net_computes_the_narrow_ones_logits():
    narrow = _trained_like()
    torch.manual_seed(0)
    wide = SegNet(4, "light2x")
    assert sum(p.numel() for p in wide.parameters()) > 1.5 * sum(p.numel() for p in narrow.parameters())
    embed_weights(narrow, wide)
    wide.eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(wide(x), narrow(x), atol=1e-5)
        # the new channels are alive (their own random weights), they just feed nothing old yet
        f0 = wide.encoder(x)[0]
        assert f0[:, 16:].abs().sum() > 0


def test_a_plain_copy_without_the_zeroed_weights_would_not_be_the_same_net():
    """The check above can fail: the new inputs' weights into old channels are what must be zero."""
    narrow = _trained_like()
    wide = SegNet(4, "light2x")
    embed_weights(narrow, wide)
    with torch.no_grad():
        wide.encoder.layer1[0].conv1.weight[:24, 16:] = 0.1
    wide.eval()
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        assert not torch.allclose(wide(x), narrow(x), atol=1e-3)


def test_the_zeroed_weights_get_gradients_so_training_can_use_the_new_channels():
    narrow = _trained_like()
    wide = SegNet(4, "light2x")
    embed_weights(narrow, wide)
    wide.train()
    loss = wide(torch.randn(2, 3, 64, 96)).logsumexp(1).mean()
    loss.backward()
    g = wide.encoder.layer1[0].conv1.weight.grad
    assert g[:24, 16:].abs().sum() > 0


def test_a_net_that_does_not_fit_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        embed_weights(SegNet(4, "light2x"), SegNet(4, "light"))
    with pytest.raises(ValueError, match="not the same architecture"):
        embed_weights(SegNet(4, "light"), SegNet(4, "resnet18"))


def test_the_command_writes_a_checkpoint_with_its_provenance(tmp_path):
    narrow = _trained_like(3)
    src = tmp_path / "seg.pt"
    torch.save({"model": narrow.state_dict(), "step": 5,
                "meta": {"class_ids": [1, 5, 8], "backbone": "light", "act": "relu", "size": [96, 64],
                         "trained_on": ["dive1000"]}}, src)
    out = tmp_path / "wide.pt"
    main([str(src), "--backbone", "light2x", "--out", str(out)])
    state = torch.load(out, weights_only=True)
    assert state["meta"]["backbone"] == "light2x" and state["meta"]["trained_on"] == ["dive1000"]
    assert state["meta"]["widened_from"]["backbone"] == "light"
    assert state["meta"]["widened_from"]["max_logit_diff"] < 1e-4
    wide = SegNet(3, "light2x")
    wide.load_state_dict(state["model"])
    with pytest.raises(SystemExit):  # exists: not replaced without --force
        main([str(src), "--backbone", "light2x", "--out", str(out)])
    with pytest.raises(SystemExit):
        main([str(src), "--backbone", "nope", "--out", str(tmp_path / "x.pt"), "--force"])
    _, diff = widen(src, "light2x")
    assert diff < 1e-4


def test_a_widening_that_changes_the_logits_is_not_written(tmp_path, monkeypatch):
    import export.widen as W

    src = tmp_path / "seg.pt"
    torch.save({"model": _trained_like(3).state_dict(), "step": 5,
                "meta": {"class_ids": [1, 5, 8], "backbone": "light", "size": [96, 64]}}, src)

    def copy_without_zeroing(narrow, wide):  # the old channels would read the new ones
        with torch.no_grad():
            for name, big in wide.state_dict().items():
                old = narrow.state_dict()[name]
                big[tuple(slice(0, s) for s in old.shape)] = old

    monkeypatch.setattr(W, "embed_weights", copy_without_zeroing)
    out = tmp_path / "wide.pt"
    with pytest.raises(SystemExit, match="logits differ"):
        W.main([str(src), "--backbone", "light2x", "--out", str(out)])
    assert not out.exists()


def test_a_file_that_is_not_a_segment_checkpoint_gets_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "weights.pt"
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(SystemExit):
        main([str(bad), "--backbone", "light2x", "--out", str(tmp_path / "w.pt")])
    assert "not a segment checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "w.pt").exists()


def test_a_run_started_from_the_widened_checkpoint_records_what_it_holds(tmp_path):
    from export.training import load_init

    src = tmp_path / "seg.pt"
    torch.save({"model": _trained_like(3).state_dict(), "step": 5,
                "meta": {"class_ids": [1, 5, 8], "backbone": "light", "size": [96, 64],
                         "trained_on": ["dive1000"]}}, src)
    out = tmp_path / "wide.pt"
    main([str(src), "--backbone", "light2x", "--out", str(out)])
    meta = {"trained_on": ["demo.mp4 frames"]}
    load_init(SegNet(3, "light2x"), out, meta)
    assert meta["init"]["widened_from"]["checkpoint"] == str(src)
    assert meta["trained_on"] == ["dive1000", "demo.mp4 frames"]
    plain = {}
    load_init(SegNet(3, "light"), src, plain)
    assert "widened_from" not in plain["init"]
