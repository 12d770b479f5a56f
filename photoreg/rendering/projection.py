"""EWA projection of 3D Gaussians to screen-space 2D Gaussians (differentiable, pure torch; numba fast
paths when no derivative is needed)."""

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
    the inputs are float32/float64 CPU tensors, one numba kernel computes the same expressions in
    the same order (see the fast-path notes below): photometric refinement calls this ~15 times per
    view and iteration, where the chain of torch ops below costs 5-20x more."""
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
# numba fast paths (nothing needs a derivative; float32 or float64 CPU tensors)
#
# The kernels evaluate the torch path's expressions one Gaussian at a time, in the same order and
# in the input dtype (every constant is passed in that dtype: a float32 input is computed in
# float32 arithmetic, as torch does). The small matrix products follow what torch 2.13 (MKL) does
# on CPU, measured: `means @ R.T`, the covariance einsum and the 3-vector norms are sequential
# fused multiply-adds (_fma); the batched M @ M^T, the SH einsum and the quaternion (4-vector)
# norm are sequential plain products and sums; `fx / z` is z.reciprocal() * fx; exp() and
# sigmoid() stay in torch. On the Intel Xeon (AVX-512) where this was measured the outputs were then
# bitwise those of the torch path (benchmarks/register.py --check compares the two paths), but that is
# not a property of the code: torch/MKL picks its kernels per instruction set, and on an AMD EPYC (AVX2)
# the two paths differ by a few ulp (7.6e-6 px in means2d near 73 px, 2.4e-7 in depths, ~4 eps * max|v|
# in the conics). Rely on agreement to float32 rounding only
# (tests/test_render.py::test_projection_fast_path_matches_torch_path_to_float32_rounding).
# --------------------------------------------------------------------------------------------

try:
    import numba as _numba
    import numpy as _np
except ImportError:  # pragma: no cover - numba is a dependency, but the torch path needs none
    _numba = None

FAST_PATH_MIN = 256  # below this many Gaussians the torch ops' fixed costs are small anyway
# Below this many Gaussians the kernels run on one thread (~50 ns per Gaussian): waking a second
# thread costs more than it saves, and on a busy machine each parallel region can wait a whole
# scheduler tick (4 ms) for its second thread.
PARALLEL_MIN = 400_000


def _fast_path_ok(*tensors) -> bool:
    if _numba is None or tensors[0].shape[0] < FAST_PATH_MIN:
        return False
    if torch.autograd.forward_ad._current_level >= 0:  # inside a forward-mode AD level
        return False
    grad = torch.is_grad_enabled()
    dtype = tensors[0].dtype
    if dtype not in (torch.float32, torch.float64):
        return False
    for x in tensors:
        if type(x) is not torch.Tensor or x.dtype != dtype or x.device.type != "cpu":
            return False
        if (grad and x.requires_grad) or torch._C._functorch.is_functorch_wrapped_tensor(x):
            return False
    return True


# indices into the constants array (one array in the input dtype, so float32 stays float32)
(_K_ZERO, _K_HALF, _K_ONE, _K_TWO, _K_THREE, _K_FOUR, _K_TENTH, _K_TINY, _K_EPS2D, _K_FX, _K_FY, _K_CX,
 _K_CY, _K_W, _K_H, _K_NEAR, _K_XLO, _K_XHI, _K_YLO, _K_YHI, _K_MW, _K_MH, _K_WMW, _K_HMH, _K_ZEPS,
 _K_C0, _K_C1, _K_NC1) = range(28)
_K_C2 = 28  # 5 entries
_K_C3 = 33  # 7 entries
_K_LEN = 40


def _constants(intrinsics, near, dtype, margin=0.15):
    from ..geometry.sh import C0, C1, C2, C3

    fx, fy, cx, cy, width, height = (float(v) for v in intrinsics)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    mw, mh = margin * width, margin * height
    k = [0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 0.1, 1e-12, EPS2D, fx, fy, cx, cy, width, height, float(near),
         -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x,
         -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y,
         -mw, -mh, width + mw, height + mh, 1e-12, C0, C1, -C1, *C2, *C3]
    assert len(k) == _K_LEN
    return _np.array(k, dtype=dtype)


if _numba is not None:
    from numba.extending import intrinsic as _intrinsic

    _njit = _numba.njit

    @_intrinsic
    def _fma(typingctx, a, b, c):
        """a * b + c rounded once (llvm.fma), as MKL's small matrix products compute."""
        sig = a(a, a, a)

        def codegen(context, builder, signature, args):
            return builder.fma(*args)

        return sig, codegen

    @_njit(cache=True, inline="always")
    def _dot3(a0, a1, a2, b0, b1, b2):
        return _fma(a2, b2, _fma(a1, b1, a0 * b0))

    @_njit(cache=True, inline="always")
    def _project_one(m0, m1, m2, s00, s01, s02, s10, s11, s12, s20, s21, s22, R, t, center, k, sh, gs, g,
                     means2d, conics, colors, depths, radii):
        """Project Gaussian (mean m, world covariance s) into row g of the outputs; sh row gs."""
        x = _dot3(m0, m1, m2, R[0, 0], R[0, 1], R[0, 2]) + t[0]
        y = _dot3(m0, m1, m2, R[1, 0], R[1, 1], R[1, 2]) + t[1]
        z = _dot3(m0, m1, m2, R[2, 0], R[2, 1], R[2, 2]) + t[2]
        if z < k[_K_NEAR]:  # clamp_min (NaN stays NaN)
            z = k[_K_NEAR]
        # R Sigma R^T: first U = R Sigma, then U R^T (einsum's left-to-right contraction)
        u00 = _dot3(R[0, 0], R[0, 1], R[0, 2], s00, s10, s20)
        u01 = _dot3(R[0, 0], R[0, 1], R[0, 2], s01, s11, s21)
        u02 = _dot3(R[0, 0], R[0, 1], R[0, 2], s02, s12, s22)
        u10 = _dot3(R[1, 0], R[1, 1], R[1, 2], s00, s10, s20)
        u11 = _dot3(R[1, 0], R[1, 1], R[1, 2], s01, s11, s21)
        u12 = _dot3(R[1, 0], R[1, 1], R[1, 2], s02, s12, s22)
        u20 = _dot3(R[2, 0], R[2, 1], R[2, 2], s00, s10, s20)
        u21 = _dot3(R[2, 0], R[2, 1], R[2, 2], s01, s11, s21)
        u22 = _dot3(R[2, 0], R[2, 1], R[2, 2], s02, s12, s22)
        c00 = _dot3(u00, u01, u02, R[0, 0], R[0, 1], R[0, 2])
        c01 = _dot3(u00, u01, u02, R[1, 0], R[1, 1], R[1, 2])
        c02 = _dot3(u00, u01, u02, R[2, 0], R[2, 1], R[2, 2])
        c11 = _dot3(u10, u11, u12, R[1, 0], R[1, 1], R[1, 2])
        c12 = _dot3(u10, u11, u12, R[2, 0], R[2, 1], R[2, 2])
        c22 = _dot3(u20, u21, u22, R[2, 0], R[2, 1], R[2, 2])
        vx = x / z
        if vx < k[_K_XLO]:
            vx = k[_K_XLO]
        elif vx > k[_K_XHI]:
            vx = k[_K_XHI]
        vy = y / z
        if vy < k[_K_YLO]:
            vy = k[_K_YLO]
        elif vy > k[_K_YHI]:
            vy = k[_K_YHI]
        tx = z * vx
        ty = z * vy
        fx = k[_K_FX]
        fy = k[_K_FY]
        two = k[_K_TWO]
        zz2 = z * z
        rz = k[_K_ONE] / z  # torch evaluates `fx / z` as z.reciprocal() * fx
        j00 = rz * fx
        j02 = -fx * tx / zz2
        j11 = rz * fy
        j12 = -fy * ty / zz2
        a = j00 * j00 * c00 + two * j00 * j02 * c02 + j02 * j02 * c22 + k[_K_EPS2D]
        b = j00 * j11 * c01 + j00 * j12 * c02 + j02 * j11 * c12 + j02 * j12 * c22
        c = j11 * j11 * c11 + two * j11 * j12 * c12 + j12 * j12 * c22 + k[_K_EPS2D]
        det = a * c - b * b
        ok = det > k[_K_ZERO]
        det_safe = det if ok else k[_K_ONE]
        conics[g, 0] = c / det_safe
        conics[g, 1] = -b / det_safe
        conics[g, 2] = a / det_safe
        mid = k[_K_HALF] * (a + c)
        disc = mid * mid - det
        if disc < k[_K_TENTH]:  # clamp(min=0.1) (NaN stays NaN)
            disc = k[_K_TENTH]
        lam = mid + math.sqrt(disc)
        r = _np.ceil(k[_K_THREE] * math.sqrt(lam)) if ok else k[_K_ZERO]
        u = fx * x / z + k[_K_CX]
        v = fy * y / z + k[_K_CY]
        if not ((u + r > k[_K_ZERO]) and (u - r < k[_K_W]) and (v + r > k[_K_ZERO]) and (v - r < k[_K_H])):
            r = k[_K_ZERO]
        means2d[g, 0] = u
        means2d[g, 1] = v
        depths[g] = z
        radii[g] = r
        # view direction and spherical-harmonic colour (3DGS basis, see geometry/sh.py)
        d0 = m0 - center[0]
        d1 = m1 - center[1]
        d2 = m2 - center[2]
        nrm = math.sqrt(_dot3(d0, d1, d2, d0, d1, d2))
        if nrm < k[_K_TINY]:
            nrm = k[_K_TINY]
        d0 = d0 / nrm
        d1 = d1 / nrm
        d2 = d2 / nrm
        # the basis values once (each is rounded as sh_basis() rounds it), then per channel the
        # einsum's sequential sum of basis * coefficient
        K = sh.shape[1]
        zero = k[_K_ZERO]
        b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = zero
        b9 = b10 = b11 = b12 = b13 = b14 = b15 = zero
        if K > 1:
            b1 = k[_K_NC1] * d1
            b2 = k[_K_C1] * d2
            b3 = k[_K_NC1] * d0
        if K > 4:
            xx = d0 * d0
            yy = d1 * d1
            zz = d2 * d2
            b4 = k[_K_C2] * d0 * d1
            b5 = k[_K_C2 + 1] * d1 * d2
            b6 = k[_K_C2 + 2] * (two * zz - xx - yy)
            b7 = k[_K_C2 + 3] * d0 * d2
            b8 = k[_K_C2 + 4] * (xx - yy)
            if K > 9:
                three = k[_K_THREE]
                four = k[_K_FOUR]
                b9 = k[_K_C3] * d1 * (three * xx - yy)
                b10 = k[_K_C3 + 1] * d0 * d1 * d2
                b11 = k[_K_C3 + 2] * d1 * (four * zz - xx - yy)
                b12 = k[_K_C3 + 3] * d2 * (two * zz - three * xx - three * yy)
                b13 = k[_K_C3 + 4] * d0 * (four * zz - xx - yy)
                b14 = k[_K_C3 + 5] * d2 * (xx - yy)
                b15 = k[_K_C3 + 6] * d0 * (xx - three * yy)
        for ch in range(3):
            acc = k[_K_C0] * sh[gs, 0, ch]
            if K > 1:
                acc += b1 * sh[gs, 1, ch]
                acc += b2 * sh[gs, 2, ch]
                acc += b3 * sh[gs, 3, ch]
            if K > 4:
                acc += b4 * sh[gs, 4, ch]
                acc += b5 * sh[gs, 5, ch]
                acc += b6 * sh[gs, 6, ch]
                acc += b7 * sh[gs, 7, ch]
                acc += b8 * sh[gs, 8, ch]
                if K > 9:
                    acc += b9 * sh[gs, 9, ch]
                    acc += b10 * sh[gs, 10, ch]
                    acc += b11 * sh[gs, 11, ch]
                    acc += b12 * sh[gs, 12, ch]
                    acc += b13 * sh[gs, 13, ch]
                    acc += b14 * sh[gs, 14, ch]
                    acc += b15 * sh[gs, 15, ch]
            col = acc + k[_K_HALF]
            colors[g, ch] = col if not (col < k[_K_ZERO]) else k[_K_ZERO]  # clamp_min(0), NaN stays

    @_njit(parallel=True, cache=True)
    def _project_cov_kernel(means, cov, sh, R, t, center, k, means2d, conics, colors, depths, radii):
        """project_covariances for Gaussians with given world covariances."""
        for g in _numba.prange(means.shape[0]):
            _project_one(means[g, 0], means[g, 1], means[g, 2], cov[g, 0, 0], cov[g, 0, 1], cov[g, 0, 2],
                         cov[g, 1, 0], cov[g, 1, 1], cov[g, 1, 2], cov[g, 2, 0], cov[g, 2, 1], cov[g, 2, 2],
                         R, t, center, k, sh, g, g, means2d, conics, colors, depths, radii)

    @_njit(parallel=True, cache=True)
    def _project_fd_kernel(means, cov, sh, Rs, ts, centers, zscale, k, inv_h, means2d, conics, colors, depths,
                           radii, d_means2d, d_conics, d_colors, d_depths, d_radii):
        """Projection at pose 0 and forward-difference tangents along poses 1..P (divided by the step
        inv_h = 1/h), in one pass over the Gaussians; depths are multiplied by zscale[pose]."""
        P = Rs.shape[0] - 1
        for g in _numba.prange(means.shape[0]):
            m0, m1, m2 = means[g, 0], means[g, 1], means[g, 2]
            s00, s01, s02 = cov[g, 0, 0], cov[g, 0, 1], cov[g, 0, 2]
            s10, s11, s12 = cov[g, 1, 0], cov[g, 1, 1], cov[g, 1, 2]
            s20, s21, s22 = cov[g, 2, 0], cov[g, 2, 1], cov[g, 2, 2]
            z0 = depths[g]  # (set at p = 0)
            # one call site for pose 0 and the tangent poses: each call of the inlined projection is
            # compiled again (two sites took 13.6 s of a first run's numba compilation)
            for p in range(P + 1):
                if p == 0:
                    o2, oc, ocol, od, orad = means2d, conics, colors, depths, radii
                else:
                    o2, oc, ocol, od, orad = d_means2d[p - 1], d_conics[p - 1], d_colors[p - 1], d_depths[p - 1], d_radii
                _project_one(m0, m1, m2, s00, s01, s02, s10, s11, s12, s20, s21, s22, Rs[p], ts[p], centers[p], k,
                             sh, g, g, o2, oc, ocol, od, orad)
                if p == 0:
                    z0 = depths[g] * zscale[0]
                    depths[g] = z0
                    continue
                q = p - 1
                for c in range(2):
                    d_means2d[q, g, c] = (d_means2d[q, g, c] - means2d[g, c]) * inv_h
                for c in range(3):
                    d_conics[q, g, c] = (d_conics[q, g, c] - conics[g, c]) * inv_h
                    d_colors[q, g, c] = (d_colors[q, g, c] - colors[g, c]) * inv_h
                d_depths[q, g] = (d_depths[q, g] * zscale[q + 1] - z0) * inv_h

    @_njit(parallel=True, cache=True)
    def _cull_kernel(means, R, t, k, keep):
        """frustum_cull's test per Gaussian (keep[g] = 1 or 0)."""
        for g in _numba.prange(means.shape[0]):
            m0 = means[g, 0]
            m1 = means[g, 1]
            m2 = means[g, 2]
            x = _dot3(m0, m1, m2, R[0, 0], R[0, 1], R[0, 2]) + t[0]
            y = _dot3(m0, m1, m2, R[1, 0], R[1, 1], R[1, 2]) + t[1]
            z = _dot3(m0, m1, m2, R[2, 0], R[2, 1], R[2, 2]) + t[2]
            zs = z if not (z < k[_K_ZEPS]) else k[_K_ZEPS]
            u = k[_K_FX] * x / zs + k[_K_CX]
            v = k[_K_FY] * y / zs + k[_K_CY]
            keep[g] = (z > k[_K_NEAR]) and (u > k[_K_MW]) and (u < k[_K_WMW]) and (v > k[_K_MH]) and (v < k[_K_HMH])

    @_njit(parallel=True, cache=True)
    def _project_full_kernel(means, quats, scales, sh, index, R, t, center, k,
                             means2d, conics, colors, depths, radii):
        """covariances() of the Gaussians `index` and their projection (row g <- Gaussian index[g]);
        scales[g] = exp(log_scales[index[g]]) (torch's exp)."""
        one = k[_K_ONE]
        two = k[_K_TWO]
        for g in _numba.prange(index.shape[0]):
            i = index[g]
            qw = quats[i, 0]
            qx = quats[i, 1]
            qy = quats[i, 2]
            qz = quats[i, 3]
            qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)  # torch's 4-norm: plain sums
            w = qw / qn
            x = qx / qn
            y = qy / qn
            z = qz / qn
            sx = scales[g, 0]
            sy = scales[g, 1]
            sz = scales[g, 2]
            # M = rotation * scales (column j scaled by s_j); Sigma = M M^T
            a00 = (one - two * (y * y + z * z)) * sx
            a01 = (two * (x * y - w * z)) * sy
            a02 = (two * (x * z + w * y)) * sz
            a10 = (two * (x * y + w * z)) * sx
            a11 = (one - two * (x * x + z * z)) * sy
            a12 = (two * (y * z - w * x)) * sz
            a20 = (two * (x * z - w * y)) * sx
            a21 = (two * (y * z + w * x)) * sy
            a22 = (one - two * (x * x + y * y)) * sz
            s00 = a00 * a00 + a01 * a01 + a02 * a02
            s01 = a00 * a10 + a01 * a11 + a02 * a12
            s02 = a00 * a20 + a01 * a21 + a02 * a22
            s11 = a10 * a10 + a11 * a11 + a12 * a12
            s12 = a10 * a20 + a11 * a21 + a12 * a22
            s22 = a20 * a20 + a21 * a21 + a22 * a22
            _project_one(means[i, 0], means[i, 1], means[i, 2], s00, s01, s02, s01, s11, s12, s02, s12, s22,
                         R, t, center, k, sh, i, g, means2d, conics, colors, depths, radii)


