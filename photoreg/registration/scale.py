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
from ..rendering import render


def _depth_ratio_sum(D, Dbar, C, valid, normalize: bool) -> float:
    """sum(C * D / Dbar) over valid pixels (divided by sum(C) when normalize)."""
    D, Dbar, C = (np.asarray(x, np.float64) for x in (D, Dbar, C))
    if not (D.shape == Dbar.shape == C.shape):
        raise ValueError(f"depth, reference depth and confidence shapes differ: {D.shape}, {Dbar.shape}, {C.shape}")
    ok = np.isfinite(D) & np.isfinite(Dbar) & np.isfinite(C) & (D > 0) & (Dbar > 0) & (C > 0)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if not ok.any():
        raise ValueError("no valid pixels for the depth-ratio scale")
    num = float((C[ok] * D[ok] / Dbar[ok]).sum())
    return num / float(C[ok].sum()) if normalize else num


def depth_ratio_scale(depth_a, depth_ref_a, conf_a, depth_b, depth_ref_b, conf_b, *, valid_a=None,
                      valid_b=None, normalize: bool = True) -> float:
    """Scale s of the B -> A transform from depth maps (PhotoReg, Scale Estimation):

        s = sum(C1 * D1 / D1bar) / sum(C2 * D2 / D2bar)

    D1 = depth_a: model A's rendered depth of image 1; D1bar = depth_ref_a: the foundation
    model's depth of the same image; C1 = conf_a its confidence; likewise D2, D2bar, C2 for model
    B's image. D1bar and D2bar must share one scale (both from the same two-view inference).

    Only valid pixels count: finite, D > 0, Dbar > 0, C > 0, and the optional valid_* masks.
    With normalize=True (default) each sum is divided by its total confidence, i.e. the ratio of
    the two confidence-weighted mean depth ratios: this equals the paper's expression when the
    two confidence totals are equal and is unbiased when they are not (different valid areas or
    confidence levels). normalize=False gives the paper's expression literally.
    """
    ra = _depth_ratio_sum(depth_a, depth_ref_a, conf_a, valid_a, normalize)
    rb = _depth_ratio_sum(depth_b, depth_ref_b, conf_b, valid_b, normalize)
    return ra / rb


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
    try:
        s = depth_ratio_scale(cat(ratios_num, 1), cat(ratios_num, 2), cat(ratios_num, 0),
                              cat(ratios_den, 1), cat(ratios_den, 2), cat(ratios_den, 0))
    except ValueError:  # no pixel where both models render solidly
        return ScaleEstimate(float("nan"), None)
    if not np.isfinite(s) or s <= 0:
        return ScaleEstimate(float("nan"), None)
    center = torch.stack([c.center for c in cameras]).mean(0)
    return ScaleEstimate(s, scale_about(center, s / float(T.scale)) @ T)
