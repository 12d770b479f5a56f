"""A self-contained HTML page to look at models, their fusion and their cameras (`photoreg view`).

The page needs no network and no GPU driver beyond what a browser's WebGL gives (software WebGL, e.g.
SwiftShader, works): the Gaussians are drawn as depth-sorted, alpha-blended round splats (centre, colour
0.5 + SH_C0 f_dc, opacity sigmoid(logit), a screen size from the Gaussian's largest scale), not the full
anisotropic 3DGS rasteriser: it is for seeing where the models sit after registration, not for judging
image quality. Each layer (every model in the first model's frame, the fused model when given) and the
cameras can be toggled; drag to orbit, wheel to zoom, shift-drag (or right-drag) to pan.

The page's URL hash picks the visible layers (``#layers=0,2``, ``#cameras=0``), so a headless browser can
take a screenshot of one layer; the body's ``data-drawn`` attribute says how many splats the last frame
drew and ``data-webgl`` which context it got.
"""

from __future__ import annotations

import base64
import html
import json
import math

import numpy as np
import torch

from .io._codec import SH_C0, numpy32

__all__ = ["viewer_html", "layer_arrays"]

_PALETTE = [(230, 80, 60), (60, 160, 230), (90, 200, 90), (230, 190, 50), (180, 100, 220), (240, 140, 40)]


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def layer_arrays(model, max_points: int) -> dict:
    """Positions (float32 x3), colours (uint8 RGBA) and sizes (float32, world units) of at most
    `max_points` Gaussians of `model`, the most opaque first."""
    n = len(model)
    means = numpy32(model.means)
    alpha = 1.0 / (1.0 + np.exp(-np.clip(numpy32(model.opacity_logits).astype(np.float64), -30, 30)))
    keep = np.isfinite(means).all(1) & np.isfinite(alpha)
    idx = np.flatnonzero(keep)
    if len(idx) > max_points:
        idx = idx[np.argsort(-alpha[idx], kind="stable")[:max_points]]
        idx.sort()
    rgb = np.clip(0.5 + SH_C0 * numpy32(model.sh[:, 0, :])[idx], 0, 1)
    col = np.concatenate([rgb, alpha[idx, None]], 1)
    col = np.nan_to_num(col, nan=0.0)
    size = np.exp(np.clip(numpy32(model.log_scales)[idx].max(1), -20, 5)).astype(np.float32)
    return {"n": int(len(idx)), "total": int(n), "pos": _b64(means[idx].astype("<f4")),
            "col": _b64(np.round(col * 255).astype(np.uint8)), "size": _b64(size.astype("<f4")),
            "centroid": means[idx].mean(0).tolist() if len(idx) else [0.0, 0.0, 0.0]}


