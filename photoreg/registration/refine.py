"""Photometric refinement: Levenberg-Marquardt on the masked L1 difference of renders of A and T(B).

The update is parameterised about a pivot p in A's frame (the overlap's centroid), because scaling
about a camera centre leaves that camera's image unchanged and would give scale no gradient:
    T(theta) = [x -> exp(ds) R(dw) (x - p) + p + extent * dt] o T0,   theta = (ds, dw, dt).
The exact Jacobian of every masked pixel comes from one forward-mode pass through the compositor
(render/jvp.py), and L1 is minimised by iteratively reweighted least squares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..camera import Camera
from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel
from ..rendering import render
from ..geometry.rotation import rotvec_to_matrix
from ..rendering.jvp import composite_jvp
from ..rendering.projection import covariances, frustum_cull, intrinsics_of, project_covariances


@dataclass
class RefineResult:
    transform: Sim3
    loss_initial: float  # mean |A - T(B)| over the overlap mask, at the start
    loss_final: float
    overlap_fraction: float  # pixels both render / pixels either renders, at the finest level
    history: list = field(default_factory=list)  # (level width, iteration, loss)
    iterations: int = 0


def delta_sim3(theta: torch.Tensor, pivot: torch.Tensor, extent: float) -> Sim3:
    """x -> exp(ds) R(dw) (x - p) + p + extent * dt  (differentiable, forward mode too)."""
    theta = torch.as_tensor(theta, dtype=torch.float64)
    s = torch.exp(theta[0])
    R = rotvec_to_matrix(theta[1:4])
    return Sim3(s, R, pivot - s * (R @ pivot) + extent * theta[4:7])


def _pose_seeing(D: Sim3, camera: Camera):
    """World-to-camera (R, t) of the camera that sees the model as `camera` sees D(model).

    Moving the camera instead of the Gaussians keeps the model fixed within a level, so only a
    7-parameter pose carries tangents. Depths it renders are those of D(model) divided by s."""
    R = camera.R @ D.R
    t = (camera.t + camera.R @ D.t) / D.scale
    return R, t


def _relevant(model: GaussianModel, cameras: list[Camera], near: float) -> GaussianModel:
    """Only the Gaussians some refinement camera can see (the rest cannot change a residual)."""
    keep = torch.zeros(len(model), dtype=torch.bool)
    for cam in cameras:
        keep[frustum_cull(model.means, cam, near, margin=0.3)] = True
    return model.subset(keep)


_FD_STEP = 1e-6


class _Level:
    """One resolution level: A's target images, B (already moved by the current estimate), masks."""

    def __init__(self, model_a, model_b, cameras, pivot, extent, backend, near, depth_weight, same_surface_tol=0.0):
        self.cams, self.pivot, self.extent, self.backend, self.near = cameras, pivot, extent, backend, near
        self.depth_weight = depth_weight
        a_sub = _relevant(model_a, cameras, near)
        b = model_b.detach().to(dtype=torch.float64)
        # per camera, once per level: the Gaussians of B it can see with a wide margin (the camera
        # moves little within a level), with their covariances; every iteration reuses them
        self.views = []
        for cam in cameras:
            sub = b.subset(frustum_cull(b.means, cam, near, margin=0.3))
            self.views.append((sub, covariances(sub.quats, sub.log_scales), torch.sigmoid(sub.opacity_logits)))
        with torch.no_grad():
            self.targets = [render(a_sub, c, backend=backend, near=near) for c in cameras]
        self.target_np = [(t.rgb.numpy(), t.depth.numpy()) for t in self.targets]
        out = self.render_all(np.zeros(7))
        alpha = [o[2] for o in out]
        self.masks = [((t.alpha > 0.5) & (torch.as_tensor(ab) > 0.5)).numpy() for t, ab in zip(self.targets, alpha)]
        if same_surface_tol:  # only where both show the same surface: where a part of the scene is
            # missing from one model (partial overlap), both render, but different surfaces
            for k, (t, o) in enumerate(zip(self.target_np, out)):
                da = t[1]
                agree = np.abs(o[1] - da) <= same_surface_tol * np.maximum(da, 1e-12)
                self.masks[k] = self.masks[k] & agree
        # depth is compared only where both surfaces are solid, so expected depth is well defined
        self.dmasks = [m & (t.alpha.numpy() > 0.95) & (ab > 0.95) for m, t, ab in zip(self.masks, self.targets, alpha)]
        self.n_mask = int(sum(m.sum() for m in self.masks))
        union = sum(int(((t.alpha > 0.5) | (torch.as_tensor(ab) > 0.5)).sum()) for t, ab in zip(self.targets, alpha))
        self.overlap = self.n_mask / max(union, 1)
        self.out0 = out

    def camera_at(self, theta, cam):
        R, t = _pose_seeing(delta_sim3(theta, self.pivot, self.extent), cam)
        return replace(cam, R=R.detach(), t=t.detach())

    def render_all(self, theta):
        """(rgb, depth in A's units, alpha) of B at every camera, moved by delta(theta)."""
        out = []
        s = math.exp(float(theta[0]))
        with torch.no_grad():
            for cam, (sub, _, _) in zip(self.cams, self.views):
                r = render(sub, self.camera_at(theta, cam), backend=self.backend, near=self.near)
                out.append((r.rgb.numpy(), r.depth.numpy() * s, r.alpha.numpy()))
        return out

    def _residual_view(self, rgb, depth, tgt, mask, dmask):
        t_rgb, t_depth = tgt
        r = [(rgb - t_rgb)[mask].reshape(-1)]
        if self.depth_weight > 0:
            da = t_depth[dmask]
            r.append(self.depth_weight * (depth[dmask] / da - 1.0))
        return np.concatenate(r)

    def residual(self, out) -> np.ndarray:
        return np.concatenate([self._residual_view(rgb, dep, t, m, dm) for (rgb, dep, _), t, m, dm
                               in zip(out, self.target_np, self.masks, self.dmasks)])

    def loss(self, out) -> float:
        """Mean absolute colour residual over the overlap (the reported photometric loss)."""
        return float(np.concatenate([np.abs(rgb - t_rgb)[m].reshape(-1)
                                     for (rgb, _, _), (t_rgb, _), m in zip(out, self.target_np, self.masks)]).mean())

    def objective(self, out) -> float:
        return float(np.abs(self.residual(out)).sum())

    def linearize(self, theta):
        """Residuals over the masks and their exact Jacobian (forward-mode through the compositor)."""
        th = torch.as_tensor(theta, dtype=torch.float64)
        res, jac = [], []
        for cam, (sub, cov, opac), tgt, mask, dmask in zip(self.cams, self.views, self.target_np, self.masks,
                                                           self.dmasks):
            idx = frustum_cull(sub.means, self.camera_at(theta, cam), self.near)
            means, cov, sh, opac = sub.means[idx], cov[idx], sub.sh[idx], opac[idx]

            def project_at(x):
                R, t = _pose_seeing(delta_sim3(x, self.pivot, self.extent), cam)
                m2, con, col, z, radii = project_covariances(means, cov, sh, R, t, intrinsics_of(cam), near=self.near)
                return m2.numpy(), con.numpy(), col.numpy(), (z * torch.exp(x[0])).numpy(), radii.numpy()

            with torch.no_grad():
                base = project_at(th)
                # tangents of the projected Gaussians by forward differences in float64: the projection
                # is smooth (footprints and thresholds live in the compositor), the step's truncation
                # error is ~1e-6 relative, and 7 projections cost far less than forward-mode autodiff
                tangents = [np.empty((7,) + b.shape) for b in base[:4]]
                for k in range(7):
                    e = torch.zeros(7, dtype=torch.float64)
                    e[k] = _FD_STEP
                    plus = project_at(th + e)
                    for q in range(4):
                        np.subtract(plus[q], base[q], out=tangents[q][k])
                        tangents[q][k] /= _FD_STEP
            m2, con, col, z, radii = base
            (rgb, dacc, alpha), (d_rgb, d_dacc, d_alpha) = composite_jvp(
                m2, con, col, opac.numpy(), z, radii, cam.width, cam.height, *tangents, pixel_mask=mask)
            safe = np.maximum(alpha, 1e-6)
            depth = dacc / safe
            res.append(self._residual_view(rgb, depth, tgt, mask, dmask))
            jac_view = [np.moveaxis(d_rgb, 0, -1)[mask].reshape(-1, 7)]
            if self.depth_weight > 0:
                d_depth = (d_dacc - depth[None] * d_alpha) / safe[None]  # (7, H, W)
                jac_view.append(self.depth_weight * np.moveaxis(d_depth, 0, -1)[dmask] / tgt[1][dmask][:, None])
            jac.append(np.concatenate(jac_view))
        return np.concatenate(res), np.concatenate(jac)


