"""Cross-check the trajectory metric against evo (`evo_ape tum gt est -as`); skips without evo.
evo is GPL: it is only ever a test-time peer, never a dependency."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from reeffield import metrics as M
from reeffield.io.trajectory import format_tum

pytestmark = pytest.mark.skipif(shutil.which("evo_ape") is None, reason="evo is not installed")


def test_ate_matches_evo(tmp_path):
    rng = np.random.default_rng(3)
    n = 120
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 12, n)
    gt[:, 1, 3] = np.sin(np.linspace(0, 4, n))
    est = gt.copy()
    est[:, :3, 3] = 0.5 * (gt[:, :3, 3] + 0.05 * rng.standard_normal((n, 3)))  # half scale + noise
    t = np.arange(n) / 10.0
    (tmp_path / "gt.txt").write_text(format_tum(t, gt))
    (tmp_path / "est.txt").write_text(format_tum(t, est))
    out = subprocess.run(["evo_ape", "tum", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "-as"],
                         capture_output=True, text=True, check=True).stdout
    rmse = float(re.search(r"rmse\s+([0-9.eE+-]+)", out).group(1))
    ours = M.trajectory_error(gt, est).ate_rmse
    assert abs(ours - rmse) < 1e-6 * max(1.0, rmse)
