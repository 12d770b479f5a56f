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
from ..rendering.jvp import composite_jvp_at
from ..rendering.projection import covariances, frustum_cull, intrinsics_of, project_pose_tangents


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


class GeometryTerm:
    """Point-to-plane residuals between the two models' Gaussian centres, added to the photometric
    objective: the renders alone let a pose drift where the two models' images agree about little but
    colour, the centres say where the surfaces are.

    Pairs are fixed per level, like the pixel mask: nearest neighbours in both directions between A's
    cloud and B's moved by the level's start, within `units` of A's spacing, normals agreeing to
    |cos| >= normal_cos (as hypotheses.icp_sim3). Each block is standardised by its own spread at the
    level's start (median absolute deviation of the pair distances, in A's spacings, against that of the
    pixel residuals), so a pair counts about as much as a pixel, times `weight`: the centres weigh
    where they agree closely (surfels on one surface) and little where they are noisy (position noise,
    round Gaussians whose smallest axis is no normal). benchmarks/results/wild.md: weight 1 against 0
    on the tune split."""

    def __init__(self, cloud_a, cloud_b, weight: float = 1.0, *, units: float = 3.0, normal_cos: float = 0.8,
                 max_points: int = 4000, seed: int = 0):
        self.a, self.b, self.weight = cloud_a, cloud_b, float(weight)
        self.units, self.normal_cos = units, normal_cos
        from .hypotheses import subsample

        rng = np.random.default_rng(seed)
        self.ia = subsample(len(cloud_a), max_points, rng)
        self.ib = subsample(len(cloud_b), max_points, rng)
        self.x = self.q = self.m = None
        self.spread, self.gain = 1.0, 1.0

    def pair(self, base: Sim3) -> int:
        """Fix the pairs at `base` (B -> A) and measure their spread; returns how many."""
        from .hypotheses import symmetric_pairs

        a, b = self.a, self.b
        s, R, t = float(base.scale), base.R.detach().double().numpy(), base.t.detach().double().numpy()
        # moving: B's centres at the level's start
        self.x, self.q, self.m = symmetric_pairs(a, self.ia, s * b.points[self.ib] @ R.T + t, b.normals[self.ib] @ R.T,
                                                 None, self.units * a.unit, self.normal_cos)
        if len(self.x):
            self.spread = _mad(np.einsum("ij,ij->i", self.m, self.x - self.q) / a.unit)
        return len(self.x)

    def standardise_against(self, pixel_residual: np.ndarray):
        """Set the gain that puts the pairs on the pixels' scale: spread of pixels / spread of pairs."""
        self.gain = _mad(pixel_residual) / self.spread if len(pixel_residual) else 1.0

    def residual(self, theta, pivot: np.ndarray, extent: float) -> np.ndarray:
        if self.x is None or not len(self.x):
            return np.zeros(0)
        th = np.asarray(theta, dtype=np.float64)
        sd, Rd = math.exp(th[0]), _rotvec_np(th[1:4])
        moved = sd * (self.x - pivot) @ Rd.T + pivot + extent * th[4:7]
        return self.weight * self.gain * np.einsum("ij,ij->i", self.m, moved - self.q) / self.a.unit

    def jacobian(self, theta, pivot: np.ndarray, extent: float) -> np.ndarray:
        """Central differences (the residual is a smooth closed form; 14 evaluations of a few
        thousand dot products)."""
        h = 1e-6
        cols = []
        for k in range(7):
            e = np.zeros(7)
            e[k] = h
            cols.append((self.residual(theta + e, pivot, extent) - self.residual(theta - e, pivot, extent)) / (2 * h))
        return np.stack(cols, 1)


def _mad(r: np.ndarray) -> float:
    """Median absolute deviation (floored: a block of exact zeros must not get an infinite gain)."""
    return max(float(np.median(np.abs(r - np.median(r)))), 1e-6) if len(r) else 1.0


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
_IRLS_EPS = 0.01
_EXTRAPOLATE = (2.0, 4.0)