def refine(model_a: GaussianModel, model_b: GaussianModel, T0: Sim3, cameras: list[Camera], *,
           pivot: torch.Tensor, extent: float, widths=(64, 128, 256), max_iters: int = 12,
           backend: str = "auto", near: float = 0.01, depth_weight: float = 1.0, step_tol: float = 5e-5,
           same_surface_tol: float | tuple = 0.0, progress=None) -> RefineResult:
    """Refine T0 (B -> A) photometrically at `cameras` (in A's frame), coarse to fine in width.

    Levenberg-Marquardt on the masked residual, reweighted (IRLS) so that it minimises L1; the
    best parameters seen are kept, and a level ends when a step no longer lowers the objective or
    every component of the proposed step is below `step_tol` (radians, log-scale and fractions of
    `extent`: 5e-5 is 0.003 deg, below what the renders resolve).
    The residual is the colour difference plus, with weight `depth_weight`, the relative
    difference of rendered depths: images alone barely constrain scale when the cameras are close
    together (scaling about a camera centre leaves its image unchanged); depth does.
    same_surface_tol > 0 keeps, per level, only pixels whose two depths agree within that relative
    tolerance: the overlap proper, not pixels where the models show different surfaces (a tuple:
    one tolerance per level, the last repeated)."""
    pivot = torch.as_tensor(pivot, dtype=torch.float64)
    history: list = []
    loss_initial, overlap, iters = None, 0.0, 0
    T_cur = T0.detach()
    tols = tuple(same_surface_tol) if isinstance(same_surface_tol, (tuple, list)) else (same_surface_tol,)
    for k, width in enumerate(widths):
        tol = tols[min(k, len(tols) - 1)]
        level = _Level(model_a, transform_model(model_b.detach(), T_cur), [c.resized(width) for c in cameras],
                       pivot, extent, backend, near, depth_weight, tol)
        overlap = level.overlap
        if level.n_mask < 50:
            break
        theta = np.zeros(7)
        objective, loss = level.objective(level.out0), level.loss(level.out0)
        loss_initial = loss if loss_initial is None else loss_initial
        history.append((width, 0, loss))
        lam = 1e-4
        for it in range(1, max_iters + 1):
            iters += 1
            r, J = level.linearize(theta)
            w = 1.0 / np.maximum(np.abs(r), 0.01)  # IRLS: weighted least squares -> L1
            H = (J.T * w) @ J
            g = (J.T * w) @ r
            accepted = converged = False
            for _ in range(3):
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
                if np.abs(step).max() < step_tol:  # below what the images can resolve: this level is done
                    converged = True
                    break
                cand = theta + step
                out = level.render_all(cand)
                objective_c = level.objective(out)
                if objective_c < objective:
                    gain = objective - objective_c
                    theta, objective, loss, accepted = cand, objective_c, level.loss(out), True
                    lam = max(lam / 4, 1e-7)
                    break
                lam *= 10
            history.append((width, it, loss))
            if progress is not None:
                progress(width, it, loss)
            if converged or not accepted or gain < 1e-5 * objective:
                break
        T_cur = (delta_sim3(theta, pivot, extent) @ T_cur).detach()
    final = history[-1][2] if history else math.nan
    return RefineResult(T_cur, loss_initial if loss_initial is not None else math.nan, final, overlap, history, iters)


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
