"""lab/experiments: each one-off measurement docs/decisions.md quotes still imports and parses its
arguments (they are not rerun by CI: they need rendered dives and minutes each)."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import pytest

import lab.experiments as experiments
from reeffield.errors import InputError

NAMES = sorted(m.name for m in pkgutil.iter_modules(experiments.__path__) if m.name != "common")


def test_every_experiment_is_listed_in_the_package_docstring():
    assert NAMES, "no experiments found"
    for name in NAMES:
        assert f"python -m lab.experiments.{name}" in experiments.__doc__, name


@pytest.mark.parametrize("name", NAMES)
def test_experiment_parses_help_without_torch(name, capsys):
    before = "torch" in sys.modules
    module = importlib.import_module(f"lab.experiments.{name}")
    with pytest.raises(SystemExit) as done:
        module.main(["--help"])
    assert done.value.code == 0
    assert "usage:" in capsys.readouterr().out
    # importing an experiment or asking its usage must not pull torch in (hires imports it in main)
    if not before:
        assert "torch" not in sys.modules


@pytest.mark.parametrize("name", ["gtpath", "fullvote", "stages", "depth_blend"])
def test_experiment_rejects_a_missing_dive(name, tmp_path):
    module = importlib.import_module(f"lab.experiments.{name}")
    with pytest.raises(InputError, match="scene.json not found"):
        module.main([str(tmp_path / "no_such_dive")])


def test_depth_blend_keeps_the_networks_error_to_the_power_alpha():
    """depth_blend's oracle: alpha 1 is the network's depth, 0 the truth, 0.5 halves the log error;
    pixels without a network depth keep the truth."""
    import numpy as np

    from lab.experiments.depth_blend import blended

    true = np.array([[2.0, 4.0], [3.0, 0.0]], np.float32)
    net = np.array([[2.42, 3.0], [0.0, 5.0]], np.float32)
    np.testing.assert_allclose(blended(true, net, 1.0), [[2.42, 3.0], [3.0, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(blended(true, net, 0.0), true, rtol=1e-6)
    half = blended(true, net, 0.5)
    np.testing.assert_allclose(np.log(half[0] / true[0]), 0.5 * np.log(net[0] / true[0]), rtol=1e-5)
    assert half[1, 0] == 3.0 and half[1, 1] == 0.0


def test_adabn_takes_the_batchnorm_statistics_of_the_frames_it_is_given():
    torch = pytest.importorskip("torch")
    import numpy as np

    from lab.experiments.adabn import adapt_batchnorm
    from export.nets import SegNet, normalise

    net = SegNet(3, "light")
    frames = np.random.default_rng(0).integers(0, 120, (8, 64, 96, 3), dtype=np.uint8)
    assert adapt_batchnorm(net, frames, batch=4, flip=False) == 8
    assert not net.training
    # the first BatchNorm's running mean is the mean of its input over the frames (two equal batches)
    with torch.no_grad():
        expected = net.encoder.conv1(normalise(torch.from_numpy(frames))).mean((0, 2, 3))
    assert torch.allclose(net.encoder.bn1.running_mean, expected, atol=1e-4)
    with pytest.raises(ValueError, match="no BatchNorm"):
        adapt_batchnorm(torch.nn.Conv2d(3, 3, 1), frames)


def test_colour_transfer_maps_a_dives_statistics_onto_the_reference():
    """Per-dive colour transfer: CIELAB round-trips sRGB, a dive mapped onto its own statistics is
    itself, and onto another's takes that one's mean and spread (up to uint8 rounding and clipping)."""
    torch = pytest.importorskip("torch")
    import numpy as np

    from lab.experiments.colour_transfer import colour_statistics, from_space, to_space, transfer_wrapper

    rng = np.random.default_rng(0)
    frames = rng.integers(40, 200, (4, 24, 32, 3), dtype=np.uint8)
    lab = to_space(torch.from_numpy(frames.astype(np.float64)), "lab")
    assert torch.allclose(from_space(lab, "lab"), torch.from_numpy(frames.astype(np.float64)), atol=1e-6)
    assert float(lab[..., 0].min()) >= 0 and float(lab[..., 0].max()) <= 100
    for space in ("rgb", "lab"):
        own = colour_statistics(frames, space)
        same = transfer_wrapper(torch.nn.Identity(), space, own, own)(torch.from_numpy(frames)).numpy()
        assert np.abs(same.astype(int) - frames).max() <= 1
        bluer = np.clip(frames * np.array([0.5, 0.9, 1.1]) + [0, 10, 20], 0, 255).astype(np.uint8)
        moved = transfer_wrapper(torch.nn.Identity(), space, colour_statistics(bluer, space), own)
        mean, std = colour_statistics(moved(torch.from_numpy(bluer)).numpy(), space)
        np.testing.assert_allclose(mean, own[0], atol=1.5)
        np.testing.assert_allclose(std, own[1], rtol=0.08)
