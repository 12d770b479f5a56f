"""Rendered views of a model: what the matching stages look at."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera


@dataclass
class View:
    """A model rendered from one camera (numpy, for the matching stages).

    rgb (H, W, 3) float32 in [0, 1]; depth (H, W) expected depth, 0 where nothing was rendered;
    alpha (H, W) accumulated opacity. The camera is in the model's own world frame.
    """

    camera: Camera
    rgb: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray
    index: int = 0  # position in the model's camera list


def robust_bounds(model, quantile: float = 0.02):
    """Centre, axis-aligned extent (diagonal) and principal axes of the bulk of a model's Gaussians."""
    import torch

    with torch.no_grad():
        m = model.means.detach().to(torch.float64)
        if len(model) > 200_000:  # quantiles of a subsample are as good and much cheaper
            g = torch.Generator().manual_seed(0)
            m = m[torch.randperm(len(model), generator=g)[:200_000]]
        lo = torch.quantile(m, quantile, dim=0)
        hi = torch.quantile(m, 1 - quantile, dim=0)
        inside = ((m >= lo) & (m <= hi)).all(dim=1)
        core = m[inside] if inside.sum() > 10 else m
        center = core.mean(0)
        cov = torch.cov((core - center).T)
        _, vecs = torch.linalg.eigh(cov)  # ascending variance
        return center, float((hi - lo).norm()), vecs


def _sphere_directions(n: int) -> np.ndarray:
    """n near-uniform unit directions (a Fibonacci sphere): no axis is special, so the model's
    up-axis convention (y-down, z-up, anything) cannot matter."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _up_for(d: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """An up vector well away from the viewing direction: the model's principal axis (of least spread
    first, a floor's normal) least aligned with it."""
    dots = np.abs(axes.T @ d)
    return axes[:, int(np.argmin(dots + np.array([0.0, 0.05, 0.1])))]


def _layout(kind: str, center: np.ndarray, radius: float, axes: np.ndarray, n: int, fov_deg: float,
            width: int, height: int, seed: int):
    from ..camera import Camera

    rng = np.random.default_rng(seed)
    cams = []
    for k, d in enumerate(_sphere_directions(n)):
        if kind == "inside":  # from near the middle, looking outward (a room scanned from inside)
            eye = center + 0.15 * radius * d * rng.random()
            target = eye + d
        else:  # from outside, looking at the centre (an object); distance fits `radius` in the view
            dist = radius / math.sin(math.radians(fov_deg) / 2) * 1.1
            eye, target = center - dist * d, center
        cams.append(Camera.look_at(eye, target, _up_for(d, axes), fov_deg=fov_deg, width=width, height=height,
                                   name=f"auto_{k:03d}"))
    return cams


def view_quality(rgb: np.ndarray, alpha: np.ndarray) -> dict:
    """What a matcher can use in a render: coverage (opaque pixels), detail (mean gradient of the grey
    image over them) and their product. A close-up blur, an empty frame or one Gaussian filling the
    frame all score low."""
    import cv2

    grey = rgb.astype(np.float32).mean(axis=2)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8
    mag = np.sqrt(gx * gx + gy * gy)
    covered = alpha > 0.5
    coverage = float(covered.mean())
    detail = float(mag[covered].mean()) if covered.any() else 0.0
    return {"coverage": coverage, "detail": detail, "score": detail * min(1.0, coverage / 0.3)}


def choose_viewpoints(model, n: int = 24, width: int = 256, height: int = 192, fov_deg: float = 70.0, seed: int = 0,
                      *, probe: int = 8, backend: str = "auto"):
    """Viewpoints for a model that came without cameras, chosen by what the renders show.

    Candidate layouts: outside-in on a sphere around the bulk of the model (an object), the same
    around its dense core at two radii (an object inside background, sky and floaters), and
    inside-out from the middle (a room). Outside-in views show the model cropped to 1.2x the
    layout's sphere (info["crop"]). A few small probe renders of each are scored by view_quality
    (coverage x detail); the layout with the best median score gives the n cameras. Returns
    (cameras, info)."""
    import torch

    from ..rendering import render

    center, extent, axes = robust_bounds(model)
    m = model.means.detach().to(torch.float64)
    if len(m) > 200_000:
        m = m[torch.randperm(len(m), generator=torch.Generator().manual_seed(0))[:200_000]]
    c = center.numpy()
    ax = axes.numpy()
    med = m.median(0).values  # pulled towards where the Gaussians are dense
    dist = (m - med).norm(dim=1)
    r80 = float(torch.quantile((m - center).norm(dim=1), 0.8))
    r50, r25 = (float(torch.quantile(dist, q)) for q in (0.5, 0.25))
    layouts = {
        "outside": ("outside", c, r80),  # the bulk: an object
        "outside_core": ("outside", med.numpy(), max(r50, 1e-9)),  # an object inside background
        "outside_inner": ("outside", med.numpy(), max(r25, 1e-9)),  # ... that background outnumbers
        "inside": ("inside", c, float(torch.quantile((m - center).norm(dim=1), 0.5))),  # a room
    }
    pw, ph = 64, max(1, round(64 * height / width))
    crops = {name: ([float(v) for v in cc], 1.2 * float(rr)) if kind == "outside" else None
             for name, (kind, cc, rr) in layouts.items()}
    info = {"layouts": {}}
    near = 1e-3 * extent
    best, best_score = None, -1.0
    with torch.no_grad():
        for name, (kind, cc, rr) in layouts.items():
            cams = _layout(kind, cc, rr, ax, probe, fov_deg, pw, ph, seed)
            shown = crop(model, crops[name])
            scores = []
            for cam in cams:
                out = render(shown, cam, backend=backend, near=near)
                q = view_quality(out.rgb.clamp(0, 1).numpy(), out.alpha.numpy())
                scores.append(q["score"])
            med = float(np.median(scores))
            info["layouts"][name] = med
            if med > best_score * 1.05:  # a clearly better layout; ties keep the earlier (outside)
                best, best_score = name, med
    kind, cc, rr = layouts[best]
    info["chosen"] = best
    info["crop"] = crops[best]
    return _layout(kind, cc, rr, ax, n, fov_deg, width, height, seed), info


def crop(model, sphere):
    """The Gaussians inside `sphere` = (centre, radius), or the model when sphere is None: views from
    outside show the region of interest, not background or floaters between it and the camera."""
    if sphere is None:
        return model
    import torch

    c, r = sphere
    inside = (model.means.detach().double() - torch.as_tensor(c, dtype=torch.float64)).norm(dim=1) <= r
    return model.subset(inside) if int(inside.sum()) >= 16 else model


def render_views(model, cameras, *, backend: str = "auto", near: float = 0.01, bar=None) -> list[View]:
    import torch

    from ..rendering import render

    views = []
    with torch.no_grad():
        for i, cam in enumerate(cameras):
            if bar is not None:
                bar.update(1)
            r = render(model, cam, backend=backend, near=near)
            views.append(View(cam, r.rgb.clamp(0, 1).numpy().astype(np.float32), r.depth.numpy().astype(np.float32),
                              r.alpha.numpy().astype(np.float32), i))
    return views
