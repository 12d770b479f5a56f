"""Visibility fusion: each model is trusted where its own cameras looked (fuse(mode="visibility"))."""

from __future__ import annotations

import math

import torch

from ..model import GaussianModel

VISIBILITY_MARGIN = 0.1  # depth tolerance, relative (how it was chosen: BENCHMARKS.md, fusion modes)
MAX_VISIBILITY_CAMERAS = 64  # per model, evenly spaced through its list
VISIBILITY_WIDTH = 256  # the cameras are resized down to this for the surface renders
# the surface renders use each model's most visible Gaussians (GaussianModel.most_visible): at 256 px
# the rest barely move depth or alpha, and a 2 x 1M pair's 48 renders took 15 of its 19 s of fusion
VISIBILITY_GAUSSIANS = 200_000


def surface_votes(means: torch.Tensor, sizes: torch.Tensor, surfaces: list, margin: float):
    """Over one model's views (camera, rendered depth, alpha): per point, the views where it is
    visible (not behind the surface), where it lies on the surface, and where it lies in the free
    space in front of the surface. Pixels the model left empty (alpha < 0.5) say nothing."""
    visible = torch.zeros(len(means), dtype=torch.int32)
    on_surface = torch.zeros_like(visible)
    in_front = torch.zeros_like(visible)
    seen = torch.zeros_like(visible)
    for cam, depth, alpha in surfaces:
        uv, z = cam.project(means)
        u, v = uv[:, 0].floor(), uv[:, 1].floor()
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
        idx = inside.nonzero().squeeze(1)
        ui, vi = u[idx].long(), v[idx].long()
        d, a = depth[vi, ui], alpha[vi, ui]
        zz = z[idx]
        tol = margin * d + 2.0 * sizes[idx]
        has = a > 0.5
        idx, zz, d, tol = idx[has], zz[has], d[has], tol[has]
        seen[idx] += 1
        visible[idx[zz <= d + tol]] += 1
        on_surface[idx[(zz - d).abs() <= tol]] += 1
        in_front[idx[zz < d - tol]] += 1
    return visible, on_surface, in_front, seen


def visibility_keep(models: list[GaussianModel], cameras: list[list], *, margin: float = VISIBILITY_MARGIN,
                    backend: str = "auto") -> list[torch.Tensor]:
    """Which Gaussians of each model (all in one frame, cameras[i] model i's own) to keep when fusing.

    Each model is trusted where its own cameras looked: its render from those cameras fits the
    images it was trained on, so its surface there is evidence. A Gaussian of model i is dropped
    when (a) another model's cameras see through it: it lies in front of that model's surface
    (free space) in at least one of its views and 5 % of those that see it, or (b) another model
    has the same surface and saw it from more of its cameras than model i saw the Gaussian:
    the better-observed reconstruction of a region wins. Concatenation keeps both, and each
    partial model's guesses about the regions it barely saw cover the other's good ones."""
    from ..rendering import render

    surfaces = []
    for model, cams in zip(models, cameras):
        step = max(1, math.ceil(len(cams) / MAX_VISIBILITY_CAMERAS))
        shown = model.most_visible(VISIBILITY_GAUSSIANS)
        views = []
        for cam in cams[::step]:
            cam = cam.resized(min(VISIBILITY_WIDTH, cam.width))
            with torch.no_grad():
                out = render(shown, cam, backend=backend)
            views.append((cam, out.depth.double(), out.alpha.double()))
        surfaces.append(views)
    keep = []
    for i, model in enumerate(models):
        mu = model.means.detach().double()
        size = torch.exp(model.log_scales.detach().double()).max(dim=1).values
        own_visible, _, _, _ = surface_votes(mu, size, surfaces[i], margin)
        drop = torch.zeros(len(model), dtype=torch.bool)
        for j in range(len(models)):
            if j == i:
                continue
            _, same, front, seen = surface_votes(mu, size, surfaces[j], margin)
            drop |= (front >= 1) & (front >= 0.05 * seen)
            drop |= same > own_visible
        keep.append(~drop)
    return keep
