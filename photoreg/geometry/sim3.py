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


# --- known point pairs (ground control points, a known distance) --------------------------------
@dataclass
class PointFit:
    """A Sim(3) fitted to model-to-target point pairs (:func:`fit_sim3_points`)."""

    transform: Sim3  # target ~ transform(model point)
    residuals: np.ndarray  # (N,) |transform(src_i) - dst_i| in target units, every pair
    inliers: np.ndarray  # (N,) bool: the pairs the final fit used
    method: str  # "umeyama", "ransac" or "distance"
    threshold: float | None = None  # the RANSAC inlier distance (target units)

    @property
    def rms(self) -> float:
        r = self.residuals[self.inliers]
        return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def _collinear(x: np.ndarray, rel: float = 1e-6) -> bool:
    """True when the points lie on a line (or coincide): the second singular value of the centred set
    is below `rel` times the first (the rotation about that line is then undetermined)."""
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return not (sv[0] > 0 and sv[1] > rel * sv[0])


def _lmeds_threshold(src: np.ndarray, dst: np.ndarray, w: np.ndarray, seed: int, samples: int = 1000) -> float:
    """An inlier distance that outliers do not inflate: least median of squares over minimal 3-point
    fits (Rousseeuw), s0 = 1.4826 (1 + 5 / (n - 3)) sqrt(min median r^2), threshold 2.5 s0."""
    import itertools

    use = np.flatnonzero(w > 0)
    n = len(use)
    triples = list(itertools.combinations(range(n), 3))
    if len(triples) > samples:
        rng = np.random.default_rng(seed)
        triples = [tuple(rng.choice(n, 3, replace=False)) for _ in range(samples)]
    S, D = torch.from_numpy(src[use]), torch.from_numpy(dst[use])
    best = math.inf
    for tri in triples:
        idx = list(tri)
        if _collinear(src[use][idx]) or _collinear(dst[use][idx]):
            continue
        r = (umeyama(S[idx], D[idx]).apply(S) - D).norm(dim=1).numpy()
        best = min(best, float(np.median(r * r)))
    if not math.isfinite(best):
        return math.inf
    return 2.5 * 1.4826 * (1 + 5 / max(n - 3, 1)) * math.sqrt(best)


def fit_sim3_points(src, dst=None, weights=None, *, distance: float | None = None, ransac: bool | None = None,
                    threshold: float | None = None, seed: int = 0) -> PointFit:
    """The Sim(3) taking model points `src` (N, 3) onto target points `dst` (N, 3), weighted Umeyama.

    * N >= 3 (not collinear, on either side): weighted least squares; with N >= 5 (or ransac=True)
      RANSAC over minimal 3-point samples first (ransac_sim3), inliers within `threshold` (target
      units; default 2.5 x the least-median-of-squares scale of minimal fits, Rousseeuw's
      1.4826 (1 + 5/(n-3)) sqrt(min median r^2), at least 1e-6 of the target's extent), then
      weighted Umeyama on the inliers.
    * distance given, N == 2, dst unused: the pure scale s = distance / |src_1 - src_0| about the
      origin (R = I, t = 0), which makes that model distance metric.
    Residuals are reported for every pair. Raises ValueError (with the reason) for degenerate input:
    fewer than three pairs without a distance, collinear or coincident points, bad weights."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    n = len(src)
    if not np.isfinite(src).all():
        raise ValueError("model points must be finite")
    if distance is not None:
        if n != 2:
            raise ValueError(f"a known distance needs exactly two model points, got {n}")
        if not (math.isfinite(distance) and distance > 0):
            raise ValueError(f"the distance must be a positive finite number, got {distance}")
        d = float(np.linalg.norm(src[1] - src[0]))
        if not d > 0:
            raise ValueError("the two model points coincide: their distance cannot be scaled")
        T = Sim3(torch.tensor(distance / d, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                 torch.zeros(3, dtype=torch.float64))
        moved = T.apply(torch.from_numpy(src)).numpy()
        resid = np.array([abs(float(np.linalg.norm(moved[1] - moved[0])) - distance)] * 2)
        return PointFit(T, resid, np.ones(2, bool), "distance")
    if dst is None:
        raise ValueError("target points are needed (or a known distance)")
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(dst) != n:
        raise ValueError(f"{n} model points but {len(dst)} target points")
    if not np.isfinite(dst).all():
        raise ValueError("target points must be finite")
    if n < 3:
        raise ValueError(f"{n} point pair{'s' if n != 1 else ''}: a similarity transform needs at least three "
                         "pairs (or two model points and a known distance, for scale only)")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != n or not np.isfinite(w).all() or (w < 0).any():
        raise ValueError("weights must be one finite, non-negative number per pair")
    if int((w > 0).sum()) < 3:
        raise ValueError("at least three pairs need a positive weight")
    for name, x in (("model", src), ("target", dst)):
        if _collinear(x[w > 0]):
            raise ValueError(f"the {name} points are collinear (or coincide): the rotation about their line is "
                             "undetermined; add a pair off that line")
    use_ransac = (n >= 5) if ransac is None else bool(ransac)
    S, D, W = (torch.from_numpy(a) for a in (src, dst, w))
    T = umeyama(S[w > 0], D[w > 0], W[w > 0])
    inl = w > 0
    thr = None
    method = "umeyama"
    if use_ransac:
        if n < 4:
            raise ValueError("RANSAC needs at least four pairs (three are a minimal sample with no check)")
        extent = float(np.linalg.norm(dst.max(0) - dst.min(0)))
        thr = float(threshold) if threshold is not None else max(_lmeds_threshold(src, dst, w, seed), 1e-6 * extent)
        if not (math.isfinite(thr) and thr > 0):
            raise ValueError(f"the RANSAC threshold must be a positive distance, got {thr}")
        model, mask = ransac_sim3(S, D, thr, weights=W, iterations=min(2000, max(50, math.comb(n, 3))), seed=seed,
                                  min_inliers=3)
        mask = mask.numpy() & (w > 0)
        if model is None or mask.sum() < 3 or _collinear(src[mask]) or _collinear(dst[mask]):
            raise ValueError(f"no three pairs agree within {thr:g} (target units): check the pairs or give "
                             "--threshold")
        T = umeyama(S[mask], D[mask], W[mask])
        inl = mask
        method = "ransac"
    resid = (T.apply(S) - D).norm(dim=1).numpy()
    return PointFit(T, resid, inl, method, thr)
