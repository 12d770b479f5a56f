"""Fusion: bring every model into the first model's frame and merge them."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel

FUSE_MODES = ("select", "visibility", "concat", "resolve")
VISIBILITY_MARGIN = 0.1  # depth tolerance, relative (how it was chosen: BENCHMARKS.md, fusion modes)
MAX_VISIBILITY_CAMERAS = 64  # per model, evenly spaced through its list
VISIBILITY_WIDTH = 256  # the cameras are resized down to this for the surface renders


def fusion_mode(mode: str, cameras) -> str:
    """"auto" -> "visibility" when every model came with cameras, else "concat". "select"
    (registration/select.py) is asked for by name: with cameras it was at least the better single
    model on every row of benchmarks/results/fusion.md but one held-out view fell 0.65 dB below it,
    and without cameras it fell 0.1-0.4 dB below concat on the demo rooms; it also costs 1-2 min
    per pair of 20k-Gaussian models on a CPU."""
    if mode != "auto":
        return mode
    return "visibility" if cameras is not None and all(c for c in cameras) else "concat"


def fusion_summary(mode: str, models: list[GaussianModel], fused: GaussianModel) -> dict:
    """registration.json's "fusion" entry."""
    return {"mode": mode, "gaussians": [len(m) for m in models], "fused_gaussians": len(fused)}


def common_sh_degree(models: list[GaussianModel]) -> int:
    return min(m.sh_degree for m in models)


def fuse(models: list[GaussianModel], transforms: list[Sim3], *, mode: str = "concat",
         cameras: list | None = None, voxel: float | None = None, margin: float = VISIBILITY_MARGIN,
         backend: str = "auto", info: dict | None = None) -> GaussianModel:
    """Transform models[i] by transforms[i] (into the first model's frame) and merge.

    mode="concat" stacks every Gaussian. mode="visibility" needs cameras[i], the cameras model i was
    built from (in its own frame), and drops the Gaussians the other models' cameras contradict (see
    visibility_keep). mode="resolve" splits space into voxels and, where several
    models have Gaussians in a voxel, keeps only the model that reconstructed it at the finest scale
    (its Gaussians there are smallest: it saw that region closer or from more views).
    mode="select" (registration/select.py) keeps, per region, the Gaussians of the model whose own
    renders explain it: with cameras[i] given, at each model's cameras; without, at viewpoints chosen
    for each model, trusting per pixel the model whose render is sharper. `info` (a dict) receives
    what the selection measured.
    SH is truncated to the lowest degree among the models.
    """
    if mode not in FUSE_MODES:
        raise ValueError(f"unknown fusion mode {mode!r} (choose from {', '.join(FUSE_MODES)})")
    degree = common_sh_degree(models)
    placed = [transform_model(m.detach(), T.detach()).with_sh_degree(degree) for m, T in zip(models, transforms)]
    if mode == "visibility" and len(placed) > 1:
        if cameras is None or len(cameras) != len(models) or any(not c for c in cameras):
            raise ValueError("visibility fusion needs every model's cameras")
        placed_cams = [[T.detach().apply_to_camera(c) for c in cams] for cams, T in zip(cameras, transforms)]
        keep = visibility_keep(placed, placed_cams, margin=margin, backend=backend)
        placed = [m.subset(k) for m, k in zip(placed, keep)]
    if mode == "select" and len(placed) > 1:
        from .select import select_keep

        placed_cams = None
        if cameras is not None and len(cameras) == len(models) and all(c for c in cameras):
            placed_cams = [[T.detach().apply_to_camera(c) for c in cams] for cams, T in zip(cameras, transforms)]
        keep = select_keep(placed, placed_cams, backend=backend, info=info)
        placed = [m.subset(k) for m, k in zip(placed, keep)]
    if mode == "resolve" and len(placed) > 1:
        placed = _resolve_overlap(placed, voxel)
    return GaussianModel.concatenate(placed)


def _resolve_overlap(models: list[GaussianModel], voxel: float | None) -> list[GaussianModel]:
    means = [m.means.detach().double().numpy() for m in models]
    if voxel is None:  # a few times the typical Gaussian size of the first model
        voxel = 4.0 * float(torch.exp(models[0].log_scales.detach().double()).max(dim=1).values.median())
    keys, owner, size = [], [], []
    for i, (m, mu) in enumerate(zip(models, means)):
        k = np.floor(mu / voxel).astype(np.int64)
        keys.append(k)
        owner.append(np.full(len(mu), i))
        size.append(m.log_scales.detach().double().max(dim=1).values.numpy())
    K, O, S = np.concatenate(keys), np.concatenate(owner), np.concatenate(size)
    _, cell = np.unique(K, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    n_cells, n_models = cell.max() + 1, len(models)
    # median-free proxy for "finest": mean log-scale per (cell, model)
    total = np.zeros((n_cells, n_models))
    count = np.zeros((n_cells, n_models))
    np.add.at(total, (cell, O), S)
    np.add.at(count, (cell, O), 1)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.inf)
    winner = mean.argmin(axis=1)
    keep = winner[cell] == O
    out, start = [], 0
    for m in models:
        out.append(m.subset(torch.from_numpy(keep[start:start + len(m)])))
        start += len(m)
    return out


def _surface_votes(means: torch.Tensor, sizes: torch.Tensor, surfaces: list, margin: float):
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
        views = []
        for cam in cams[::step]:
            cam = cam.resized(min(VISIBILITY_WIDTH, cam.width))
            with torch.no_grad():
                out = render(model, cam, backend=backend)
            views.append((cam, out.depth.double(), out.alpha.double()))
        surfaces.append(views)
    keep = []
    for i, model in enumerate(models):
        mu = model.means.detach().double()
        size = torch.exp(model.log_scales.detach().double()).max(dim=1).values
        own_visible, _, _, _ = _surface_votes(mu, size, surfaces[i], margin)
        drop = torch.zeros(len(model), dtype=torch.bool)
        for j in range(len(models)):
            if j == i:
                continue
            _, same, front, seen = _surface_votes(mu, size, surfaces[j], margin)
            drop |= (front >= 1) & (front >= 0.05 * seen)
            drop |= same > own_visible
        keep.append(~drop)
    return keep
