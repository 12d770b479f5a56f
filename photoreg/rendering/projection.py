"""EWA projection of 3D Gaussians to screen-space 2D Gaussians (differentiable, pure torch)."""

from __future__ import annotations

from dataclasses import dataclass

import math

import torch

from ..camera import Camera
from ..geometry.rotation import quat_to_matrix
from ..geometry.sh import eval_sh

EPS2D = 0.3  # pixel-space low-pass added to every 2D covariance, as in 3DGS and gsplat


@dataclass
class Projected:
    means2d: torch.Tensor  # (M, 2) pixels
    conics: torch.Tensor  # (M, 3) inverse 2D covariance (a, b, c)
    colors: torch.Tensor  # (M, 3)
    opacities: torch.Tensor  # (M,)
    depths: torch.Tensor  # (M,) camera z
    radii: torch.Tensor  # (M,) pixel radius, float
    index: torch.Tensor  # (M,) which input Gaussians these are


def frustum_cull(means: torch.Tensor, camera: Camera, near: float, margin: float = 0.15) -> torch.Tensor:
    """Indices of Gaussians whose centre is in front of the camera and near its field of view.

    The margin (a fraction of the image) keeps large Gaussians centred just outside the image."""
    with torch.no_grad():
        R = camera.R.to(means.dtype)
        pc = means.detach() @ R.T + camera.t.to(means.dtype)
        z = pc[:, 2]
        zs = z.clamp_min(1e-12)
        u = camera.fx * pc[:, 0] / zs + camera.cx
        v = camera.fy * pc[:, 1] / zs + camera.cy
        mw, mh = margin * camera.width, margin * camera.height
        keep = (z > near) & (u > -mw) & (u < camera.width + mw) & (v > -mh) & (v < camera.height + mh)
        return torch.nonzero(keep).squeeze(1)


def covariances(quats, log_scales) -> torch.Tensor:
    """World-space 3x3 covariances R S S R^T of Gaussians."""
    M = quat_to_matrix(quats) * torch.exp(log_scales)[:, None, :]
    return M @ M.transpose(1, 2)


def project_covariances(means, cov_world, sh, R, t, intrinsics, *, near: float = 0.01):
    """The core of the projection, with the world-to-camera pose (R, t) as tensors.

    Differentiable (also in forward mode) in every tensor argument, so a pose can carry tangents.
    intrinsics = (fx, fy, cx, cy, width, height). Returns means2d, conics, colors, depths, radii.

    When nothing needs a derivative (no autograd graph, no forward-mode or functorch tangents) and
    the inputs are float64 CPU tensors, one fused numba kernel computes the same expressions in the
    same order (see `_project_kernel`): photometric refinement calls this ~15 times per view and
    iteration, where the chain of torch ops below costs ~10x more."""
    if _fast_path_ok(means, cov_world, sh, R, t):
        return _project_covariances_numba(means, cov_world, sh, R, t, intrinsics, near)
    return _project_covariances_torch(means, cov_world, sh, R, t, intrinsics, near=near)


