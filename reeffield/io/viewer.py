"""A 3D view of the cloud inside the one-file report: a small WebGL viewer written here (no
library, nothing fetched), the points embedded in the page.

The cloud is subsampled to at most ``max_points`` (uniformly, streamed from the PLY, the same
sample on every run) so that a browser takes it; positions are quantised to 16 bits of the cloud's
box (a 100 m transect: 1.5 mm steps). Orbit with the left button, pan with the right button (or
shift), zoom with the wheel; colour by RGB, class, height or confidence; classes toggled on and off.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from ..classes import ClassTable
from ..config import VIEW_POINTS as MAX_POINTS
from .ply import VERTEX, ply_chunks, read_header


def cloud_sample(ply_path: Path, max_points: int = MAX_POINTS, seed: int = 0) -> dict:
    """At most ``max_points`` points of the cloud, each kept with the same probability:
    xyz (n, 3) f8, rgb (n, 3) u1, label (n,) u1, confidence (n,) f4."""
    _, n, _ = read_header(ply_path)
    keep = min(1.0, max_points / max(n, 1))
    rng = np.random.default_rng(seed)
    parts = []
    for v in ply_chunks(ply_path):
        v = v[rng.random(len(v)) < keep] if keep < 1.0 else v
        parts.append(v)
    v = np.concatenate(parts) if parts else np.zeros(0, VERTEX)
    if len(v) > max_points:  # the draw overshot: drop the excess at random, not the dive's end
        v = v[np.sort(rng.choice(len(v), max_points, replace=False))]
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    ok = np.isfinite(xyz).all(1)
    return {"xyz": xyz[ok], "rgb": np.stack([v["red"], v["green"], v["blue"]], 1)[ok],
            "label": np.asarray(v["scalar_class"])[ok], "confidence": np.asarray(v["scalar_confidence"])[ok]}


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def viewer_payload(sample: dict, table: ClassTable, units: str) -> dict:
    """The JSON the page's script reads: quantised positions, colours, classes, confidence (u1)."""
    xyz = sample["xyz"]
    lo = xyz.min(0) if len(xyz) else np.zeros(3)
    span = np.maximum(xyz.max(0) - lo, 1e-9) if len(xyz) else np.ones(3)
    q = np.round((xyz - lo) / span * 65535).astype("<u2") if len(xyz) else np.zeros((0, 3), "<u2")
    present = sorted(set(np.unique(sample["label"]).tolist()))
    classes = [{"id": c.id, "name": c.name, "color": [int(x) for x in c.color]} for c in table if c.id in present]
    return {"n": int(len(xyz)), "lo": lo.tolist(), "span": span.tolist(), "units": units,
            "pos": _b64(q), "rgb": _b64(sample["rgb"].astype(np.uint8)), "cls": _b64(sample["label"].astype(np.uint8)),
            "conf": _b64(np.clip(np.round(sample["confidence"] * 255), 0, 255).astype(np.uint8)), "classes": classes}


def viewer_html(payload: dict) -> str:
    """The 3D view's HTML: a canvas, its controls and the script, with the points inline."""
    toggles = "".join(
        f'<label class="v3c"><input type="checkbox" checked data-cls="{c["id"]}">'
        f'<span style="background:rgb({c["color"][0]},{c["color"][1]},{c["color"][2]})"></span>'
        f'{html.escape(c["name"])}</label>' for c in payload["classes"])
    data = json.dumps(payload, separators=(",", ":"))
    return f"""<style>{_CSS}</style>
<div id="view3d" data-drawn="0">
<canvas id="v3canvas" width="1200" height="640" style="width:100%;max-width:1200px;background:#10202a;cursor:grab"></canvas>
<div class="v3bar">colour: <select id="v3mode"><option value="rgb">RGB</option><option value="cls">class</option>
<option value="height">height</option><option value="conf">confidence</option></select>
point size <input id="v3size" type="range" min="1" max="8" value="2">
<button id="v3reset" type="button">reset view</button>
<span id="v3info"></span></div>
<div class="v3classes">{toggles}</div>
<p class="v3help">Drag to orbit, right-drag or shift-drag to pan, wheel to zoom. {payload['n']:,} points
(a uniform sample of the cloud), lengths in {html.escape(payload['units'])}.</p>
</div>
<script id="v3data" type="application/json">{data}</script>
<script>{_SCRIPT}</script>"""


