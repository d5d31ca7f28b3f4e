"""Map a default synthetic dive with the shipped models and keep what a scientist sees:
docs/example.ortho.png, docs/example.report.html and a screenshot docs/example.report.png
(headless Chromium, when installed).

    python docs/make_report_figure.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DOCS = Path(__file__).parent


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = lambda *a: subprocess.run([sys.executable, "-m", "reeffield.cli", *a], check=True)  # noqa: E731
        run("synth", "--out", str(tmp / "dive"), "--seed", "0", "--size", "1280x720", "--duration", "30",
            "--gt-every", "30")
        # a thinned 3D view keeps the example small enough to keep in the repository
        run("map", str(tmp / "dive/dive.mp4"), "--out", str(tmp / "reef.ply"), "--markers", "0.15",
            "--view-points", "20000")
        shutil.copy(tmp / "reef.ortho.png", DOCS / "example.ortho.png")
        shutil.copy(tmp / "reef.report.html", DOCS / "example.report.html")
        subprocess.run([sys.executable, "-m", "reeffield.cli", "eval", "--gt", str(tmp / "dive"), "--map",
                        str(tmp / "reef.ply")], check=True)
        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        if chromium:
            subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                            "--disable-background-networking", "--disable-component-update", "--disable-sync",
                            f"--user-data-dir={tmp / 'profile'}", f"--screenshot={DOCS / 'example.report.png'}",
                            "--window-size=1300,2200", (DOCS / "example.report.html").resolve().as_uri()],
                           check=True, capture_output=True, timeout=120)
    print("wrote docs/example.ortho.png, docs/example.report.html" + (", docs/example.report.png" if chromium else ""))


if __name__ == "__main__":
    main()
