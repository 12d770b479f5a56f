"""Spherical-harmonic colour in 3DGS's own basis: evaluation and exact rotation.

Basis order and signs are those of INRIA 3DGS ``utils/sh_utils.py``: coefficient k = l*l + l + m
(m = -l..l) multiplies (-1)**m times the standard (Condon-Shortley-free) real SH Y_l^m, i.e. 3DGS
keeps the Condon-Shortley phase. The basis is orthonormal, so the rotation matrices are orthogonal.
"""
from __future__ import annotations

import math
from functools import lru_cache

import torch

__all__ = ["C0", "C1", "C2", "C3", "MAX_DEGREE", "sh_degree", "sh_basis", "eval_sh",
           "sh_rotation_matrices", "rotate_sh"]

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
      0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
MAX_DEGREE = 3


def sh_degree(num_coeffs: int) -> int:
    """Degree d from K = (d+1)^2 coefficients; ValueError if K is not one of 1, 4, 9, 16."""
    d = math.isqrt(num_coeffs) - 1
    if num_coeffs < 1 or (d + 1) ** 2 != num_coeffs or d > MAX_DEGREE:
        raise ValueError(f"SH coefficient count {num_coeffs} is not (d+1)^2 with d in 0..{MAX_DEGREE}")
    return d


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """The 3DGS SH basis functions at ``dirs`` (..., 3): returns (..., (degree+1)^2)."""
    if not 0 <= degree <= MAX_DEGREE:
        raise ValueError(f"SH degree must be in 0..{MAX_DEGREE}, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree > 0:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        out += [C2[0] * x * y, C2[1] * y * z, C2[2] * (2.0 * zz - xx - yy), C2[3] * x * z,
                C2[4] * (xx - yy)]
    if degree > 2:
        out += [C3[0] * y * (3 * xx - yy), C3[1] * x * y * z, C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
                C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Raw SH colour sum, as INRIA's eval_sh: sh (N, K, C), dirs (N, 3) unit -> (N, C).

    No +0.5 offset and no clamp (the renderer applies those). Degree is inferred from K.
    """
    if sh.dim() != 3 or dirs.shape[-1] != 3 or dirs.shape[:-1] != sh.shape[:1]:
        raise ValueError(f"expected sh (N, K, C) and dirs (N, 3), got {tuple(sh.shape)}, {tuple(dirs.shape)}")
    basis = sh_basis(dirs.to(sh.dtype), sh_degree(sh.shape[1]))
    return torch.einsum("nk,nkc->nc", basis, sh)


def _fibonacci_sphere(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


_NUM_PROBES = 64  # condition number of Y_l(P) stays below ~1.5 for l <= 3


@lru_cache(maxsize=None)
def _probes(degree: int) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """Fixed probe directions P (M, 3) and, per l = 1..degree, pinv(Y_l(P)) in float64."""
    P = _fibonacci_sphere(_NUM_PROBES)
    Y = sh_basis(P, degree)
    return P, tuple(torch.linalg.pinv(Y[:, l * l:(l + 1) ** 2]) for l in range(1, degree + 1))


def sh_rotation_matrices(R: torch.Tensor, degree: int) -> list[torch.Tensor]:
    """Real Wigner D-matrices [D_1, ..., D_degree] of rotation R (3, 3), in 3DGS's basis.

    With c_l' = D_l @ c_l the rotated colour field satisfies c'(d) = c(R^T d), and
    D(R1 @ R2) = D(R1) @ D(R2). Exact (span of degree-l SH is rotation-invariant, so the
    least-squares fit below has zero residual); differentiable in R; dtype/device follow R.
    Leading batch dims on R (..., 3, 3) broadcast.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {tuple(R.shape)}")
    if degree <= 0:
        return []
    P, pinvs = _probes(sh_degree((degree + 1) ** 2))
    # Rows of P @ R are (R^T p)^T. Y_l(R^T P) = Y_l(P) @ D_l, and the field c(R^T .) has
    # coefficients D_l @ c_l, hence D_l = pinv(Y_l(P)) @ Y_l(R^T P).
    Y = sh_basis(P.to(R) @ R, degree)
    return [pinvs[l - 1].to(R) @ Y[..., l * l:(l + 1) ** 2] for l in range(1, degree + 1)]


def rotate_sh(sh: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Rotate SH coefficients sh (N, K, C) by R (3, 3): DC unchanged, block l multiplied by D_l.

    The result evaluated at d equals the input evaluated at R^T d (the colour a Gaussian shows
    after x -> R x). Differentiable in sh and R; output dtype is sh's.
    """
    if sh.dim() != 3:
        raise ValueError(f"sh must be (N, K, C), got {tuple(sh.shape)}")
    if R.shape != (3, 3):
        raise ValueError(f"R must be (3, 3), got {tuple(R.shape)}")
    degree = sh_degree(sh.shape[1])
    blocks = [sh[:, :1]]
    for l, D in enumerate(sh_rotation_matrices(R, degree), start=1):
        blocks.append(torch.einsum("ij,njc->nic", D.to(sh), sh[:, l * l:(l + 1) ** 2]))
    return torch.cat(blocks, dim=1)