def viewer_page(payload: dict, title: str) -> str:
    """The 3D view alone, as one offline page (``reeffield view``)."""
    return (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8"><title>reeffield view: {html.escape(title)}'
            '</title>\n<style>body { font-family: system-ui, sans-serif; margin: 1.5em; }</style></head><body>'
            f"<h1>{html.escape(title)}</h1>\n{viewer_html(payload)}\n</body></html>\n")


_CSS = (".v3bar, .v3classes { margin: .4em 0; font-size: .9em; } .v3c { display: inline-block; margin-right: 1em; } "
        ".v3c span { display: inline-block; width: .9em; height: .9em; border: 1px solid #333; margin: 0 .3em; "
        "vertical-align: middle; } .v3help { font-size: .85em; color: #555; }")

# the viewer: WebGL 1, one draw call; colours recomputed on the CPU when the mode or a toggle changes
_SCRIPT = r"""
(function () {
  const D = JSON.parse(document.getElementById('v3data').textContent);
  const root = document.getElementById('view3d'), canvas = document.getElementById('v3canvas');
  const gl = canvas.getContext('webgl', {preserveDrawingBuffer: true, antialias: false});
  const info = document.getElementById('v3info');
  if (!gl) { info.textContent = 'this browser has no WebGL: the 3D view is off'; return; }
  const raw = s => { const b = atob(s), a = new Uint8Array(b.length); for (let i = 0; i < b.length; i++) a[i] = b.charCodeAt(i); return a; };
  const pos16 = new Uint16Array(raw(D.pos).buffer), rgb = raw(D.rgb), cls = raw(D.cls), conf = raw(D.conf), n = D.n;
  // metric positions, centred on the cloud
  const P = new Float32Array(3 * n), c0 = [0, 1, 2].map(k => D.lo[k] + D.span[k] / 2);
  for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) P[3 * i + k] = D.lo[k] + pos16[3 * i + k] / 65535 * D.span[k] - c0[k];
  const radius = Math.max(D.span[0], D.span[1], D.span[2]) / 2 || 1;
  const lut = {}; D.classes.forEach(c => lut[c.id] = c.color);
  const visible = new Set(D.classes.map(c => c.id));
  const ramp = t => {  // a viridis-like ramp, t in [0, 1]
    const s = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
    const x = Math.min(Math.max(t, 0), 1) * 4, i = Math.min(3, Math.floor(x)), f = x - i;
    return s[i].map((v, k) => v + (s[i + 1][k] - v) * f);
  };
  let zlo = Infinity, zhi = -Infinity;
  for (let i = 0; i < n; i++) { const z = P[3 * i + 2]; if (z < zlo) zlo = z; if (z > zhi) zhi = z; }
  const vs = 'attribute vec3 p; attribute vec3 c; uniform mat4 m; uniform float s; varying vec3 vc;' +
             'void main(){ gl_Position = m * vec4(p, 1.0); gl_PointSize = s; vc = c; }';
  const fs = 'precision mediump float; varying vec3 vc; void main(){ gl_FragColor = vec4(vc, 1.0); }';
  const shader = (type, src) => { const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s; };
  const prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER, vs)); gl.attachShader(prog, shader(gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(prog); gl.useProgram(prog);
  const pbuf = gl.createBuffer(), cbuf = gl.createBuffer();
  let count = 0;
  function upload() {
    const mode = document.getElementById('v3mode').value;
    const p = new Float32Array(3 * n), c = new Uint8Array(3 * n);
    let m = 0;
    for (let i = 0; i < n; i++) {
      if (!visible.has(cls[i])) continue;
      p[3 * m] = P[3 * i]; p[3 * m + 1] = P[3 * i + 1]; p[3 * m + 2] = P[3 * i + 2];
      let col;
      if (mode === 'rgb') col = [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]];
      else if (mode === 'cls') col = lut[cls[i]] || [128, 128, 128];
      else if (mode === 'height') col = ramp((P[3 * i + 2] - zlo) / Math.max(zhi - zlo, 1e-9));
      else col = ramp(conf[i] / 255);
      c[3 * m] = col[0]; c[3 * m + 1] = col[1]; c[3 * m + 2] = col[2];
      m++;
    }
    count = m;
    gl.bindBuffer(gl.ARRAY_BUFFER, pbuf); gl.bufferData(gl.ARRAY_BUFFER, p.subarray(0, 3 * m), gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, cbuf); gl.bufferData(gl.ARRAY_BUFFER, c.subarray(0, 3 * m), gl.STATIC_DRAW);
    info.textContent = ' ' + m.toLocaleString() + ' points shown';
    draw();
  }
  // camera: orbit (yaw, pitch) around a target, at a distance
  let yaw = -0.6, pitch = 0.9, dist = 2.6 * radius, target = [0, 0, 0];
  const reset = () => { yaw = -0.6; pitch = 0.9; dist = 2.6 * radius; target = [0, 0, 0]; };
  function matrix() {
    const a = canvas.width / canvas.height, f = 1 / Math.tan(0.4), near = dist / 100, far = dist * 10;
    const e = [target[0] + dist * Math.cos(pitch) * Math.cos(yaw), target[1] + dist * Math.cos(pitch) * Math.sin(yaw),
               target[2] + dist * Math.sin(pitch)];
    const sub = (u, v) => [u[0] - v[0], u[1] - v[1], u[2] - v[2]];
    const cross = (u, v) => [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    const norm = u => { const l = Math.hypot(u[0], u[1], u[2]) || 1; return [u[0] / l, u[1] / l, u[2] / l]; };
    const dot = (u, v) => u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    const z = norm(sub(e, target)), x = norm(cross([0, 0, 1], z)), y = cross(z, x);
    const V = [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0, -dot(x, e), -dot(y, e), -dot(z, e), 1];
    const Pm = [f / a, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
    const M = new Float32Array(16);  // column-major Pm * V
    for (let col = 0; col < 4; col++) for (let row = 0; row < 4; row++) {
      let s = 0; for (let k = 0; k < 4; k++) s += Pm[k * 4 + row] * V[col * 4 + k]; M[col * 4 + row] = s;
    }
    return {M, x, y};
  }
  function draw() {
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.063, 0.125, 0.165, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const {M} = matrix();
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, 'm'), false, M);
    gl.uniform1f(gl.getUniformLocation(prog, 's'), +document.getElementById('v3size').value);
    const pl = gl.getAttribLocation(prog, 'p'), cl = gl.getAttribLocation(prog, 'c');
    gl.bindBuffer(gl.ARRAY_BUFFER, pbuf); gl.enableVertexAttribArray(pl); gl.vertexAttribPointer(pl, 3, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, cbuf); gl.enableVertexAttribArray(cl); gl.vertexAttribPointer(cl, 3, gl.UNSIGNED_BYTE, true, 0, 0);
    gl.drawArrays(gl.POINTS, 0, count);
    root.dataset.drawn = String(count);
  }
  let drag = null;
  canvas.addEventListener('contextmenu', e => e.preventDefault());
  canvas.addEventListener('mousedown', e => { drag = {x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey}; });
  window.addEventListener('mouseup', () => { drag = null; });
  window.addEventListener('mousemove', e => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const {x, y} = matrix(), k = dist / canvas.clientHeight;
      for (let i = 0; i < 3; i++) target[i] += (-dx * x[i] + dy * y[i]) * k;
    } else { yaw -= dx * 0.008; pitch = Math.min(1.55, Math.max(-1.55, pitch + dy * 0.008)); }
    draw();
  });
  canvas.addEventListener('wheel', e => { e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); draw(); }, {passive: false});
  document.getElementById('v3mode').addEventListener('change', upload);
  document.getElementById('v3size').addEventListener('input', draw);
  document.getElementById('v3reset').addEventListener('click', () => { reset(); draw(); });
  document.querySelectorAll('#view3d input[data-cls]').forEach(b => b.addEventListener('change', () => {
    const id = +b.dataset.cls; if (b.checked) visible.add(id); else visible.delete(id); upload();
  }));
  upload();
})();
"""
