"""Photometric refinement: Levenberg-Marquardt on the masked L1 difference of renders of A and T(B).

The update is parameterised about a pivot p in A's frame (the overlap's centroid), because scaling
about a camera centre leaves that camera's image unchanged and would give scale no gradient:
    T(theta) = [x -> exp(ds) R(dw) (x - p) + p + extent * dt] o T0,   theta = (ds, dw, dt).
The Jacobian is taken by central differences of forward renders (7 parameters, cheap next to a
backward pass through every pixel), and L1 is minimised by iteratively reweighted least squares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import Camera
from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel
from ..render import render
from ..render.projection import frustum_cull


@dataclass
class RefineResult:
    transform: Sim3
    loss_initial: float  # mean |A - T(B)| over the overlap mask, at the start
    loss_final: float
    overlap_fraction: float  # pixels both render / pixels either renders, at the finest level
    history: list = field(default_factory=list)  # (level width, iteration, loss)
    iterations: int = 0


def delta_sim3(theta: np.ndarray, pivot: torch.Tensor, extent: float) -> Sim3:
    ds, dw, dt = float(theta[0]), theta[1:4], theta[4:7]
    D = Sim3.from_params(ds, torch.as_tensor(dw, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    # x -> s R (x - p) + p + extent * dt
    t = pivot - D.scale * (D.R @ pivot) + extent * torch.as_tensor(dt, dtype=torch.float64)
    return Sim3(D.scale, D.R, t)


def _relevant(model: GaussianModel, cameras: list[Camera], near: float) -> GaussianModel:
    """Only the Gaussians some refinement camera can see (the rest cannot change a residual)."""
    keep = torch.zeros(len(model), dtype=torch.bool)
    for cam in cameras:
        keep[frustum_cull(model.means, cam, near, margin=0.3)] = True
    return model.subset(keep)


def refine(model_a: GaussianModel, model_b: GaussianModel, T0: Sim3, cameras: list[Camera], *,
           pivot: torch.Tensor, extent: float, widths=(64, 128, 256), max_iters: int = 12,
           backend: str = "auto", near: float = 0.01, fd_step: float = 1e-3, progress=None) -> RefineResult:
    """Refine T0 (B -> A) photometrically at `cameras` (in A's frame), coarse to fine in width."""
    theta_best = np.zeros(7)
    history: list = []
    loss_initial = None
    overlap = 0.0
    iters = 0
    T_cur = T0
    for width in widths:
        cams = [c.resized(width) for c in cameras]
        a_sub = _relevant(model_a, cams, near)
        # B's relevant Gaussians: those visible after the current transform (with a margin)
        b_world = transform_model(model_b, T_cur)
        keep = torch.zeros(len(model_b), dtype=torch.bool)
        for cam in cams:
            keep[frustum_cull(b_world.means, cam, near, margin=0.3)] = True
        b_sub = model_b.subset(keep)
        del b_world

        with torch.no_grad():
            targets = [render(a_sub, c, backend=backend, near=near) for c in cams]

        def residuals(theta):
            T = delta_sim3(theta, pivot, extent) @ T_cur
            out, alphas = [], []
            with torch.no_grad():
                bt = transform_model(b_sub, T)
                for cam, tgt in zip(cams, targets):
                    r = render(bt, cam, backend=backend, near=near)
                    out.append((r.rgb - tgt.rgb).reshape(-1, 3).numpy().astype(np.float64))
                    alphas.append(r.alpha.reshape(-1).numpy())
            return out, alphas

        theta = np.zeros(7)
        res0, alpha_b = residuals(theta)
        alpha_a = [t.alpha.reshape(-1).numpy() for t in targets]
        masks = [(aa > 0.5) & (ab > 0.5) for aa, ab in zip(alpha_a, alpha_b)]
        n_mask = sum(int(m.sum()) for m in masks)
        union = sum(int(((aa > 0.5) | (ab > 0.5)).sum()) for aa, ab in zip(alpha_a, alpha_b))
        overlap = n_mask / max(union, 1)
        if n_mask < 50:
            break

        def loss_of(res):
            return sum(float(np.abs(r[m]).sum()) for r, m in zip(res, masks)) / (3 * n_mask)

        loss = loss_of(res0)
        if loss_initial is None:
            loss_initial = loss
        best = (loss, theta.copy())
        history.append((width, 0, loss))
        lam = 1e-3
        res = res0
        for it in range(1, max_iters + 1):
            iters += 1
            # Jacobian by central differences over the fixed mask
            r_vec = np.concatenate([r[m].reshape(-1) for r, m in zip(res, masks)])
            J = np.empty((r_vec.shape[0], 7))
            for k in range(7):
                e = np.zeros(7)
                e[k] = fd_step
                rp, _ = residuals(theta + e)
                rm, _ = residuals(theta - e)
                J[:, k] = np.concatenate([((p - q)[m]).reshape(-1) for p, q, m in zip(rp, rm, masks)]) / (2 * fd_step)
            w = 1.0 / np.maximum(np.abs(r_vec), 0.02)  # IRLS weights: least squares -> L1
            JtW = J.T * w
            H = JtW @ J
            g = JtW @ r_vec
            improved = False
            for _ in range(6):
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
                cand = theta + step
                res_c, _ = residuals(cand)
                loss_c = loss_of(res_c)
                if loss_c < loss:
                    theta, res, loss = cand, res_c, loss_c
                    lam = max(lam / 3, 1e-7)
                    improved = True
                    break
                lam *= 10
            history.append((width, it, loss))
            if progress is not None:
                progress(width, it, loss)
            if loss < best[0]:
                best = (loss, theta.copy())
            if not improved or np.linalg.norm(step) < 1e-6:
                break
        theta_best = best[1]
        T_cur = delta_sim3(theta_best, pivot, extent) @ T_cur
    return RefineResult(T_cur, loss_initial if loss_initial is not None else math.nan,
                        history[-1][2] if history else math.nan, overlap, history, iters)


def photometric_residual(model_a, model_b, T: Sim3, cameras, *, width: int, backend="auto", near=0.01):
    """(overlap fraction, mean |A - T(B)| over pixels both render) at `cameras` (A's frame)."""
    num, n_mask, union = 0.0, 0, 0
    with torch.no_grad():
        bt = transform_model(model_b, T)
        for cam in cameras:
            cam = cam.resized(width)
            ra = render(model_a, cam, backend=backend, near=near)
            rb = render(bt, cam, backend=backend, near=near)
            m = (ra.alpha > 0.5) & (rb.alpha > 0.5)
            num += float((ra.rgb - rb.rgb).abs()[m].sum())
            n_mask += int(m.sum())
            union += int(((ra.alpha > 0.5) | (rb.alpha > 0.5)).sum())
    return n_mask / max(union, 1), (num / (3 * n_mask) if n_mask else math.nan)


def image_contrast(model_a, cameras, *, width: int, backend="auto", near=0.01) -> float:
    """Mean absolute deviation of A's rendered colours from their mean: the residual of knowing nothing."""
    vals = []
    with torch.no_grad():
        for cam in cameras:
            r = render(model_a, cam.resized(width), backend=backend, near=near)
            vals.append(r.rgb[r.alpha > 0.5])
    if not vals or sum(len(v) for v in vals) == 0:
        return math.nan
    v = torch.cat(vals)
    return float((v - v.mean(0)).abs().mean())