def _np_of(x, dtype):
    return _np.ascontiguousarray(x.detach().numpy(), dtype=dtype)


def _pose(R, t, dtype):
    """World-to-camera pose in `dtype` (torch) as numpy, and the camera centre -(R^T t)."""
    Rt, tt = torch.as_tensor(R).to(dtype), torch.as_tensor(t).to(dtype)
    npd = _np.float64 if dtype == torch.float64 else _np.float32
    center = -(Rt.T @ tt)
    return _np_of(Rt, npd), _np_of(tt, npd), _np_of(center, npd)


def _outputs(n, dtype):
    return (_np.empty((n, 2), dtype), _np.empty((n, 3), dtype), _np.empty((n, 3), dtype), _np.empty(n, dtype),
            _np.empty(n, dtype))


def _threads(n):
    from .numba_backend import _threads_for

    return _threads_for(n if n >= PARALLEL_MIN else 0)


def _project_covariances_numba(means, cov_world, sh, R, t, intrinsics, near):
    from ..geometry.sh import sh_degree

    n, K = means.shape[0], sh.shape[1]
    if (sh.dim() != 3 or sh.shape[0] != n or sh.shape[2] != 3 or cov_world.shape != (n, 3, 3)
            or means.shape != (n, 3)):
        return _project_covariances_torch(means, cov_world, sh, R, t, intrinsics, near=near)
    sh_degree(K)  # the same ValueError as the torch path for a bad coefficient count
    dt = _np.float64 if means.dtype == torch.float64 else _np.float32
    Rn, tn, center = _pose(R, t, means.dtype)
    out = _outputs(n, dt)
    with _threads(n):
        _project_cov_kernel(_np_of(means, dt), _np_of(cov_world, dt), _np_of(sh, dt), Rn, tn, center,
                            _constants(intrinsics, near, dt), *out)
    return tuple(torch.from_numpy(o) for o in out)


