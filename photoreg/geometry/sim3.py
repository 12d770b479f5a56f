"""Similarity transforms x' = s R x + t, their estimation, and applying them to cameras."""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import torch

from .rotation import matrix_to_rotvec, rotvec_to_matrix


@dataclass(frozen=True)
class Sim3:
    """x' = scale * R @ x + t. Tensors are float64 and may carry gradients."""

    scale: torch.Tensor  # () positive
    R: torch.Tensor  # (3, 3)
    t: torch.Tensor  # (3,)

    def __post_init__(self):
        for name in ("scale", "R", "t"):
            v = getattr(self, name)
            if not isinstance(v, torch.Tensor) or v.dtype != torch.float64:
                object.__setattr__(self, name, torch.as_tensor(v, dtype=torch.float64))
        if self.R.shape != (3, 3) or self.t.shape != (3,) or self.scale.shape != ():
            raise ValueError("Sim3 needs a scalar scale, a 3x3 R and a 3-vector t")

    # --- constructors ------------------------------------------------------
    @classmethod
    def identity(cls) -> "Sim3":
        return cls(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))

    @classmethod
    def from_params(cls, log_scale, rotvec, t) -> "Sim3":
        """Differentiable construction from (log s, rotation vector, translation)."""
        log_scale = torch.as_tensor(log_scale, dtype=torch.float64)
        rotvec = torch.as_tensor(rotvec, dtype=torch.float64)
        return cls(torch.exp(log_scale), rotvec_to_matrix(rotvec), torch.as_tensor(t, dtype=torch.float64))

    @classmethod
    def from_matrix(cls, M, *, tol: float = 1e-4) -> "Sim3":
        """From a 4x4 matrix whose upper 3x3 is s*R. Raises ValueError if it is not a similarity."""
        M = torch.as_tensor(np.asarray(M, dtype=np.float64))
        if M.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got shape {tuple(M.shape)}")
        if not torch.isfinite(M).all():
            raise ValueError("matrix has non-finite entries")
        if not torch.allclose(M[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=tol):
            raise ValueError("last row of the matrix must be 0 0 0 1")
        A = M[:3, :3]
        det = torch.linalg.det(A)
        if not (0 < det < math.inf):  # NaN (overflowing entries) fails this too
            raise ValueError("upper 3x3 has a non-positive or non-finite determinant (a reflection, "
                             "degenerate or overflowing)")
        s = det ** (1.0 / 3.0)
        R = A / s
        err = (R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max()
        if not err <= tol:
            raise ValueError(f"upper 3x3 is not a scaled rotation (|R^T R - I| = {err:.2e})")
        # project to the nearest rotation so the stored R is exact
        U, _, Vh = torch.linalg.svd(R)
        R = U @ Vh
        return cls(s, R, M[:3, 3].clone())

    # --- algebra -------------------------------------------------------------
    def matrix(self) -> torch.Tensor:
        top = torch.cat([self.scale * self.R, self.t[:, None]], dim=1)
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
        return torch.cat([top, bottom], dim=0)

    def __matmul__(self, other: "Sim3") -> "Sim3":
        """(self @ other)(x) = self(other(x))."""
        return Sim3(self.scale * other.scale, self.R @ other.R, self.scale * (self.R @ other.t) + self.t)

    def inverse(self) -> "Sim3":
        inv_s = 1.0 / self.scale
        Rt = self.R.T
        return Sim3(inv_s, Rt, -inv_s * (Rt @ self.t))

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Transform (N, 3) points; the result has the points' dtype."""
        out = self.scale * (points.to(torch.float64) @ self.R.T) + self.t
        return out.to(points.dtype)

    def apply_to_camera(self, camera, *, differentiable: bool = False):
        """The camera that sees the transformed world exactly as `camera` saw the original.

        Camera frames are scaled with the world, so images are identical and depths scale by s.
        differentiable=True keeps the graph to this transform's tensors (the pose then carries gradients).
        """
        from dataclasses import replace

        R_new = camera.R @ self.R.T
        t_new = self.scale * camera.t - R_new @ self.t
        if not differentiable:
            R_new, t_new = R_new.detach(), t_new.detach()
        return replace(camera, R=R_new, t=t_new)

    def apply_to_model(self, model):
        from .transform import transform_model

        return transform_model(model, self)

    def params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log s, rotation vector, t)."""
        return torch.log(self.scale), matrix_to_rotvec(self.R), self.t

    def detach(self) -> "Sim3":
        return Sim3(self.scale.detach(), self.R.detach(), self.t.detach())

    def to_dict(self) -> dict:
        s = self.detach()
        return {
            "matrix": s.matrix().tolist(),
            "scale": float(s.scale),
            "rotation": s.R.tolist(),
            "translation": s.t.tolist(),
        }

    def __repr__(self) -> str:
        ang = math.degrees(float(matrix_to_rotvec(self.R.detach()).norm()))
        t = self.t.detach().tolist()
        return f"Sim3(scale={float(self.scale):.6g}, angle={ang:.4f} deg, t=({t[0]:.4g}, {t[1]:.4g}, {t[2]:.4g}))"


def umeyama(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None, *, with_scale: bool = True) -> Sim3:
    """Closed-form least-squares Sim(3) with dst ~ s R src + t (Umeyama 1991), optionally weighted."""
    src = torch.as_tensor(src, dtype=torch.float64)
    dst = torch.as_tensor(dst, dtype=torch.float64)
    n = src.shape[0]
    if n < 3 or src.shape != dst.shape:
        raise ValueError("umeyama needs at least 3 corresponding points of equal shape")
    w = torch.ones(n, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
    w = w / w.sum()
    mu_s = (w[:, None] * src).sum(0)
    mu_d = (w[:, None] * dst).sum(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = (w[:, None] * xd).T @ xs  # (3, 3) = sum w d s^T
    U, S, Vh = torch.linalg.svd(cov)
    D = torch.ones(3, dtype=torch.float64)
    if torch.det(U) * torch.det(Vh) < 0:
        D[2] = -1.0
    R = U @ torch.diag(D) @ Vh
    var_s = (w * (xs * xs).sum(1)).sum()
    s = (S * D).sum() / var_s if with_scale else torch.tensor(1.0, dtype=torch.float64)
    t = mu_d - s * (R @ mu_s)
    return Sim3(s, R, t)


def ransac_sim3(
    src: torch.Tensor,
    dst: torch.Tensor,
    threshold: float,
    *,
    weights: torch.Tensor | None = None,
    iterations: int = 2000,
    seed: int = 0,
    min_inliers: int = 6,
) -> tuple[Sim3 | None, torch.Tensor]:
    """Robust Sim(3): minimal 3-point hypotheses, best inlier count, then weighted Umeyama on inliers.

    `threshold` is a distance in dst units. Returns (transform or None, inlier mask).
    """
    src = torch.as_tensor(src, dtype=torch.float64)
    dst = torch.as_tensor(dst, dtype=torch.float64)
    n = src.shape[0]
    none = torch.zeros(n, dtype=torch.bool)
    if n < max(3, min_inliers):
        return None, none
    w = torch.ones(n, dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
    rng = np.random.default_rng(seed)
    idx = torch.from_numpy(np.stack([rng.choice(n, 3, replace=False) for _ in range(iterations)]))
    S, D = src[idx], dst[idx]  # (I, 3, 3)
    # batched unweighted Umeyama on the minimal samples
    ms, md = S.mean(1, keepdim=True), D.mean(1, keepdim=True)
    xs, xd = S - ms, D - md
    cov = xd.transpose(1, 2) @ xs / 3
    U, Sv, Vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.det(U) * torch.det(Vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    Dg = torch.ones(iterations, 3, dtype=torch.float64)
    Dg[:, 2] = sign
    R = U @ torch.diag_embed(Dg) @ Vh
    var = (xs * xs).sum((1, 2)) / 3
    s = (Sv * Dg).sum(1) / var.clamp_min(1e-30)
    t = md.squeeze(1) - s[:, None] * (R @ ms.transpose(1, 2)).squeeze(2)
    valid = (var > 1e-20) & torch.isfinite(s) & (s > 0)
    best_mask, best_score = none, -1.0
    chunk = 256
    for i0 in range(0, iterations, chunk):
        sl = slice(i0, i0 + chunk)
        pred = s[sl, None, None] * (src[None] @ R[sl].transpose(1, 2)) + t[sl, None, :]
        err = (pred - dst[None]).norm(dim=2)
        inl = (err < threshold) & valid[sl, None]
        score = (inl * w[None]).sum(1)
        j = int(score.argmax())
        if float(score[j]) > best_score:
            best_score, best_mask = float(score[j]), inl[j]
    if int(best_mask.sum()) < min_inliers:
        return None, best_mask
    # refit on inliers, then re-collect inliers once more with the refined model
    for _ in range(2):
        model = umeyama(src[best_mask], dst[best_mask], w[best_mask])
        err = (model.apply(src) - dst).norm(dim=1)
        mask = err < threshold
        if int(mask.sum()) < min_inliers:
            break
        best_mask = mask
    model = umeyama(src[best_mask], dst[best_mask], w[best_mask])
    return model, best_mask
