"""bench/experiments: each one-off measurement docs/decisions.md quotes still imports and parses its
arguments (they are not rerun by CI: they need rendered dives and minutes each)."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import pytest

import bench.experiments as experiments
from reeffield.errors import InputError

NAMES = sorted(m.name for m in pkgutil.iter_modules(experiments.__path__) if m.name != "common")


def test_every_experiment_is_listed_in_the_package_docstring():
    assert NAMES, "no experiments found"
    for name in NAMES:
        assert f"python -m bench.experiments.{name}" in experiments.__doc__, name


@pytest.mark.parametrize("name", NAMES)
def test_experiment_parses_help_without_torch(name, capsys):
    before = "torch" in sys.modules
    module = importlib.import_module(f"bench.experiments.{name}")
    with pytest.raises(SystemExit) as done:
        module.main(["--help"])
    assert done.value.code == 0
    assert "usage:" in capsys.readouterr().out
    # importing an experiment or asking its usage must not pull torch in (hires imports it in main)
    if not before:
        assert "torch" not in sys.modules


@pytest.mark.parametrize("name", ["gtpath", "fullvote", "stages"])
def test_experiment_rejects_a_missing_dive(name, tmp_path):
    module = importlib.import_module(f"bench.experiments.{name}")
    with pytest.raises(InputError, match="scene.json not found"):
        module.main([str(tmp_path / "no_such_dive")])