def project_pose_tangents(means, cov_world, sh, Rs, ts, zscale, intrinsics, *, near: float, step: float):
    """project_covariances (float64 numpy in and out) at the world-to-camera pose (Rs[0], ts[0]), and
    the forward-difference tangents (pose q minus pose 0) / step along poses 1..P, depths times
    zscale[q]: one pass over the Gaussians instead of P + 1. Returns (means2d, conics, colors,
    depths, radii) and the tangents (d_means2d (P, N, 2), d_conics, d_colors, d_depths (P, N))."""
    f = lambda x: _np.ascontiguousarray(x, dtype=_np.float64)  # noqa: E731
    means, cov_world, sh, Rs, ts, zscale = map(f, (means, cov_world, sh, Rs, ts, zscale))
    n, P = means.shape[0], Rs.shape[0] - 1
    centers = -_np.einsum("pji,pj->pi", Rs, ts)
    base = _outputs(n, _np.float64)
    tang = (_np.empty((P, n, 2)), _np.empty((P, n, 3)), _np.empty((P, n, 3)), _np.empty((P, n)))
    with _threads(n * (P + 1)):
        _project_fd_kernel(means, cov_world, sh, Rs, ts, centers, zscale, _constants(intrinsics, near, _np.float64),
                           1.0 / step, *base, *tang, _np.empty(n))
    return base, tang