def _frustum_lines(cameras, depth: float) -> np.ndarray:
    """Line segments (P, 2, 3) drawing each camera as a pyramid of height `depth` along its view axis."""
    segs = []
    for c in cameras:
        R = c.R_c2w.double().numpy()
        o = c.center.double().numpy()
        corners = []
        for u, v in ((0, 0), (c.width, 0), (c.width, c.height), (0, c.height)):
            d = np.array([(u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0])
            corners.append(o + depth * (R @ d))
        for k in range(4):
            segs.append((o, corners[k]))
            segs.append((corners[k], corners[(k + 1) % 4]))
        segs.append((corners[0] + 0.0, corners[0] + 0.35 * depth * (R @ np.array([0.0, -1.0, 0.0]))))  # "up" tick
    return np.array(segs, dtype=np.float64).reshape(-1, 2, 3)


def viewer_html(layers: list[tuple[str, object]], cameras: list[tuple[str, list]] | None = None, *,
                title: str = "photoreg view", max_points: int = 200_000) -> str:
    """The page for `layers` [(name, GaussianModel), ...] (already in one frame) and `cameras`
    [(name, [Camera, ...]), ...] (in that frame)."""
    cameras = cameras or []
    per_layer = max(1, max_points // max(1, len(layers)))
    data_layers = []
    allpts = []
    for k, (name, model) in enumerate(layers):
        d = layer_arrays(model, per_layer)
        d["name"] = name
        d["tint"] = list(_PALETTE[k % len(_PALETTE)])
        data_layers.append(d)
        m = numpy32(model.means)
        allpts.append(m[np.isfinite(m).all(1)])
    pts = np.concatenate(allpts) if allpts else np.zeros((0, 3), np.float32)
    if len(pts):
        lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
    else:
        lo, hi = np.zeros(3), np.ones(3)
    centre = (lo + hi) / 2
    radius = float(max(np.linalg.norm(hi - lo) / 2, 1e-6))
    all_cams = [c for _, cams in cameras for c in cams]
    up = np.array([0.0, -1.0, 0.0])  # photoreg's frame: OpenCV axes, y down
    if all_cams:
        ups = np.stack([-c.R_c2w.double().numpy()[:, 1] for c in all_cams])
        if np.linalg.norm(ups.mean(0)) > 1e-6:
            up = ups.mean(0) / np.linalg.norm(ups.mean(0))
    data_cams = []
    for k, (name, cams) in enumerate(cameras):
        segs = _frustum_lines(cams, 0.08 * radius).astype("<f4")
        data_cams.append({"name": name, "n": int(len(cams)), "lines": _b64(segs), "count": int(segs.shape[0] * 2),
                          "tint": list(_PALETTE[k % len(_PALETTE)])})
    eye = None
    if all_cams:
        eye = all_cams[0].center.double().numpy().tolist()
    doc = {"layers": data_layers, "cameras": data_cams, "centre": centre.tolist(), "radius": radius,
           "up": up.tolist(), "eye": eye}
    payload = json.dumps(doc, separators=(",", ":"))
    return _PAGE.replace("%TITLE%", html.escape(title)).replace("%DATA%", payload.replace("</", "<\\/"))


_PAGE = r"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>%TITLE%</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
html,body{margin:0;height:100%;background:#15171c;color:#ddd;font:13px/1.4 system-ui,sans-serif;overflow:hidden}
#c{position:absolute;inset:0;width:100%;height:100%;display:block;cursor:grab}
#ui{position:absolute;top:8px;left:8px;background:rgba(20,22,28,.85);padding:8px 10px;border-radius:6px;max-width:40%}
#ui h1{font-size:14px;margin:0 0 6px}#ui label{display:block;white-space:nowrap}
#ui .sw{display:inline-block;width:10px;height:10px;margin:0 4px 0 2px;border-radius:2px}
#msg{color:#f88}#hint{color:#999;margin-top:6px}
</style></head>
<body data-drawn="0" data-webgl="none">
<canvas id="c"></canvas>
<div id="ui"><h1>%TITLE%</h1><div id="layers"></div><div id="cams"></div>
<label><input type="checkbox" id="tint"> colour by layer</label>
<div id="msg"></div><div id="hint">drag: orbit &middot; wheel: zoom &middot; shift/right-drag: pan</div></div>
<script type="application/json" id="data">%DATA%</script>
<script>
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
const cv = document.getElementById("c");
function b64(s, T) { const bin = atob(s); const u = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) u[i] = bin.charCodeAt(i); return new T(u.buffer); }
const hash = new URLSearchParams(location.hash.slice(1));
const pick = (key, n) => { if (!hash.has(key)) return null; const s = new Set(hash.get(key).split(",").filter(x => x !== "").map(Number));
  return Array.from({length: n}, (_, i) => s.has(i)); };
const showL = pick("layers", D.layers.length) || D.layers.map(() => true);
const showC = pick("cameras", D.cameras.length) || D.cameras.map(() => true);
const L = D.layers.map(l => ({name: l.name, n: l.n, total: l.total, tint: l.tint, pos: b64(l.pos, Float32Array),
  col: b64(l.col, Uint8Array), size: b64(l.size, Float32Array)}));
const C = D.cameras.map(c => ({name: c.name, n: c.n, tint: c.tint, lines: b64(c.lines, Float32Array), count: c.count}));
function toggles(el, items, show, label) { items.forEach((it, i) => { const lab = document.createElement("label");
  lab.innerHTML = `<input type="checkbox" ${show[i] ? "checked" : ""}><span class="sw" style="background:rgb(${it.tint})"></span>` +
    label(it); lab.firstChild.onchange = e => { show[i] = e.target.checked; rebuild(); }; el.appendChild(lab); }); }
toggles(document.getElementById("layers"), L, showL, l => `${l.name} (${l.n.toLocaleString()}${l.n < l.total ? " of " + l.total.toLocaleString() : ""})`);
toggles(document.getElementById("cams"), C, showC, c => `cameras: ${c.name} (${c.n})`);
let byLayer = false;
document.getElementById("tint").onchange = e => { byLayer = e.target.checked; rebuild(); };

let gl = cv.getContext("webgl2", {preserveDrawingBuffer: true, antialias: false, alpha: false});
let gl2 = !!gl;
if (!gl) gl = cv.getContext("webgl", {preserveDrawingBuffer: true, antialias: false, alpha: false});
document.body.dataset.webgl = gl ? (gl2 ? "webgl2" : "webgl1") : "none";
if (!gl) { document.getElementById("msg").textContent = "WebGL is not available in this browser."; throw new Error("no WebGL"); }
if (!gl2 && !gl.getExtension("OES_element_index_uint")) document.getElementById("msg").textContent = "large models need OES_element_index_uint";
function prog(vs, fs) { const p = gl.createProgram();
  for (const [t, s] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) { const sh = gl.createShader(t); gl.shaderSource(sh, s); gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(sh)); gl.attachShader(p, sh); }
  gl.linkProgram(p); if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p)); return p; }