def _rotvec_np(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula in float64 numpy (as geometry.rotation.rotvec_to_matrix)."""
    th2 = float(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th2 < 1e-8:
        a, b = 1 - th2 / 6, 0.5 - th2 / 24
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, 2.0 * math.sin(0.5 * th) ** 2 / th2
    return np.eye(3) + a * K + b * (K @ K)


def _poses_np(thetas: np.ndarray, pivot: np.ndarray, extent: float, cam_R: np.ndarray, cam_t: np.ndarray,
              base=None):
    """_pose_seeing(delta_sim3(theta) @ base, camera) for each row of thetas, in numpy: (Rs, ts,
    scales); base = (s, R, t) of a similarity applied first (None: the identity)."""
    sb, Rb, tb = base if base is not None else (1.0, np.eye(3), np.zeros(3))
    Rs, ts, ss = [], [], []
    for th in thetas:
        sd = math.exp(th[0])
        Rd = _rotvec_np(th[1:4])
        td = pivot - sd * (Rd @ pivot) + extent * th[4:7]
        sc, Rc, tc = sd * sb, Rd @ Rb, sd * (Rd @ tb) + td
        Rs.append(cam_R @ Rc)
        ts.append((cam_t + cam_R @ tc) / sc)
        ss.append(sc)
    return np.stack(Rs), np.stack(ts), np.array(ss)


def _texture(rgb: np.ndarray) -> np.ndarray:
    """Gradient magnitude of the grey image (central differences): where colour carries pose information."""
    g = rgb.mean(-1)
    gy, gx = np.gradient(g)
    return np.hypot(gx, gy)


def _sample_pixels(mask: np.ndarray, score: np.ndarray, n_max: int | None, seed: int) -> np.ndarray:
    """Flat indices of at most n_max pixels of `mask`, drawn without replacement with probability
    ~ texture score (plus a floor of a tenth of the mean, so flat regions still carry depth), sorted."""
    cand = np.flatnonzero(mask)
    if n_max is None or cand.size <= n_max:
        return cand
    w = score.reshape(-1)[cand]
    w = w + 0.1 * max(float(w.mean()), 1e-12)
    rng = np.random.default_rng(seed)
    # weighted sampling without replacement: the n_max smallest of Exp(1) / w (Efraimidis-Spirakis)
    keys = rng.exponential(size=cand.size) / w
    return np.sort(cand[np.argpartition(keys, n_max)[:n_max]])


class _Level:
    """One resolution level: A's target images, B (already moved by the current estimate), masks.

    max_pixels (per view): the residual is taken at a texture-weighted sample of at most this many
    of the pixels both models render (None: all of them); the Jacobian's cost is per pixel.
    same_surface_tol > 0: only pixels whose two rendered depths agree within it (relative)."""

    def __init__(self, model_a, model_b, cameras, pivot, extent, backend, near, depth_weight,
                 max_pixels: int | None = None, seed: int = 0, base: Sim3 | None = None, shared: dict | None = None,
                 same_surface_tol: float = 0.0):
        """base: model_b is seen moved by this similarity (folded into the cameras; None: as it is).
        shared: a dict reused across levels with the same cameras at other widths (the Gaussians
        each camera sees do not depend on the width)."""
        self.cams, self.pivot, self.extent, self.backend, self.near = cameras, pivot, extent, backend, near
        self.pivot_np = torch.as_tensor(pivot, dtype=torch.float64).numpy()
        self.depth_weight = depth_weight
        self.base = None if base is None else (float(base.scale), base.R.detach().double().numpy(),
                                               base.t.detach().double().numpy())
        shared = {} if shared is None else shared
        if "a_sub" not in shared:
            shared["a_sub"] = _relevant(model_a, cameras, near)
            b = model_b.detach().to(dtype=torch.float64)
            # per camera: the Gaussians of B it can see with a wide margin (the camera moves little
            # during refinement), with their covariances; every iteration reuses them
            views, views_np = [], []
            for cam in cameras:
                sub = b.subset(frustum_cull(b.means, self.camera_at(np.zeros(7), cam), near, margin=0.3))
                cov = covariances(sub.quats, sub.log_scales)
                opac = torch.sigmoid(sub.opacity_logits)
                views.append((sub, cov, opac))
                views_np.append(tuple(np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)
                                      for x in (sub.means, cov, sub.sh, opac)))
            shared["views"], shared["views_np"] = views, views_np
        a_sub, self.views, self.views_np = shared["a_sub"], shared["views"], shared["views_np"]
        with torch.no_grad():
            self.targets = [render(a_sub, c, backend=backend, near=near) for c in cameras]
        self.target_np = [(t.rgb.numpy(), t.depth.numpy()) for t in self.targets]
        out = self.render_full(np.zeros(7))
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
        # the overlap fraction (confidence evidence) counts every pixel both render, same surface or not
        both = sum(int(((t.alpha > 0.5) & (torch.as_tensor(ab) > 0.5)).sum()) for t, ab in zip(self.targets, alpha))
        self.overlap = both / max(union, 1)
        self.out0 = out
        self.loss0 = self.loss_full(out)
        # the pixels the residual is taken at: compact targets and a pixel -> row map per view
        self.samples = []
        for v, (cam, m, dm, (t_rgb, t_dep), o) in enumerate(zip(cameras, self.masks, self.dmasks, self.target_np, out)):
            score = np.maximum(_texture(t_rgb), _texture(o[0]))
            sel = _sample_pixels(m, score, max_pixels, seed + 7919 * v)
            index = np.full(cam.height * cam.width, -1, np.int64)
            index[sel] = np.arange(sel.size)
            d_sel = dm.reshape(-1)[sel]
            self.samples.append({"index": index.reshape(cam.height, cam.width), "n": int(sel.size),
                                 "rgb": t_rgb.reshape(-1, 3)[sel], "dmask": d_sel,
                                 "depth": t_dep.reshape(-1)[sel][d_sel]})
        self.n_samples = int(sum(s["n"] for s in self.samples))
        self._used: dict = {}

    def _poses(self, thetas, cam):
        return _poses_np(np.atleast_2d(np.asarray(thetas, dtype=np.float64)), self.pivot_np, self.extent,
                         cam.R.double().numpy(), cam.t.double().numpy(), self.base)

    def camera_at(self, theta, cam):
        Rs, ts, _ = self._poses(theta, cam)
        return replace(cam, R=torch.from_numpy(Rs[0]).to(cam.R.dtype), t=torch.from_numpy(ts[0]).to(cam.t.dtype))

    def render_full(self, theta):
        """(rgb, depth in A's units, alpha) images of B at every camera, moved by delta(theta) (o base)."""
        out = []
        with torch.no_grad():
            for cam, (sub, _, _) in zip(self.cams, self.views):
                s = float(self._poses(theta, cam)[2][0])
                r = render(sub, self.camera_at(theta, cam), backend=self.backend, near=self.near)
                out.append((r.rgb.numpy(), r.depth.numpy() * s, r.alpha.numpy()))
        return out

    def _project(self, v, theta, tangents: bool, index=None):
        cam = self.cams[v]
        th = np.asarray(theta, dtype=np.float64)
        thetas = [th]
        if tangents:
            for k in range(7):
                e = th.copy()
                e[k] += _FD_STEP
                thetas.append(e)
        Rs, ts, ss = self._poses(np.stack(thetas), cam)
        means, cov, sh, opac = self.views_np[v]
        if index is not None:
            means, cov, sh, opac = means[index], cov[index], sh[index], opac[index]
        # tangents of the projected Gaussians by forward differences in float64, all 7 in one pass
        # over the Gaussians: the projection is smooth (footprints and thresholds live in the
        # compositor) and the step's truncation error is ~1e-6 relative
        return project_pose_tangents(means, cov, sh, Rs, ts, ss, intrinsics_of(cam), near=self.near,
                                     step=_FD_STEP), opac

    def _composite(self, v, theta, tangents: bool, index=None, used=None):
        cam, smp = self.cams[v], self.samples[v]
        ((m2, con, col, z, radii), tang), opac = self._project(v, theta, tangents, index)
        if not tangents:
            n = m2.shape[0]
            tang = (np.empty((0, n, 2)), np.empty((0, n, 3)), np.empty((0, n, 3)), np.empty((0, n)))
        return composite_jvp_at(m2, con, col, opac, z, radii, cam.width, cam.height, *tang,
                                smp["index"], n_pixels=smp["n"], used=used)

    def _render_view(self, v, theta):
        """B at view v's sampled pixels, and which of its Gaussians those pixels depend on."""
        used = np.zeros(self.views_np[v][0].shape[0], np.uint8)
        (rgb, dacc, alpha), _ = self._composite(v, theta, False, used=used)
        cache = self._used.setdefault(v, {})
        if len(cache) >= 4:  # the last few parameter vectors rendered (the accepted one among them)
            cache.pop(next(iter(cache)))
        cache[np.asarray(theta, dtype=np.float64).tobytes()] = np.flatnonzero(used)
        return rgb, np.where(alpha > 1e-6, dacc / np.maximum(alpha, 1e-6), 0.0), alpha

    def render_all(self, theta):
        """(rgb (n, 3), depth in A's units (n,), alpha (n,)) of B at each view's sampled pixels."""
        return [self._render_view(v, theta) for v in range(len(self.cams))]
    def _residual_view(self, rgb, depth, smp):
        r = [(rgb - smp["rgb"]).reshape(-1)]
        if self.depth_weight > 0:
            r.append(self.depth_weight * (depth[smp["dmask"]] / smp["depth"] - 1.0))
        return np.concatenate(r)

    def residual(self, out) -> np.ndarray:
        return np.concatenate([self._residual_view(rgb, dep, s) for (rgb, dep, _), s in zip(out, self.samples)])

    def loss(self, out) -> float:
        """Mean absolute colour residual at the sampled pixels."""
        return float(np.concatenate([np.abs(rgb - s["rgb"]).reshape(-1) for (rgb, _, _), s in zip(out, self.samples)]).mean())

    def loss_full(self, out_full) -> float:
        """Mean absolute colour residual over the whole overlap (the reported photometric loss)."""
        return float(np.concatenate([np.abs(rgb - t_rgb)[m].reshape(-1)
                                     for (rgb, _, _), (t_rgb, _), m in zip(out_full, self.target_np, self.masks)]).mean())

    def objective(self, out) -> float:
        return float(np.abs(self.residual(out)).sum())

    def linearize(self, theta):
        """Residuals at the sampled pixels and their Jacobian (forward mode through the compositor)."""
        res, jac = [], []
        key = np.asarray(theta, dtype=np.float64).tobytes()
        for v, smp in enumerate(self.samples):
            if key not in self._used.get(v, {}):
                self._render_view(v, theta)
            # only the Gaussians the sampled pixels depend on at theta (found by the render there):
            # the same pixels, at a fraction of the projection and compositing cost
            (rgb, dacc, alpha), (d_rgb, d_dacc, d_alpha) = self._composite(v, theta, True, index=self._used[v][key])
            safe = np.maximum(alpha, 1e-6)
            depth = np.where(alpha > 1e-6, dacc / safe, 0.0)
            res.append(self._residual_view(rgb, depth, smp))
            jac_view = [np.ascontiguousarray(np.swapaxes(d_rgb, 1, 2)).reshape(-1, 7)]
            if self.depth_weight > 0:
                dm = smp["dmask"]
                d_depth = (d_dacc[dm] - depth[dm, None] * d_alpha[dm]) / safe[dm, None]  # (n_d, 7)
                jac_view.append(self.depth_weight * d_depth / smp["depth"][:, None])
            jac.append(np.concatenate(jac_view))
        return np.concatenate(res), np.concatenate(jac)


def refine(model_a: GaussianModel, model_b: GaussianModel, T0: Sim3, cameras: list[Camera], *,
           pivot: torch.Tensor, extent: float, widths=(64, 128, 256), max_iters: int = 12,
           backend: str = "auto", near: float = 0.01, depth_weight: float = 1.0, step_tol: float = 5e-5,
           max_pixels: int | None = 4096, coarse_iters: int = 4, same_surface_tol: float | tuple = 0.0,
           geometry: GeometryTerm | None = None, progress=None) -> RefineResult:
    """Refine T0 (B -> A) photometrically at `cameras` (in A's frame), coarse to fine in width.

    Levenberg-Marquardt on the masked residual, reweighted (IRLS) so that it minimises L1; the
    best parameters seen are kept, and a level ends when a step no longer lowers the objective or
    every component of the proposed step is below `step_tol` (radians, log-scale and fractions of
    `extent`: 5e-5 is 0.003 deg, below what the renders resolve).
    The residual is the colour difference plus, with weight `depth_weight`, the relative
    difference of rendered depths: images alone barely constrain scale when the cameras are close
    together (scaling about a camera centre leaves its image unchanged); depth does.
    Each view's residual is taken at up to `max_pixels` pixels of the overlap, sampled where the
    image has texture (None: every pixel); the losses reported are over the whole overlap.
    Levels before the last run at most `coarse_iters` iterations: they only bring the estimate
    close (the finest level decides the result; the slow linear tail of IRLS is spent there).
    same_surface_tol > 0 keeps, per level, only pixels whose two depths agree within that relative
    tolerance: the overlap proper, not pixels where the models show different surfaces (a tuple:
    one tolerance per level, the last repeated).
    geometry (a GeometryTerm with weight > 0) adds its point-to-plane residuals between the models'
    centres to the objective, re-paired and re-standardised at each level; the losses reported stay
    photometric."""
    pivot = torch.as_tensor(pivot, dtype=torch.float64)
    pivot_np = pivot.numpy()
    geo = geometry if geometry is not None and geometry.weight > 0 else None
    history: list = []
    loss_initial, overlap, iters = None, 0.0, 0
    T_cur = T0.detach()
    level = theta = None
    shared: dict = {}
    b64 = model_b.detach().to(dtype=torch.float64)
    tols = tuple(same_surface_tol) if isinstance(same_surface_tol, (tuple, list)) else (same_surface_tol,)
    for li, width in enumerate(widths):
        # B stays in its own frame: the current estimate is folded into the cameras
        level = _Level(model_a, b64, [c.resized(width) for c in cameras], pivot, extent, backend, near,
                       depth_weight, max_pixels=max_pixels, base=T_cur, shared=shared,
                       same_surface_tol=tols[min(li, len(tols) - 1)])
        overlap = level.overlap
        if level.n_mask < 50:
            level = None
            break
        theta = np.zeros(7)
        if geo is not None:
            geo.pair(T_cur)

        def total(out, th):
            o = level.objective(out)
            return o if geo is None else o + float(np.abs(geo.residual(th, pivot_np, extent)).sum())

        out0 = level.render_all(theta)
        if geo is not None:
            geo.standardise_against(level.residual(out0))
        objective, loss = total(out0, theta), level.loss(out0)
        loss_initial = level.loss0 if loss_initial is None else loss_initial
        history.append((width, 0, loss))
        lam = 1e-4
        n_iters = max_iters if li == len(widths) - 1 else min(max_iters, coarse_iters)
        for it in range(1, n_iters + 1):
            iters += 1
            r, J = level.linearize(theta)
            if geo is not None:
                r = np.concatenate([r, geo.residual(theta, pivot_np, extent)])
                J = np.concatenate([J, geo.jacobian(theta, pivot_np, extent)])
            w = 1.0 / np.maximum(np.abs(r), _IRLS_EPS)  # IRLS: weighted least squares -> L1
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
                objective_c = total(out, cand)
                if objective_c < objective:
                    gain = objective - objective_c
                    theta0 = theta
                    theta, objective, loss, accepted = cand, objective_c, level.loss(out), True
                    lam = max(lam / 4, 1e-7)
                    # IRLS on L1 converges linearly along a steady direction: try the step made longer
                    for factor in _EXTRAPOLATE:
                        cand = theta0 + factor * step
                        out = level.render_all(cand)
                        objective_c = total(out, cand)
                        if objective_c >= objective:
                            break
                        gain += objective - objective_c
                        theta, objective, loss = cand, objective_c, level.loss(out)
                    break
                lam *= 10
            history.append((width, it, loss))
            if progress is not None:
                progress(width, it, loss)
            if converged or not accepted or gain < 1e-5 * objective:
                break
        T_cur = (delta_sim3(theta, pivot, extent) @ T_cur).detach()
    final = history[-1][2] if history else math.nan
    if level is not None:  # the reported loss: over the finest level's whole overlap
        final = level.loss_full(level.render_full(theta))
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
