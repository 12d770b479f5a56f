"""Fusion: bring every model into the first model's frame and merge them."""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel

FUSE_MODES = ("concat", "resolve")


def common_sh_degree(models: list[GaussianModel]) -> int:
    return min(m.sh_degree for m in models)


def fuse(models: list[GaussianModel], transforms: list[Sim3], *, mode: str = "concat",
         voxel: float | None = None) -> GaussianModel:
    """Transform models[i] by transforms[i] (into the first model's frame) and merge.

    mode="concat" stacks every Gaussian. mode="resolve" splits space into voxels and, where several
    models have Gaussians in a voxel, keeps only the model that reconstructed it at the finest scale
    (its Gaussians there are smallest: it saw that region closer or from more views).
    SH is truncated to the lowest degree among the models.
    """
    if mode not in FUSE_MODES:
        raise ValueError(f"unknown fusion mode {mode!r} (choose from {', '.join(FUSE_MODES)})")
    degree = common_sh_degree(models)
    placed = [transform_model(m.detach(), T.detach()).with_sh_degree(degree) for m, T in zip(models, transforms)]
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