const splat = prog(`attribute vec3 p; attribute vec4 c; attribute float s; uniform mat4 V, P; uniform float F, maxPx; varying vec4 vc;
  void main(){ vec4 q = V * vec4(p, 1.0); gl_Position = P * q; float z = max(-q.z, 1e-6);
    gl_PointSize = clamp(2.0 * 2.5 * s * F / z, 1.5, maxPx); vc = c; }`,
  `precision mediump float; varying vec4 vc; void main(){ vec2 d = gl_PointCoord * 2.0 - 1.0; float r2 = dot(d, d);
    if (r2 > 1.0) discard; float a = vc.a * exp(-3.125 * r2); gl_FragColor = vec4(vc.rgb * a, a); }`);
const line = prog(`attribute vec3 p; uniform mat4 V, P; void main(){ gl_Position = P * V * vec4(p, 1.0); }`,
  `precision mediump float; uniform vec3 col; void main(){ gl_FragColor = vec4(col, 1.0); }`);
const buf = {p: gl.createBuffer(), c: gl.createBuffer(), s: gl.createBuffer(), i: gl.createBuffer(), l: gl.createBuffer()};
let P3 = new Float32Array(0), N = 0, order = new Uint32Array(0);
function rebuild() {
  N = 0; L.forEach((l, i) => { if (showL[i]) N += l.n; });
  P3 = new Float32Array(N * 3); const col = new Uint8Array(N * 4), sz = new Float32Array(N); let o = 0;
  L.forEach((l, i) => { if (!showL[i]) return; P3.set(l.pos, o * 3); sz.set(l.size, o);
    if (byLayer) { for (let k = 0; k < l.n; k++) { col.set(l.tint, (o + k) * 4); col[(o + k) * 4 + 3] = l.col[k * 4 + 3]; } }
    else col.set(l.col, o * 4); o += l.n; });
  gl.bindBuffer(gl.ARRAY_BUFFER, buf.p); gl.bufferData(gl.ARRAY_BUFFER, P3, gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, buf.c); gl.bufferData(gl.ARRAY_BUFFER, col, gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, buf.s); gl.bufferData(gl.ARRAY_BUFFER, sz, gl.STATIC_DRAW);
  order = new Uint32Array(N); for (let i = 0; i < N; i++) order[i] = i; sorted = null; draw();
}
// camera: orbit about a target
const v3 = {sub: (a, b) => [a[0]-b[0], a[1]-b[1], a[2]-b[2]], add: (a, b) => [a[0]+b[0], a[1]+b[1], a[2]+b[2]],
  mul: (a, s) => [a[0]*s, a[1]*s, a[2]*s], dot: (a, b) => a[0]*b[0] + a[1]*b[1] + a[2]*b[2],
  cross: (a, b) => [a[1]*b[2]-a[2]*b[1], a[2]*b[0]-a[0]*b[2], a[0]*b[1]-a[1]*b[0]],
  norm: a => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0]/n, a[1]/n, a[2]/n]; }};
const up = v3.norm(D.up); let target = D.centre.slice(); let dist = D.radius * 2.5;
let ref = v3.norm(Math.abs(up[0]) < 0.9 ? v3.cross(up, [1, 0, 0]) : v3.cross(up, [0, 1, 0]));
let yaw = 0.6, pitch = 0.35;
if (D.eye) { const d = v3.sub(D.eye, target); dist = Math.max(Math.hypot(...d), 1e-6); const n = v3.norm(d);
  pitch = Math.asin(Math.max(-0.99, Math.min(0.99, v3.dot(n, up)))); const h = v3.norm(v3.sub(n, v3.mul(up, v3.dot(n, up))));
  const side = v3.cross(up, ref); yaw = Math.atan2(v3.dot(h, side), v3.dot(h, ref)); }
function eyePos() { const side = v3.cross(up, ref);
  const h = v3.add(v3.mul(ref, Math.cos(yaw)), v3.mul(side, Math.sin(yaw)));
  return v3.add(target, v3.mul(v3.add(v3.mul(h, Math.cos(pitch)), v3.mul(up, Math.sin(pitch))), dist)); }
