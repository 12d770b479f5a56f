"""report.html: one self-contained page that shows a registration (images inlined as base64 PNG,
plots as inline SVG; no network, no external files).

Shown: renders of A, B and the fused model side by side at the same viewpoints (A's cameras of the
top-ranked pairs), before registration (B as it was, in its own frame) and after (B mapped by the
result); the colour difference |A - B| where both models cover the pixel; the photometric loss over
the refinement iterations; every hypothesis with its verification; the keypoint correspondences
registration used (stored in the result; green = RANSAC inlier, red = not); per-stage timings; the
transform and the confidence evidence.
"""

from __future__ import annotations

import base64
import html
import io
import math

import numpy as np
import torch

__all__ = ["write_report", "build_report"]

_W = 224  # render width in the page


def _png(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _u8(rgb: torch.Tensor) -> np.ndarray:
    return (rgb.detach().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def _render(model, cam, backend, near):
    from .rendering import render

    with torch.no_grad():
        return render(model, cam, backend=backend, near=near)


def _img(src: str, caption: str) -> str:
    return (f'<figure><img src="{src}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}'
            f"</figcaption></figure>")


def _loss_svg(history) -> str:
    if not history:
        return "<p>No refinement was run (--no-refine).</p>"
    w, h, pad = 560, 220, 40
    losses = np.array([float(x[2]) for x in history])
    lo, hi = float(np.nanmin(losses)), float(np.nanmax(losses))
    hi = hi if hi > lo else lo + 1e-9
    xs = pad + np.arange(len(losses)) * (w - 2 * pad) / max(len(losses) - 1, 1)
    ys = h - pad - (losses - lo) / (hi - lo) * (h - 2 * pad)
    colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"]
    parts, levels = [], []
    for x in history:
        if int(x[0]) not in levels:
            levels.append(int(x[0]))
    for k, width in enumerate(levels):
        idx = [i for i, x in enumerate(history) if int(x[0]) == width]
        pts = " ".join(f"{xs[i]:.1f},{ys[i]:.1f}" for i in idx)
        c = colours[k % len(colours)]
        parts.append(f'<polyline fill="none" stroke="{c}" stroke-width="2" points="{pts}"/>')
        parts += [f'<circle cx="{xs[i]:.1f}" cy="{ys[i]:.1f}" r="3" fill="{c}"/>' for i in idx]
        parts.append(f'<text x="{w - pad - 70}" y="{pad + 14 * k}" fill="{c}" font-size="12">{width} px</text>')
    axes = (f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="#444"/>'
            f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="#444"/>'
            f'<text x="{pad}" y="{pad - 8}" font-size="11">{hi:.5f}</text>'
            f'<text x="{pad}" y="{h - pad + 14}" font-size="11">{lo:.5f}</text>'
            f'<text x="{w / 2 - 60}" y="{h - 8}" font-size="12">refinement iteration (all levels)</text>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" role="img" '
            f'aria-label="photometric loss">{axes}{"".join(parts)}</svg>')


def _timings_svg(timings: dict) -> str:
    items = [(k, float(v)) for k, v in timings.items() if k != "total"]
    if not items:
        return ""
    w, row = 560, 22
    top = max(v for _, v in items) or 1.0
    bars = []
    for i, (k, v) in enumerate(items):
        y = 4 + i * row
        bw = (w - 200) * v / top
        bars.append(f'<text x="0" y="{y + 14}" font-size="12">{html.escape(k)}</text>'
                    f'<rect x="90" y="{y}" width="{bw:.1f}" height="{row - 6}" fill="#4c78a8"/>'
                    f'<text x="{96 + bw:.1f}" y="{y + 14}" font-size="12">{v:.2f} s</text>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{4 + row * len(items)}" role="img" '
            f'aria-label="timings">{"".join(bars)}</svg>')


def _draw_matches(img_a: np.ndarray, img_b: np.ndarray, uv_a, uv_b, inlier) -> np.ndarray:
    import cv2

    w = img_a.shape[1]
    canvas = np.ascontiguousarray(np.concatenate([img_a, img_b], axis=1))
    for (xa, ya), (xb, yb), ok in zip(uv_a, uv_b, inlier):
        colour = (40, 200, 60) if ok else (220, 40, 40)
        cv2.line(canvas, (int(xa), int(ya)), (int(xb) + w, int(yb)), colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, (int(xa), int(ya)), 2, colour, -1)
        cv2.circle(canvas, (int(xb) + w, int(yb)), 2, colour, -1)
    return canvas


def build_report(model_a, model_b, result, cameras_a=None, cameras_b=None, config=None, *,
                 title: str = "photoreg registration report", extra: dict | None = None,
                 n_viewpoints: int = 3) -> str:
    """The report page as a string (see the module docstring)."""
    from .geometry.sim3 import Sim3
    from .fusion.fuse import fuse
    from .registration.pipeline import RegistrationConfig, _cameras_for
    from .registration.views import robust_bounds

    config = config or RegistrationConfig()
    _, extent_a, _ = robust_bounds(model_a)
    near = 1e-3 * extent_a
    backend = config.backend
    cams_a, _, _ = _cameras_for(model_a, cameras_a, config, "A")
    cams_b, _, _ = _cameras_for(model_b, cameras_b, config, "B")
    pairs = result.pairs or []
    view_ids = []
    for p in pairs:
        if p["a"] not in view_ids:
            view_ids.append(p["a"])
    view_ids = (view_ids or list(range(len(cams_a))))[:n_viewpoints]
    T = result.transform
    before = fuse([model_a, model_b], [Sim3.identity(), Sim3.identity()])
    after = fuse([model_a, model_b], [Sim3.identity(), T]) if T is not None else None
    b_after = T.apply_to_model(model_b) if T is not None else None

    rows = []
    for i in view_ids:
        cam = cams_a[i].resized(_W)
        ra = _render(model_a, cam, backend, near)
        rb0 = _render(model_b, cam, backend, near)
        rf0 = _render(before, cam, backend, near)
        figs_before = [_img(_png(_u8(ra.rgb)), "A"), _img(_png(_u8(rb0.rgb)), "B (unregistered)"),
                       _img(_png(_u8(rf0.rgb)), "fused, before")]
        row = [f"<h3>Viewpoint: A's camera {html.escape(str(cams_a[i].name))}</h3>",
               '<div class="row"><span class="tag">before</span>' + "".join(figs_before) + "</div>"]
        if T is not None:
            rb = _render(b_after, cam, backend, near)
            rf = _render(after, cam, backend, near)
            both = ((ra.alpha > 0.5) & (rb.alpha > 0.5)).numpy()
            diff = (ra.rgb - rb.rgb).abs().mean(-1).numpy()
            heat = np.zeros((*diff.shape, 3), np.uint8)
            scaled = np.clip(diff / 0.25, 0, 1)
            heat[..., 0] = (255 * scaled).astype(np.uint8)
            heat[..., 1] = (255 * (1 - scaled) * 0.6).astype(np.uint8)
            heat[~both] = 40
            mean_diff = float(diff[both].mean()) if both.any() else math.nan
            figs_after = [_img(_png(_u8(ra.rgb)), "A"), _img(_png(_u8(rb.rgb)), "B, registered"),
                          _img(_png(_u8(rf.rgb)), "fused, after"),
                          _img(_png(heat), f"|A - B| on the overlap (mean {mean_diff:.3f}; grey: no overlap)")]
            row.append('<div class="row"><span class="tag">after</span>' + "".join(figs_after) + "</div>")
        rows.append("\n".join(row))

    match_rows = []
    for m in result.stages.get("coarse", {}).get("matches", [])[:3]:  # the correspondences registration used
        ca, cb = cams_a[m["a"]].resized(_W), cams_b[m["b"]].resized(_W)
        ia = _u8(_render(model_a, ca, backend, near).rgb)
        ib = _u8(_render(model_b, cb, backend, 1e-3 * robust_bounds(model_b)[1]).rgb)
        f = _W / m["width"]
        canvas = _draw_matches(ia, ib, np.asarray(m["uv_a"]) * f, np.asarray(m["uv_b"]) * f, np.asarray(m["inlier"]))
        match_rows.append(_img(_png(canvas), f"A {cams_a[m['a']].name} / B {cams_b[m['b']].name}: "
                                             f"{len(m['inlier'])} correspondences, {sum(m['inlier'])} RANSAC inliers"))
    hyp_rows = "".join(
        f"<tr><td>{k + 1}</td><td>{html.escape(h['source'])}</td><td>{h['score']:.4g}</td>"
        f"<td>{h['verified']['score']:.4f}</td><td>{h['verified'].get('geometric', math.nan):.3f}</td>"
        f"<td>{h['verified'].get('combined', math.nan):.3g}</td><td>{h['verified']['covisible']:.3f}</td>"
        f"<td>{h['transform']['scale']:.5g}</td></tr>"
        for k, h in enumerate(result.stages.get("hypotheses", [])))

    coarse = result.stages.get("coarse", {})
    ref = result.stages.get("refine", {})
    tdict = T.to_dict() if T is not None else None
    info = {"success": result.success, "confidence": result.confidence, "reason": result.reason,
            "overlap_fraction": result.overlap_fraction, "photometric_residual": result.photometric_residual,
            "coarse inliers": coarse.get("n_inliers"), "coarse rmse": coarse.get("rmse")}
    if extra:
        info.update(extra)
    info_rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>"
                        for k, v in info.items())
    ev_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(_fmt(v))}</td></tr>"
                      for k, v in result.evidence.items())
    matrix = ("<pre>" + html.escape("\n".join("  ".join(f"{x:+.6f}" for x in r) for r in tdict["matrix"]))
              + "</pre>" + f"<p>scale {tdict['scale']:.6f}</p>") if tdict else "<p>No transform.</p>"
    status = "registered" if result.success else "FAILED"
    return _PAGE.format(
        title=html.escape(title), status=status, cls="ok" if result.success else "bad",
        confidence=f"{result.confidence:.2f}", info_rows=info_rows, ev_rows=ev_rows, matrix=matrix,
        renders="\n".join(rows), loss=_loss_svg(ref.get("history", [])),
        loss_note=(f"loss {ref['loss_initial']:.5f} -> {ref['loss_final']:.5f} in {ref['iterations']} iterations"
                   if ref else ""),
        matches="\n".join(match_rows) or "<p>No keypoint correspondences were used.</p>",
        hypotheses=hyp_rows or "<tr><td colspan=6>none</td></tr>",
        timings=_timings_svg(result.timings), total=f"{result.timings.get('total', 0.0):.1f}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def write_report(path, *args, **kwargs) -> None:
    """build_report(...) written atomically to `path`."""
    from .io.safe import atomic_write_text

    atomic_write_text(path, build_report(*args, **kwargs))


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 24px; color: #222; max-width: 1100px; }}
.row {{ display: flex; gap: 8px; align-items: flex-start; flex-wrap: wrap; margin: 6px 0; }}
figure {{ margin: 0; }} figcaption {{ font-size: 12px; color: #555; max-width: 240px; }}
.tag {{ writing-mode: vertical-rl; font-weight: bold; color: #666; }}
table {{ border-collapse: collapse; }} th, td {{ text-align: left; padding: 2px 10px; border-bottom: 1px solid #ddd; }}
.ok {{ color: #2a7d2a; }} .bad {{ color: #b22; }}
</style></head>
<body data-images-loaded="pending" data-errors="0">
<script>
window.addEventListener("error", function () {{
  document.body.dataset.errors = String(Number(document.body.dataset.errors) + 1); }});
window.addEventListener("load", function () {{
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) {{ return i.complete && i.naturalWidth > 0; }}).length;
  document.body.dataset.imagesLoaded = ok + "/" + imgs.length; }});
</script>
<h1>{title}</h1>
<p class="{cls}"><b>{status}</b>, confidence {confidence}</p>
<h2>Transform (B into A's frame)</h2>{matrix}
<table>{info_rows}</table>
<h2>Renders at the same viewpoints, before and after registration</h2>
{renders}
<h2>Photometric loss over the refinement</h2>
{loss}<p>{loss_note}</p>
<h2>Hypotheses</h2>
<p>Every generator's Sim(3) hypotheses, ranked by the verifier: the share of pixels where A and T(B) show
the same surface (rendered), times the share of both models' centres T lays onto the other's surface (3D) plus
0.01; the first went to refinement.</p>
<table><tr><th>#</th><th>generator</th><th>its own score</th><th>rendered</th><th>3D</th><th>ranked by</th>
<th>covisible</th><th>scale</th></tr>
{hypotheses}</table>
<h2>Keypoint correspondences used</h2>
<p>The correspondences the keypoint generator pooled, as registration stored them, on the view pairs it
used (green: RANSAC Sim(3) inlier, red: outlier).</p>
<div class="row">{matches}</div>
<h2>Confidence evidence</h2>
<table>{ev_rows}</table>
<h2>Timings (total {total} s)</h2>
{timings}
</body></html>
"""
