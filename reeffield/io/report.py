"""What a scientist looks at on the boat: the ortho map picture and a one-file HTML report.

reef.ortho.png — three panels of the gravity-aligned map: colour, class (with a legend), height.
reef.report.html — self-contained (images inlined as base64, charts as inline SVG, the 3D view's
points and script inline): what the map is (dive, date, models, units), a 3D view, the cover chart
by class and by group, the maps, run facts and warnings. Nothing is fetched from the network.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np

from ..classes import ClassTable
from ..cover import CoverRow, group_cover
from ..ortho import OrthoGrid
from .atomic import atomic_path


def _upsample(img: np.ndarray, target_w: int) -> np.ndarray:
    h, w = img.shape[:2]
    f = max(1, int(target_w // max(w, 1)))
    return cv2.resize(img, (w * f, h * f), interpolation=cv2.INTER_NEAREST) if f > 1 else img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((26, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], 0)


def _legend(ids, table: ClassTable, width: int) -> np.ndarray:
    ids = [i for i in ids if i in table.ids]
    cols = max(1, width // 230)
    rows = (len(ids) + cols - 1) // cols
    img = np.full((rows * 20 + 8, width, 3), 255, np.uint8)
    for k, cid in enumerate(ids):
        c = table.by_id(cid)
        x = 8 + (k % cols) * (width // cols)
        y = 5 + (k // cols) * 20
        cv2.rectangle(img, (x, y), (x + 14, y + 13), tuple(int(v) for v in c.color), -1)
        cv2.rectangle(img, (x, y), (x + 14, y + 13), (0, 0, 0), 1)
        cv2.putText(img, c.name, (x + 20, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _colour_bar(lo: float, hi: float, units: str, width: int) -> np.ndarray:
    """The height panel's scale: the colour ramp from ``lo`` to ``hi`` with five labelled ticks."""
    bar_w, left = min(600, width - 40), 20
    img = np.full((44, width, 3), 255, np.uint8)
    ramp = cv2.applyColorMap(np.linspace(0, 255, bar_w).astype(np.uint8)[None], cv2.COLORMAP_VIRIDIS)[0, :, ::-1]
    img[6:20, left:left + bar_w] = ramp[None]
    cv2.rectangle(img, (left, 6), (left + bar_w - 1, 19), (0, 0, 0), 1)
    for k in range(5):
        x = left + int(round(k * (bar_w - 1) / 4))
        cv2.line(img, (x, 20), (x, 24), (0, 0, 0), 1)
        text = f"{lo + (hi - lo) * k / 4:.2f}"
        cv2.putText(img, text, (max(0, x - 14), 37), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, units, (left + bar_w + 10, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def ortho_panels(grid: OrthoGrid, table: ClassTable, units: str) -> np.ndarray:
    """RGB, class and height panels stacked vertically, north (+y) up, as an RGB image."""
    occ = grid.occupied
    flip = lambda a: a[::-1]  # row 0 is the lowest y: put +y at the top
    rgb = grid.rgb.copy()
    rgb[~occ] = 255
    cls = table.color_lut()[grid.label]
    cls[~occ] = 255
    h = grid.height
    if np.isfinite(h).any():
        lo, hi = np.nanpercentile(h, [2, 98])
        norm = np.clip((h - lo) / max(hi - lo, 1e-9), 0, 1)
    else:
        lo = hi = 0.0
        norm = np.zeros_like(h)
    hc = cv2.applyColorMap((255 * np.nan_to_num(norm)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[:, :, ::-1].copy()
    hc[~occ] = 255
    width = 1200
    panels = [_upsample(flip(p), width) for p in (rgb, cls, hc)]
    W = max(p.shape[1] for p in panels)
    panels = [np.pad(p, ((0, 0), (0, W - p.shape[1]), (0, 0)), constant_values=255) for p in panels]
    span = f"{grid.shape[1] * grid.cell:.2f} x {grid.shape[0] * grid.cell:.2f} {units}, cell {grid.cell:.3g}"
    out = [_label(panels[0], f"ortho colour ({span}); +y up"), _label(panels[1], "benthic class"),
           _legend(sorted(set(np.unique(grid.label[occ]).tolist())), table, W),
           _label(panels[2], f"height (+z up, {units}; 2nd-98th percentile)"), _colour_bar(lo, hi, units, W)]
    return np.concatenate(out, 0)


def _text(value) -> str:
    """HTML-escaped, with control characters (from a file name or corrupt telemetry) dropped."""
    return html.escape("".join(c for c in str(value) if c.isprintable() or c in " \t"))


def write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def _bar_svg(items: list[tuple[str, float, str]], width: int = 640) -> str:
    """A horizontal bar chart: (label, percent, #rrggbb)."""
    row = 22
    h = row * len(items) + 10
    label_w = 230
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{h}" role="img">']
    for k, (name, pct, color) in enumerate(items):
        y = 5 + k * row
        w = max(0.0, (width - label_w - 70) * pct / 100.0)
        parts.append(f'<text x="{label_w - 6}" y="{y + 14}" text-anchor="end" font-size="13">{html.escape(name)}</text>')
        parts.append(f'<rect x="{label_w}" y="{y + 2}" width="{w:.1f}" height="15" fill="{color}" stroke="#333" '
                     f'stroke-width="0.5"/>')
        parts.append(f'<text x="{label_w + w + 6:.1f}" y="{y + 14}" font-size="13">{pct:.1f}%</text>')
    parts.append("</svg>")
    return "".join(parts)


GROUP_COLORS = {"hard coral alive": "#ec9615", "bleached coral": "#f5ecd9", "dead coral": "#86561a",
                "algae": "#7da37d", "abiotic": "#c2b280", "seagrass": "#7dde7d", "other fauna": "#00c8c8"}


def report_html(ortho_png: bytes, rows: list[CoverRow], table: ClassTable, facts: dict, warnings: list[str],
                area_units: str, heading: dict | None = None, view3d: str = "") -> str:
    """The one-file report. ``heading``: what the top of the page says the map is (dive, date, models,
    units: a name -> text dict); ``view3d``: the 3D view's HTML (:func:`reeffield.io.viewer.viewer_html`)."""
    img = base64.b64encode(ortho_png).decode("ascii")
    by_class = sorted(rows, key=lambda r: -r.percent)
    chart = _bar_svg([(r.name, r.percent, table.by_id(r.id).hex) for r in by_class])
    groups = group_cover(rows)
    gchart = _bar_svg([(g, p, GROUP_COLORS.get(g, "#888")) for g, p in groups.items()])
    table_rows = "".join(f"<tr><td>{r.id}</td><td>{html.escape(r.name)}</td><td>{html.escape(r.group)}</td>"
                         f"<td>{r.cells}</td><td>{r.area:.3f}</td><td>{r.percent:.2f}</td></tr>" for r in by_class)
    fact_rows = "".join(f"<tr><th>{_text(k)}</th><td>{_text(v)}</td></tr>" for k, v in facts.items())
    warn = "".join(f"<li>{_text(w)}</li>" for w in warnings) or "<li>none</li>"
    heading = heading or {}
    title = " — ".join(_text(heading[k]) for k in ("dive", "date") if heading.get(k))
    sub = "".join(f"<tr><th>{_text(k)}</th><td>{_text(v)}</td></tr>" for k, v in heading.items())
    view = f"<h2>3D view</h2>{view3d}" if view3d else ""
    n_warn = f' <a href="#warnings">({len(warnings)} warning{"s" if len(warnings) != 1 else ""})</a>' if warnings else ""
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>reeffield report{": " + title if title else ""}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 1300px; }}
h1 {{ font-size: 1.5em; }} h2 {{ font-size: 1.15em; margin-top: 1.6em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: left; }}
.warn li {{ color: #8a5a00; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
.cols {{ display: flex; gap: 2em; flex-wrap: wrap; }}
table.head th {{ background: #f3f6f8; }} .note {{ font-size: .85em; color: #555; }}
</style></head><body>
<h1>Benthic map and cover{": " + title if title else ""}</h1>
<table class="head">{sub}</table>{n_warn}
{view}
<div class="cols"><div><h2>Cover by class</h2>{chart}</div><div><h2>Cover by group</h2>{gchart}</div></div>
<h2>Ortho map</h2><img alt="ortho map: colour, class, height" src="data:image/png;base64,{img}">
<h2>Cover table</h2>
<p class="note">Cover of the whole mapped area: every occupied ortho cell, each cell's class by its points' vote
(reef.cover.csv). A fixed corridor's cover, such as a synthetic dive's gt/cover.csv, covers another area:
compare the two with <code>reeffield eval</code>, which crops the map to the corridor first.</p>
<table><tr><th>id</th><th>class</th><th>group</th><th>cells</th><th>area ({html.escape(area_units)})</th><th>%</th></tr>
{table_rows}</table>
<h2>Run</h2><table>{fact_rows}</table>
<h2 id="warnings">Warnings</h2><ul class="warn">{warn}</ul>
</body></html>
"""
