"""export.interpolate: the nets between two checkpoints of one architecture, in weight space."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from export.interpolate import interpolate_states, main  # noqa: E402
from export.nets import SegNet  # noqa: E402


def _net(seed: int) -> SegNet:
    torch.manual_seed(seed)
    net = SegNet(3, "light")
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
                m.num_batches_tracked.fill_(seed)
    return net


def _save(path, net: SegNet, trained_on: list[str], backbone: str = "light"):
    torch.save({"model": net.state_dict(), "step": 9, "meta": {"class_ids": [1, 5, 8], "backbone": backbone,
                                                               "size": [96, 64], "trained_on": trained_on}}, path)


def test_the_ends_are_the_checkpoints_and_the_middle_is_between():
    a, b = _net(1).state_dict(), _net(2).state_dict()
    for alpha, want in ((0.0, a), (1.0, b)):
        got = interpolate_states(a, b, alpha)
        assert all(torch.equal(got[k], want[k]) for k in a if a[k].is_floating_point())
    mid = interpolate_states(a, b, 0.25)
    name = next(k for k in a if k.endswith("running_var"))
    assert torch.allclose(mid[name], 0.75 * a[name] + 0.25 * b[name])
    counter = next(k for k in a if k.endswith("num_batches_tracked"))
    assert int(mid[counter]) == 2  # an integer buffer is the end's, not a fraction of two


def test_other_architectures_are_refused():
    with pytest.raises(ValueError, match="not one architecture"):
        interpolate_states(SegNet(3, "light").state_dict(), SegNet(3, "light2x").state_dict(), 0.5)


def test_the_command_writes_a_runnable_net_with_its_provenance(tmp_path, capsys):
    _save(tmp_path / "a.pt", _net(1), ["dive1000"])
    _save(tmp_path / "b.pt", _net(2), ["dive1100", "demo_input.mp4 frames"])
    out = tmp_path / "mid" / "best.pt"
    main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--alpha", "0.5", "--out", str(out)])
    state = torch.load(out, weights_only=True)
    meta = state["meta"]
    assert meta["interpolated"]["alpha"] == 0.5 and len(meta["interpolated"]["start_sha256"]) == 64
    assert meta["trained_on"] == ["dive1100", "demo_input.mp4 frames", "dive1000"]
    net = SegNet(3, "light")
    net.load_state_dict(state["model"])
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        assert net.eval()(x).shape == (1, 3, 64, 96)
    with pytest.raises(SystemExit, match="--force"):  # not overwritten without --force
        main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--alpha", "0.5", "--out", str(out)])
    with pytest.raises(SystemExit, match="outside 0-1"):
        main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--alpha", "1.5", "--out", str(tmp_path / "x.pt")])
    _save(tmp_path / "w.pt", SegNet(3, "light2x"), [], backbone="light2x")
    with pytest.raises(SystemExit, match="differ in backbone"):
        main([str(tmp_path / "a.pt"), str(tmp_path / "w.pt"), "--alpha", "0.5", "--out", str(tmp_path / "y.pt")])
    assert not (tmp_path / "y.pt").exists()
