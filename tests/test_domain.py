"""What footage a model learnt from, and the warning a synthetic-only segmentation net gets on real video."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from reeffield.models import ModelInfo
from reeffield.pipeline import domain_warnings


def _info(**meta) -> ModelInfo:
    return ModelInfo(Path("segment.onnx"), "segment", meta, {}, {}, "0" * 64)


@pytest.mark.parametrize("meta,domain", [
    ({"reeffield.trained_on": "synthetic reef dives (reeffield synth, seeds dive1000)"}, "synthetic"),
    ({"reeffield.trained_on": "Coralscapes (EPFL-ECEO SegFormer)"}, "real"),
    ({"reeffield.trained_on": "synthetic reef dives (...); demo_input.mp4 (unlabelled: style)"}, "synthetic+real"),
    ({"reeffield.trained_on": "synthetic reef dives", "reeffield.domain": "real"}, "real"),  # the key wins
    ({}, "real"),
])
def test_the_domain_is_read_from_the_metadata(meta, domain):
    assert _info(**meta).domain == domain


def test_a_synthetic_only_net_on_real_video_is_warned_about():
    synthetic = _info(**{"reeffield.trained_on": "synthetic reef dives"})
    real_video = SimpleNamespace(camera="HERO10 Black")
    rendered = SimpleNamespace(camera="HERO10 Black (reeffield synth)")
    [w] = domain_warnings(synthetic, real_video)
    assert "synthetic dives only" in w and "export.adapt" in w and "models add" in w
    assert domain_warnings(synthetic, rendered) == []
    assert domain_warnings(synthetic, SimpleNamespace(camera=None)) != []  # no telemetry: a real video
    assert domain_warnings(_info(**{"reeffield.domain": "synthetic+real"}), real_video) == []
