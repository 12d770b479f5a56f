"""EWA projection of 3D Gaussians to screen-space 2D Gaussians (differentiable, pure torch)."""

from __future__ import annotations

from dataclasses import dataclass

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
    intrinsics = (fx, fy, cx, cy, width, height). Returns means2d, conics, colors, depths, radii."""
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