def _project_covariances_torch(means, cov_world, sh, R, t, intrinsics, *, near: float = 0.01):
    fx, fy, cx, cy, width, height = intrinsics
    pc = means @ R.T + t
    x, y, z = pc.unbind(1)
    z = z.clamp_min(near)
    # R Sigma R^T, then the EWA Jacobian, written out elementwise: much faster than batched 3x3 products
    cov_cam = torch.einsum("ij,njk,lk->nil", R, cov_world, R)
    c00, c01, c02 = cov_cam[:, 0, 0], cov_cam[:, 0, 1], cov_cam[:, 0, 2]
    c11, c12, c22 = cov_cam[:, 1, 1], cov_cam[:, 1, 2], cov_cam[:, 2, 2]

    # clamp the Jacobian's view angle (as gsplat does) for Gaussians far outside the image
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.clamp(x / z, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = z * torch.clamp(y / z, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    j00, j02 = fx / z, -fx * tx / (z * z)
    j11, j12 = fy / z, -fy * ty / (z * z)
    a = j00 * j00 * c00 + 2 * j00 * j02 * c02 + j02 * j02 * c22 + EPS2D
    b = j00 * j11 * c01 + j00 * j12 * c02 + j02 * j11 * c12 + j02 * j12 * c22
    c = j11 * j11 * c11 + 2 * j11 * j12 * c12 + j12 * j12 * c22 + EPS2D
    det = a * c - b * b
    ok = det > 0
    det_safe = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
    radii = torch.ceil(3.0 * torch.sqrt(lam)).detach()
    radii = torch.where(ok, radii, torch.zeros_like(radii))

    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=1)
    on_screen = (means2d[:, 0] + radii > 0) & (means2d[:, 0] - radii < width) & \
                (means2d[:, 1] + radii > 0) & (means2d[:, 1] - radii < height)
    radii = torch.where(on_screen, radii, torch.zeros_like(radii))

    center = -(R.T @ t)
    dirs = means - center
    dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-12)
    colors = torch.clamp_min(eval_sh(sh, dirs) + 0.5, 0.0)
    return means2d, conics, colors, z, radii


# --------------------------------------------------------------------------------------------
# fused numba fast path of project_covariances (no derivatives needed, float64 CPU tensors)
# --------------------------------------------------------------------------------------------

try:
    import numba as _numba
    import numpy as _np
except ImportError:  # pragma: no cover - numba is a dependency, but the torch path needs none
    _numba = None

FAST_PATH_MIN = 256  # below this many Gaussians the torch ops' fixed costs are small anyway


def _fast_path_ok(*tensors) -> bool:
    if _numba is None or tensors[0].shape[0] < FAST_PATH_MIN:
        return False
    if torch.autograd.forward_ad._current_level >= 0:  # inside a forward-mode AD level
        return False
    grad = torch.is_grad_enabled()
    for x in tensors:
        if type(x) is not torch.Tensor or x.dtype != torch.float64 or x.device.type != "cpu":
            return False
        if (grad and x.requires_grad) or torch._C._functorch.is_functorch_wrapped_tensor(x):
            return False
    return True


