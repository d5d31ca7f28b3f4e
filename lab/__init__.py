"""The lab: the research harness, oracles and one-off experiments behind docs/decisions.md.

It builds on the package's own stages (``reeffield.pipeline.inputs_for``, ``reeffield.fusion``) and
on bench's helpers; nothing in ``reeffield``, ``export`` or ``bench`` imports it. Its tables go to
``lab/results/`` (written by the command under each heading); bench/RESULTS.md holds the
side-by-side tables against peers.

    python -m lab.cover_sources      where the cover error comes from (segmentation or geometry)
    python -m lab.depth_oracles      what perfect poses or a perfect depth would buy the cover
    python -m lab.depth_sweep        the plane-sweep depth refinement, one setting at a time
    python -m lab.range_stretch      a depth network bent far from its range
    python -m lab.render_ab          a renderer change, A against B
    python -m lab.experiments.NAME   the one-off experiments (each module's docstring says what)
"""

from pathlib import Path

RESULTS = Path(__file__).parent / "results"
