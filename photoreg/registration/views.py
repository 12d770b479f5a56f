"""Rendered views of a model: what the matching stages look at."""

from __future__ import annotations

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


def auto_cameras(model, n: int = 24, width: int = 256, height: int = 192, fov_deg: float = 70.0, seed: int = 0):
    """Viewpoints for a model that came without cameras, chosen from its geometry.

    A model that surrounds an empty middle (a room scanned from inside) is viewed from inside,
    looking outward; an object is viewed from outside, looking at its centre. Up is the axis of
    least spread (a floor's normal)."""
    import math

    import torch

    from ..camera import Camera

    center, extent, axes = robust_bounds(model)
    up = axes[:, 0]
    a1, a2 = axes[:, 2], axes[:, 1]
    m = model.means.detach().to(torch.float64)
    dist = (m - center).norm(dim=1)
    radius = float(torch.quantile(dist[:200_000], 0.5))
    hollow = float((dist < 0.35 * radius).double().mean()) < 0.03
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n):
        az = 2 * math.pi * (k + 0.5 * rng.random()) / n
        el = math.radians([-10.0, 10.0, 25.0][k % 3])
        d = math.cos(el) * (math.cos(az) * a1 + math.sin(az) * a2) + math.sin(el) * up
        if hollow:
            eye = center + 0.15 * radius * d * torch.tensor(rng.random(), dtype=torch.float64)
            target = eye + d
        else:
            eye = center - 1.6 * radius * d
            target = center
        cams.append(Camera.look_at(eye, target, up, fov_deg=fov_deg, width=width, height=height, name=f"auto_{k:03d}"))
    return cams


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