if _numba is not None:
    from ..geometry.sh import C0 as _C0, C1 as _C1, C2 as _C2, C3 as _C3

    _C2_0, _C2_1, _C2_2, _C2_3, _C2_4 = _C2
    _C3_0, _C3_1, _C3_2, _C3_3, _C3_4, _C3_5, _C3_6 = _C3

    @_numba.njit(parallel=True, cache=True)
    def _project_kernel(means, cov, sh, R, t, center, fx, fy, cx, cy, width, height, near,
                        lim_x_lo, lim_x_hi, lim_y_lo, lim_y_hi, eps2d,
                        means2d, conics, colors, depths, radii):
        """project_covariances, one Gaussian per iteration, the torch path's expressions in order."""
        n = means.shape[0]
        K = sh.shape[1]
        for g in _numba.prange(n):
            m0 = means[g, 0]
            m1 = means[g, 1]
            m2 = means[g, 2]
            x = m0 * R[0, 0] + m1 * R[0, 1] + m2 * R[0, 2] + t[0]
            y = m0 * R[1, 0] + m1 * R[1, 1] + m2 * R[1, 2] + t[1]
            z = m0 * R[2, 0] + m1 * R[2, 1] + m2 * R[2, 2] + t[2]
            if z < near:  # clamp_min (NaN stays NaN)
                z = near
            # R Sigma R^T: first U = R Sigma, then U R^T (einsum's left-to-right contraction)
            u00 = R[0, 0] * cov[g, 0, 0] + R[0, 1] * cov[g, 1, 0] + R[0, 2] * cov[g, 2, 0]
            u01 = R[0, 0] * cov[g, 0, 1] + R[0, 1] * cov[g, 1, 1] + R[0, 2] * cov[g, 2, 1]
            u02 = R[0, 0] * cov[g, 0, 2] + R[0, 1] * cov[g, 1, 2] + R[0, 2] * cov[g, 2, 2]
            u10 = R[1, 0] * cov[g, 0, 0] + R[1, 1] * cov[g, 1, 0] + R[1, 2] * cov[g, 2, 0]
            u11 = R[1, 0] * cov[g, 0, 1] + R[1, 1] * cov[g, 1, 1] + R[1, 2] * cov[g, 2, 1]
            u12 = R[1, 0] * cov[g, 0, 2] + R[1, 1] * cov[g, 1, 2] + R[1, 2] * cov[g, 2, 2]
            u20 = R[2, 0] * cov[g, 0, 0] + R[2, 1] * cov[g, 1, 0] + R[2, 2] * cov[g, 2, 0]
            u21 = R[2, 0] * cov[g, 0, 1] + R[2, 1] * cov[g, 1, 1] + R[2, 2] * cov[g, 2, 1]
            u22 = R[2, 0] * cov[g, 0, 2] + R[2, 1] * cov[g, 1, 2] + R[2, 2] * cov[g, 2, 2]
            c00 = u00 * R[0, 0] + u01 * R[0, 1] + u02 * R[0, 2]
            c01 = u00 * R[1, 0] + u01 * R[1, 1] + u02 * R[1, 2]
            c02 = u00 * R[2, 0] + u01 * R[2, 1] + u02 * R[2, 2]
            c11 = u10 * R[1, 0] + u11 * R[1, 1] + u12 * R[1, 2]
            c12 = u10 * R[2, 0] + u11 * R[2, 1] + u12 * R[2, 2]
            c22 = u20 * R[2, 0] + u21 * R[2, 1] + u22 * R[2, 2]
            vx = x / z
            if vx < lim_x_lo:
                vx = lim_x_lo
            elif vx > lim_x_hi:
                vx = lim_x_hi
            vy = y / z
            if vy < lim_y_lo:
                vy = lim_y_lo
            elif vy > lim_y_hi:
                vy = lim_y_hi
            tx = z * vx
            ty = z * vy
            zz2 = z * z
            j00 = fx / z
            j02 = -fx * tx / zz2
            j11 = fy / z
            j12 = -fy * ty / zz2
            a = j00 * j00 * c00 + 2.0 * j00 * j02 * c02 + j02 * j02 * c22 + eps2d
            b = j00 * j11 * c01 + j00 * j12 * c02 + j02 * j11 * c12 + j02 * j12 * c22
            c = j11 * j11 * c11 + 2.0 * j11 * j12 * c12 + j12 * j12 * c22 + eps2d
            det = a * c - b * b
            ok = det > 0.0
            det_safe = det if ok else 1.0
            conics[g, 0] = c / det_safe
            conics[g, 1] = -b / det_safe
            conics[g, 2] = a / det_safe
            mid = 0.5 * (a + c)
            disc = mid * mid - det
            if disc < 0.1:  # clamp(min=0.1) (NaN stays NaN)
                disc = 0.1
            lam = mid + math.sqrt(disc)
            r = _np.ceil(3.0 * math.sqrt(lam)) if ok else 0.0
            u = fx * x / z + cx
            v = fy * y / z + cy
            if not ((u + r > 0.0) and (u - r < width) and (v + r > 0.0) and (v - r < height)):
                r = 0.0
            means2d[g, 0] = u
            means2d[g, 1] = v
            depths[g] = z
            radii[g] = r
            # view direction and spherical-harmonic colour
            d0 = m0 - center[0]
            d1 = m1 - center[1]
            d2 = m2 - center[2]
            nrm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if nrm < 1e-12:
                nrm = 1e-12
            d0 = d0 / nrm
            d1 = d1 / nrm
            d2 = d2 / nrm
            for ch in range(3):
                acc = _C0 * sh[g, 0, ch]
                if K > 1:
                    acc += -_C1 * d1 * sh[g, 1, ch]
                    acc += _C1 * d2 * sh[g, 2, ch]
                    acc += -_C1 * d0 * sh[g, 3, ch]
                if K > 4:
                    xx = d0 * d0
                    yy = d1 * d1
                    zz = d2 * d2
                    acc += _C2_0 * d0 * d1 * sh[g, 4, ch]
                    acc += _C2_1 * d1 * d2 * sh[g, 5, ch]
                    acc += _C2_2 * (2.0 * zz - xx - yy) * sh[g, 6, ch]
                    acc += _C2_3 * d0 * d2 * sh[g, 7, ch]
                    acc += _C2_4 * (xx - yy) * sh[g, 8, ch]
                    if K > 9:
                        acc += _C3_0 * d1 * (3.0 * xx - yy) * sh[g, 9, ch]
                        acc += _C3_1 * d0 * d1 * d2 * sh[g, 10, ch]
                        acc += _C3_2 * d1 * (4.0 * zz - xx - yy) * sh[g, 11, ch]
                        acc += _C3_3 * d2 * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[g, 12, ch]
                        acc += _C3_4 * d0 * (4.0 * zz - xx - yy) * sh[g, 13, ch]
                        acc += _C3_5 * d2 * (xx - yy) * sh[g, 14, ch]
                        acc += _C3_6 * d0 * (xx - 3.0 * yy) * sh[g, 15, ch]
                col = acc + 0.5
                colors[g, ch] = col if not (col < 0.0) else 0.0  # clamp_min(0) (NaN stays NaN)


