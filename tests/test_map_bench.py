"""bench.map_bench: how a side-by-side row names the models it ran; a run's wall and CPU seconds."""

from __future__ import annotations

import sys

from bench.map_bench import model_label, timed_run

RUN = {"models": {"segment": {"precision": "int8"}}}


def test_a_row_names_the_model_its_runs_differ_in():
    # segmentation nets side by side: the net and the graph the CPU ran
    assert model_label(RUN, ("segment", "depthpose"), ["segment", "x.onnx"], ["depthpose"]) == "segment (int8)"
    # depth-pose nets side by side: a file by its path, the segmentation net left out
    assert model_label(RUN, ("segment", "runs/dp/cand.onnx"), ["segment"], ["depthpose", "runs/dp/cand.onnx"]) == \
        "depth runs/dp/cand.onnx"
    # both vary: both named
    assert model_label(RUN, ("a.onnx", "depthpose"), ["a.onnx", "segment"], ["depthpose", "b.onnx"]) == \
        "a.onnx (int8), depth depthpose"


def test_timed_run_tells_cpu_from_wall():
    # a child that sleeps takes wall time and almost no CPU; one that computes takes both
    wall, cpu = timed_run([sys.executable, "-c", "import time; time.sleep(0.6)"])
    assert wall >= 0.6 and cpu < 0.5
    wall, cpu = timed_run([sys.executable, "-c", "x = sum(i * i for i in range(3_000_000))"])
    assert cpu > 0.1 and cpu <= wall * 2.5