def _project_numba(means, quats, log_scales, opacity_logits, sh, camera, near, cull):
    from ..geometry.sh import sh_degree

    n = means.shape[0]
    dt = _np.float64 if means.dtype == torch.float64 else _np.float32
    sh_degree(sh.shape[1])
    k = _constants(intrinsics_of(camera), near, dt)
    Rn, tn, center = _pose(camera.R, camera.t, means.dtype)
    m = _np_of(means, dt)
    with _threads(n):
        if cull:
            keep = _np.empty(n, _np.bool_)
            _cull_kernel(m, Rn, tn, k, keep)
            index = _np.flatnonzero(keep)
        else:
            index = _np.arange(n)
        out = _outputs(index.shape[0], dt)
        index_t = torch.from_numpy(index)
        scales = _np_of(torch.exp(log_scales.detach()[index_t]), dt)
        _project_full_kernel(m, _np_of(quats, dt), scales, _np_of(sh, dt), index, Rn, tn, center, k, *out)
    index = index_t
    means2d, conics, colors, z, radii = (torch.from_numpy(o) for o in out)
    return Projected(means2d, conics, colors, torch.sigmoid(opacity_logits[index]), z, radii, index)


def intrinsics_of(camera: Camera) -> tuple:
    return (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)


def project(means, quats, log_scales, opacity_logits, sh, camera: Camera, *, near: float = 0.01,
            cull: bool = True) -> Projected:
    """Project Gaussians into `camera`. Gaussians behind the near plane or off-screen are dropped."""
    if (_fast_path_ok(means, quats, log_scales, opacity_logits, sh) and sh.dim() == 3 and sh.shape[2] == 3
            and means.shape[1:] == (3,) and quats.shape[1:] == (4,) and log_scales.shape[1:] == (3,)):
        return _project_numba(means, quats, log_scales, opacity_logits, sh, camera, near, cull)
    dtype = means.dtype
    index = frustum_cull(means, camera, near) if cull else torch.arange(means.shape[0])
    means, quats, log_scales = means[index], quats[index], log_scales[index]
    opacity_logits, sh = opacity_logits[index], sh[index]
    means2d, conics, colors, z, radii = project_covariances(
        means, covariances(quats, log_scales), sh, camera.R.to(dtype), camera.t.to(dtype),
        intrinsics_of(camera), near=near)
    return Projected(means2d, conics, colors, torch.sigmoid(opacity_logits), z, radii, index)
