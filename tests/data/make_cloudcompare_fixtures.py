"""Write tests/data/grid.reeffield.ply (a 1 m x 1 m patch of reef in reeffield's PLY layout: 20 x 20
points 5 cm apart, sand on the left half, branching alive coral on the right quarter nearest y = 0,
rubble on the last quarter) and, when CloudCompare is installed (Debian: apt install cloudcompare
xvfb), the same cloud opened and saved again by it, binary and ASCII:

    python tests/data/make_cloudcompare_fixtures.py

The files are committed: the tests read CloudCompare's own output without needing it installed.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np

from reeffield import __version__
from reeffield.classes import CORALSCAPES
from reeffield.io.ply import VERTEX, header

HERE = Path(__file__).parent
SAND, BRANCHING_ALIVE, RUBBLE = 5, 22, 18


def grid() -> np.ndarray:
    u, v = np.meshgrid(np.arange(20), np.arange(20), indexing="ij")
    rec = np.zeros(400, VERTEX)
    rec["x"], rec["y"] = (0.025 + 0.05 * u).ravel(), (0.025 + 0.05 * v).ravel()
    rec["z"] = 0.01 * np.sin(u + v).ravel()
    cls = np.where(u < 10, SAND, np.where(v < 10, BRANCHING_ALIVE, RUBBLE)).ravel()
    rec["scalar_class"] = cls
    for c in (SAND, BRANCHING_ALIVE, RUBBLE):
        rgb = CORALSCAPES.by_id(c).color
        rec["red"][cls == c], rec["green"][cls == c], rec["blue"][cls == c] = rgb
    rec["scalar_confidence"] = 0.5 + 0.5 * ((u * 7 + v * 3) % 10).ravel() / 10
    return rec


def main() -> None:
    rec = grid()
    table = CORALSCAPES.subset([SAND, BRANCHING_ALIVE, RUBBLE])
    src = HERE / "grid.reeffield.ply"
    src.write_bytes(header(len(rec), "metres", __version__, table) + rec.tobytes())
    cc = shutil.which("CloudCompare")
    if cc is None:
        print("CloudCompare is not installed: only grid.reeffield.ply written")
        return
    for fmt, name in (("BINARY_LE", "grid.cloudcompare.ply"), ("ASCII", "grid.cloudcompare_ascii.ply")):
        subprocess.run(["xvfb-run", "-a", cc, "-SILENT", "-O", str(src), "-C_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT",
                        fmt, "-SAVE_CLOUDS", "FILE", str(HERE / name)], check=True, capture_output=True)
        print("wrote", name)


if __name__ == "__main__":
    main()