function viewMat(e) { const f = v3.norm(v3.sub(target, e)); const s = v3.norm(v3.cross(f, up)); const u = v3.cross(s, f);
  return new Float32Array([s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0,
    -v3.dot(s, e), -v3.dot(u, e), v3.dot(f, e), 1]); }
function projMat(fy, aspect, n, f) { const t = 1 / Math.tan(fy / 2);
  return new Float32Array([t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (f + n) / (n - f), -1, 0, 0, 2 * f * n / (n - f), 0]); }
let sorted = null;
function sortBack(V) { // back to front along the view axis
  const z = new Float32Array(N); for (let i = 0; i < N; i++) z[i] = V[2] * P3[3*i] + V[6] * P3[3*i+1] + V[10] * P3[3*i+2];
  order.sort((a, b) => z[a] - z[b]); gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buf.i); gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, order, gl.DYNAMIC_DRAW); }
function draw() {
  const dpr = Math.min(window.devicePixelRatio || 1, 2); const w = Math.max(1, Math.round(cv.clientWidth * dpr)), h = Math.max(1, Math.round(cv.clientHeight * dpr));
  if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
  gl.viewport(0, 0, w, h); gl.clearColor(0.08, 0.09, 0.11, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  const e = eyePos(), V = viewMat(e), fov = 50 * Math.PI / 180, P = projMat(fov, w / h, dist * 0.01, dist * 20 + D.radius * 4);
  const key = yaw + "," + pitch + "," + dist + "," + target;
  if (sorted !== key) { sortBack(V); sorted = key; }
  gl.disable(gl.DEPTH_TEST); gl.enable(gl.BLEND); gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
  gl.useProgram(splat);
  const bind = (name, b, size, type, normalized) => { const loc = gl.getAttribLocation(splat, name); gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.enableVertexAttribArray(loc); gl.vertexAttribPointer(loc, size, type, normalized, 0, 0); };
  bind("p", buf.p, 3, gl.FLOAT, false); bind("c", buf.c, 4, gl.UNSIGNED_BYTE, true); bind("s", buf.s, 1, gl.FLOAT, false);
  gl.uniformMatrix4fv(gl.getUniformLocation(splat, "V"), false, V); gl.uniformMatrix4fv(gl.getUniformLocation(splat, "P"), false, P);
  gl.uniform1f(gl.getUniformLocation(splat, "F"), h / 2 / Math.tan(fov / 2)); gl.uniform1f(gl.getUniformLocation(splat, "maxPx"), 64 * dpr);
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buf.i);
  if (N) gl.drawElements(gl.POINTS, N, gl.UNSIGNED_INT, 0);
  for (const n of ["p", "c", "s"]) gl.disableVertexAttribArray(gl.getAttribLocation(splat, n));
  gl.useProgram(line); const lp = gl.getAttribLocation(line, "p");
  gl.uniformMatrix4fv(gl.getUniformLocation(line, "V"), false, V); gl.uniformMatrix4fv(gl.getUniformLocation(line, "P"), false, P);
  C.forEach((c, i) => { if (!showC[i] || !c.count) return; gl.bindBuffer(gl.ARRAY_BUFFER, buf.l); gl.bufferData(gl.ARRAY_BUFFER, c.lines, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(lp); gl.vertexAttribPointer(lp, 3, gl.FLOAT, false, 0, 0);
    gl.uniform3f(gl.getUniformLocation(line, "col"), c.tint[0] / 255, c.tint[1] / 255, c.tint[2] / 255); gl.drawArrays(gl.LINES, 0, c.count); });
  gl.disableVertexAttribArray(lp);
  document.body.dataset.drawn = String(N);
}
let drag = null;
cv.addEventListener("contextmenu", e => e.preventDefault());
cv.addEventListener("pointerdown", e => { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; cv.setPointerCapture(e.pointerId); });
cv.addEventListener("pointerup", () => { drag = null; });
cv.addEventListener("pointermove", e => { if (!drag) return; const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) { const E = eyePos(), f = v3.norm(v3.sub(target, E)), s = v3.norm(v3.cross(f, up)), u = v3.cross(s, f), k = dist / cv.clientHeight;
    target = v3.add(target, v3.add(v3.mul(s, -dx * k), v3.mul(u, dy * k))); }
  else { yaw -= dx * 0.005; pitch = Math.max(-1.5, Math.min(1.5, pitch + dy * 0.005)); }
  requestAnimationFrame(draw); });
cv.addEventListener("wheel", e => { e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); requestAnimationFrame(draw); }, {passive: false});
window.addEventListener("resize", () => requestAnimationFrame(draw));
rebuild();
</script></body></html>
"""
