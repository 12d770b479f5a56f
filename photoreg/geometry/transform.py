"""Applying a Sim(3) to every attribute of a Gaussian model."""

from __future__ import annotations

import numpy as np
import torch

from ..model import GaussianModel
from .rotation import matrix_to_quat, quat_multiply
from .sh import rotate_sh
from .sim3 import Sim3

_NORMALS = ("nx", "ny", "nz")


def transform_model(model: GaussianModel, T: Sim3) -> GaussianModel:
    """x' = s R x + t applied to means, orientations, scales and view-dependent colour.

    Differentiable with respect to T's tensors. Opacity is unchanged; SH degree >= 1 is rotated
    so that the colour seen along direction d equals the original colour along R^T d.
    """
    dtype = model.means.dtype
    R = T.R.to(model.device)
    means = (T.scale * (model.means.to(torch.float64) @ R.T) + T.t.to(model.device)).to(dtype)
    q_R = matrix_to_quat(R).to(dtype)
    quats = quat_multiply(q_R.expand_as(model.quats), model.quats)
    quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    log_scales = model.log_scales + torch.log(T.scale).to(dtype)
    sh = rotate_sh(model.sh, R.to(dtype)) if model.sh_degree > 0 else model.sh
    extras = dict(model.extras)
    if all(n in extras for n in _NORMALS):
        n = np.stack([extras[k].astype(np.float64) for k in _NORMALS], axis=1)
        n = n @ T.R.detach().cpu().numpy().T
        for i, k in enumerate(_NORMALS):
            extras[k] = n[:, i].astype(model.extras[k].dtype)
    return GaussianModel(means, quats, log_scales, model.opacity_logits, sh, extras)
