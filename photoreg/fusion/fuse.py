"""fuse(): bring every model into the first model's frame and merge them (concat, visibility, select, distill,
resolve)."""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel
from .visibility import VISIBILITY_MARGIN, visibility_keep

FUSE_MODES = ("select", "visibility", "concat", "resolve", "distill")
NEEDS_CAMERAS = ("visibility", "distill")  # modes that need every model's cameras


# "auto" uses select up to this many Gaussians in all: its cost grows with them faster than visibility's
# (2 CPU cores: the demo pair, 2 x 10k, 2.6-3.3 s against 1.2-1.9 s; a 2 x 100k pair 12.6 s against 3.7 s)
SELECT_AUTO_GAUSSIANS = 100_000


def fusion_mode(mode: str, cameras, sizes) -> str:
    """"auto" -> "select" for two models that both came with cameras and have at most
    SELECT_AUTO_GAUSSIANS Gaussians in all (`sizes`: the models' Gaussian counts), "visibility" for larger
    pairs or more than two models with cameras, else "concat". With both models' cameras select
    (fusion/select.py) was at least the better single model's mean held-out PSNR on every row of
    benchmarks/results/fusion.md, visibility not on two of the six real rows; select was measured on
    pairs only. Without cameras select fell below concat on the demo rooms, so concat stays the
    default there."""
    if mode != "auto":
        return mode
    if cameras is None or not all(c for c in cameras):
        return "concat"
    small = sum(int(n) for n in sizes) <= SELECT_AUTO_GAUSSIANS
    return "select" if len(cameras) == 2 and small else "visibility"


def fusion_summary(mode: str, models: list[GaussianModel], fused: GaussianModel) -> dict:
    """registration.json's "fusion" entry."""
    return {"mode": mode, "gaussians": [len(m) for m in models], "fused_gaussians": len(fused)}


def common_sh_degree(models: list[GaussianModel]) -> int:
    return min(m.sh_degree for m in models)


def fuse(models: list[GaussianModel], transforms: list[Sim3], *, mode: str = "concat",
         cameras: list | None = None, voxel: float | None = None, margin: float = VISIBILITY_MARGIN,
         backend: str = "auto", info: dict | None = None, progress: bool = False) -> GaussianModel:
    """Transform models[i] by transforms[i] (into the first model's frame) and merge.

    mode="concat" stacks every Gaussian. mode="visibility" needs cameras[i], the cameras model i was
    built from (in its own frame), and drops the Gaussians the other models' cameras contradict (see
    visibility_keep). mode="resolve" splits space into voxels and, where several
    models have Gaussians in a voxel, keeps only the model that reconstructed it at the finest scale
    (its Gaussians there are smallest: it saw that region closer or from more views).
    mode="select" (fusion/select.py) keeps, per region, the Gaussians of the model whose own
    renders explain it: with cameras[i] given, at each model's cameras; without, at viewpoints chosen
    for each model, trusting per pixel the model whose render is sharper. mode="distill"
    (fusion/distill.py) needs every model's cameras: select's Gaussians, then optimised to reproduce
    each model's own renders at its own cameras (a short training run; `progress`: its bar on stderr).
    `info` (a dict) receives what the selection measured.
    SH is truncated to the lowest degree among the models.
    """
    if mode not in FUSE_MODES:
        raise ValueError(f"unknown fusion mode {mode!r} (choose from {', '.join(FUSE_MODES)})")
    degree = common_sh_degree(models)
    placed = [transform_model(m.detach(), T.detach()).with_sh_degree(degree) for m, T in zip(models, transforms)]
    # every model's cameras in the first model's frame, when every model has some
    placed_cams = None
    if cameras is not None and len(cameras) == len(models) and all(c for c in cameras):
        placed_cams = [[T.detach().apply_to_camera(c) for c in cams] for cams, T in zip(cameras, transforms)]
    if mode in NEEDS_CAMERAS and len(placed) > 1 and placed_cams is None:
        raise ValueError(f"{mode} fusion needs every model's cameras")
    if mode == "distill" and len(placed) > 1:
        from .distill import distill_fuse  # a training run; only when asked for

        return distill_fuse(placed, placed_cams, backend=backend, info=info, progress=progress)
    if mode == "visibility" and len(placed) > 1:
        keep = visibility_keep(placed, placed_cams, margin=margin, backend=backend)
        placed = [m.subset(k) for m, k in zip(placed, keep)]
    if mode == "select" and len(placed) > 1:
        from .select import select_keep  # pulls in the optimiser; only when asked for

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
