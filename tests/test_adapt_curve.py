"""bench.adapt_curve's folds: the points a net is adapted on never come from the frames it is scored on."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")

from bench.adapt_curve import FRAMES, SPLITS, fold_points  # noqa: E402
from bench.real_points import SPLIT  # noqa: E402
from reeffield.points import PointLabel  # noqa: E402


def _points():
    return [PointLabel(source=f, x=10 * i, y=10 * i, label="sand") for f in FRAMES for i in range(30)]


def test_the_choose_report_split_adapts_on_choose_frames_and_scores_report_frames():
    folds, sizes, _ = SPLITS["choose-report"]
    assert folds == [set(SPLIT["report"])] and None in sizes
    pts = _points()
    every = fold_points(pts, folds[0], len(pts), seed=0)
    assert {p.source for p in every} == set(SPLIT["choose"]) and len(every) == 150
    some = fold_points(pts, folds[0], 25, seed=1)
    assert len(some) == 25 and {p.source for p in some} <= set(SPLIT["choose"])
    assert [(p.source, p.x) for p in some] != [(p.source, p.x) for p in fold_points(pts, folds[0], 25, seed=101)]


def test_the_pair_folds_cover_every_frame_once():
    folds, _, _ = SPLITS["pairs"]
    assert sorted(f for fold in folds for f in fold) == sorted(FRAMES)
    for fold in folds:
        assert not {p.source for p in fold_points(_points(), fold, 200, seed=0)} & fold
