"""The pictures of docs/gis.md: a map's report with its 3D view, as headless Chromium draws it, and
its orthomosaic GeoTIFF as GDAL reads it (gdal_translate to PNG), beside the 5 cm ortho grid.

    reeffield map ../shared/data/reef/demo_input.mp4 --out data/real_map/reef.ply
    python docs/make_gis_figures.py data/real_map

Needs Debian's chromium and gdal-bin. Writes docs/report_3d.png and docs/mosaic_gdal.png.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

DOCS = Path(__file__).parent


def main(folder: Path) -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    with tempfile.TemporaryDirectory() as tmp:
        shot = Path(tmp) / "shot.png"
        subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                        f"--user-data-dir={tmp}/profile", f"--screenshot={shot}", "--window-size=1300,1150",
                        (folder / "reef.report.html").resolve().as_uri()], check=True, capture_output=True, timeout=180)
        cv2.imwrite(str(DOCS / "report_3d.png"), cv2.imread(str(shot)))
        panels = []
        for name in ("reef.mosaic.tif", "reef.ortho.tif"):
            png = Path(tmp) / (name + ".png")
            # GDAL reads the GeoTIFF (georeferencing, alpha) and draws it at 900 px wide
            subprocess.run(["gdal_translate", "-q", "-of", "PNG", "-outsize", "900", "0", "-r",
                            "average" if "mosaic" in name else "nearest", str(folder / name), str(png)], check=True)
            img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            rgb, alpha = img[..., :3].astype(float), img[..., 3:4] / 255.0
            panels.append((rgb * alpha + 255 * (1 - alpha)).astype(np.uint8))  # on white where there is no map
        h = max(p.shape[0] for p in panels)
        panels = [np.pad(p, ((0, h - p.shape[0]), (0, 10), (0, 0)), constant_values=255) for p in panels]
        cv2.imwrite(str(DOCS / "mosaic_gdal.png"), np.concatenate(panels, 1))
    info = subprocess.run(["gdalinfo", str(folder / "reef.mosaic.tif")], capture_output=True, text=True).stdout
    print("\n".join(info.splitlines()[:12]))
    print(f"wrote {DOCS / 'report_3d.png'} and {DOCS / 'mosaic_gdal.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
