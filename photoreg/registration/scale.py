"""Scale from confidence-weighted depth ratios (PhotoReg, eq. for s_o2^o1).

s = sum(C1 * D1 / D1bar) / sum(C2 * D2 / D2bar): D the depth each model renders, Dbar a reference
depth of the same image in one common (arbitrary) scale, C a confidence. With the keypoint coarse
stage both models are rendered from the same viewpoint, so the reference depth is shared and the
formula measures the scale about that camera's centre, which fixes scale and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..render import render


def depth_ratio_scale(depth_a, depth_ref_a, conf_a, depth_b, depth_ref_b, conf_b) -> float:
    """The paper's confidence-weighted depth-ratio scale of model A relative to model B."""
    da, ra, ca = (np.asarray(x, dtype=np.float64) for x in (depth_a, depth_ref_a, conf_a))
    db, rb, cb = (np.asarray(x, dtype=np.float64) for x in (depth_b, depth_ref_b, conf_b))
    va = (ra > 0) & (da > 0) & (ca > 0)
    vb = (rb > 0) & (db > 0) & (cb > 0)
    if not va.any() or not vb.any():
        return float("nan")
    return float((ca[va] * da[va] / ra[va]).sum() / (cb[vb] * db[vb] / rb[vb]).sum())


def scale_about(center: torch.Tensor, k: float) -> Sim3:
    """x -> k (x - c) + c."""
    c = torch.as_tensor(center, dtype=torch.float64)
    return Sim3(torch.tensor(float(k), dtype=torch.float64), torch.eye(3, dtype=torch.float64), c - k * c)


@dataclass
class ScaleEstimate:
    scale: float  # depth-ratio estimate of the B -> A scale
    transform: Sim3 | None  # the coarse transform with its scale replaced, about the cameras' centres


def depth_ratio_rescale(model_a, model_b, T: Sim3, cameras, *, backend="auto", near=0.01, width=128) -> ScaleEstimate:
    """Depth-ratio scale at `cameras` (A's frame): A rendered there, B rendered from the same place.

    B is rendered in its own frame (camera mapped by T^-1, so its depths are in B's units); the
    confidence is the product of both alphas, and the shared reference depth is A's own."""
    Tinv = T.inverse().detach()
    ratios_num, ratios_den = [], []
    with torch.no_grad():
        for cam in cameras:
            cam = cam.resized(width)
            ra = render(model_a, cam, backend=backend, near=near)
            cam_b = Tinv.apply_to_camera(cam)
            rb = render(model_b, cam_b, backend=backend, near=near / float(T.scale))
            conf = (ra.alpha * rb.alpha).numpy()
            conf = np.where((ra.alpha.numpy() > 0.9) & (rb.alpha.numpy() > 0.9), conf, 0.0)
            ref = ra.depth.numpy()
            ratios_num.append((conf, ra.depth.numpy(), ref))
            ratios_den.append((conf, rb.depth.numpy(), ref))
    cat = lambda xs, k: np.concatenate([x[k].reshape(-1) for x in xs])  # noqa: E731
    s = depth_ratio_scale(cat(ratios_num, 1), cat(ratios_num, 2), cat(ratios_num, 0),
                          cat(ratios_den, 1), cat(ratios_den, 2), cat(ratios_den, 0))
    if not np.isfinite(s) or s <= 0:
        return ScaleEstimate(float("nan"), None)
    center = torch.stack([c.center for c in cameras]).mean(0)
    return ScaleEstimate(s, scale_about(center, s / float(T.scale)) @ T)