def _project_covariances_numba(means, cov_world, sh, R, t, intrinsics, near):
    from ..geometry.sh import sh_degree

    fx, fy, cx, cy, width, height = (float(v) for v in intrinsics)
    n, K = means.shape[0], sh.shape[1]
    sh_degree(K)  # the same ValueError as the torch path for a bad coefficient count
    if sh.dim() != 3 or sh.shape[0] != n or sh.shape[2] != 3 or cov_world.shape != (n, 3, 3):
        return _project_covariances_torch(means, cov_world, sh, R, t, intrinsics, near=near)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    c = lambda x: _np.ascontiguousarray(x.detach().numpy())  # noqa: E731
    Rn, tn = c(R), c(t)
    center = -(Rn.T @ tn)
    means2d = _np.empty((n, 2))
    conics = _np.empty((n, 3))
    colors = _np.empty((n, 3))
    depths = _np.empty(n)
    radii = _np.empty(n)
    from .numba_backend import _threads_for

    with _threads_for(4 * n):
        _project_kernel(c(means), c(cov_world), c(sh), Rn, tn, center, fx, fy, cx, cy, width, height, float(near),
                        -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x,
                        -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y, EPS2D,
                        means2d, conics, colors, depths, radii)
    f = torch.from_numpy
    return f(means2d), f(conics), f(colors), f(depths), f(radii)


def intrinsics_of(camera: Camera) -> tuple:
    return (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)


def project(means, quats, log_scales, opacity_logits, sh, camera: Camera, *, near: float = 0.01,
            cull: bool = True) -> Projected:
    """Project Gaussians into `camera`. Gaussians behind the near plane or off-screen are dropped."""
    dtype = means.dtype
    index = frustum_cull(means, camera, near) if cull else torch.arange(means.shape[0])
    means, quats, log_scales = means[index], quats[index], log_scales[index]
    opacity_logits, sh = opacity_logits[index], sh[index]
    means2d, conics, colors, z, radii = project_covariances(
        means, covariances(quats, log_scales), sh, camera.R.to(dtype), camera.t.to(dtype),
        intrinsics_of(camera), near=near)
    return Projected(means2d, conics, colors, torch.sigmoid(opacity_logits), z, radii, index)
