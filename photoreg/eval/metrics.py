"""Image metrics and transform errors against a known truth."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..geometry.rotation import rotation_angle
from ..geometry.sim3 import Sim3


def psnr(img: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB of images in [0, 1], (H, W, 3); optionally over a (H, W) mask."""
    err = (img.clamp(0, 1) - ref.clamp(0, 1)) ** 2
    mse = float(err[mask].mean()) if mask is not None else float(err.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


SSIM_CONVENTIONS = ("valid", "inria")


def ssim(img: torch.Tensor, ref: torch.Tensor, window: int = 11, sigma: float = 1.5,
         convention: str = "valid") -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian window, per channel) of (H, W, 3) images in [0, 1].

    convention "valid": the mean over the pixels whose whole window lies in the image (skimage's
    default crop; photoreg's tables use it unless they say otherwise). "inria": the 3DGS reference
    code's metric (gaussian-splatting utils/loss_utils.py ssim): the window statistics with zero padding
    (conv2d padding = window // 2), averaged over every pixel. Zero padding darkens the borders' means,
    so the two differ most on small images (at 128 px by about 0.02-0.03); report which one is used."""
    if convention not in SSIM_CONVENTIONS:
        raise ValueError(f"SSIM convention must be one of {SSIM_CONVENTIONS}, not {convention!r}")
    x = img.clamp(0, 1).permute(2, 0, 1)[None].double()
    y = ref.clamp(0, 1).permute(2, 0, 1)[None].double()
    g = torch.exp(-((torch.arange(window, dtype=torch.float64) - window // 2) ** 2) / (2 * sigma**2))
    g = (g / g.sum())
    k = (g[:, None] * g[None, :]).expand(3, 1, window, window)
    pad = window // 2 if convention == "inria" else 0
    blur = lambda z: F.conv2d(z, k, padding=pad, groups=3)  # noqa: E731
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return float(s.mean())


def ssim_inria(img: torch.Tensor, ref: torch.Tensor) -> float:
    """INRIA 3DGS's SSIM (zero-padded 11x11 Gaussian window, sigma 1.5): ``ssim(..., convention="inria")``."""
    return ssim(img, ref, convention="inria")


def transform_errors(estimate: Sim3, truth: Sim3, points: torch.Tensor, extent: float) -> dict:
    """Errors of an estimated Sim(3) against the truth.

    rotation_deg: angle of R_est R_true^T; scale_rel: |s_est / s_true - 1|; translation_frac: distance
    between where the two transforms put the centroid of `points` (the registered model's Gaussians),
    over `extent` (the target scene's bounding-box diagonal), which does not depend on where the
    model's origin happens to be; rms_point_frac: RMS of that distance over all the points."""
    rot = float(torch.rad2deg(rotation_angle(estimate.R @ truth.R.T)))
    scale = abs(float(estimate.scale) / float(truth.scale) - 1.0)
    p = points.detach().to(torch.float64)
    if p.shape[0] > 20000:
        p = p[torch.randperm(p.shape[0], generator=torch.Generator().manual_seed(0))[:20000]]
    d = (estimate.apply(p) - truth.apply(p)).norm(dim=1)
    c = p.mean(0, keepdim=True)
    dc = float((estimate.apply(c) - truth.apply(c)).norm())
    return {"rotation_deg": rot, "translation_frac": dc / extent, "scale_rel": scale,
            "rms_point_frac": float(d.pow(2).mean().sqrt()) / extent}
