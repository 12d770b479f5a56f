"""Sim(3) hypotheses from viewpoint-free generators, and the point-cloud helpers they share.

A :class:`Hypothesis` is one candidate transform mapping model B's coordinates into model A's frame,
with the generator's own score (higher is better; see each generator for its meaning and threshold).

The helpers below work on a :class:`Cloud`: a model's Gaussian centres reduced to a bounded number of
points (a random subset at a rate shared by both models, :func:`subsample_rate`), with a per-point
normal (the Gaussian's local axis with the smallest scale, sign-free), an RGB colour (from the SH DC
term), positions smoothed along the normals, and the cloud's own length unit (median nearest-neighbour
spacing), so that everything downstream is expressed in units of the model itself and does not depend
on the unknown relative scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..geometry.rotation import quat_to_matrix
from ..geometry.sim3 import Sim3

C0 = 0.28209479177387814  # degree-0 SH constant: colour = C0 * dc + 0.5


@dataclass
class Hypothesis:
    """A candidate Sim(3) from one generator."""

    transform: Sim3  # maps B's coordinates into A's frame
    source: str  # generator name, e.g. "features3d", "axes"
    score: float  # the generator's own score, higher is better
    info: dict = field(default_factory=dict)  # JSON-serialisable diagnostics

    def to_dict(self) -> dict:
        return {"source": self.source, "score": float(self.score), "transform": self.transform.to_dict(),
                "info": self.info}


# ----------------------------------------------------------------------------------------------
# a model as a bounded, unit-normalised point cloud
# ----------------------------------------------------------------------------------------------
def _finite_rows(model) -> np.ndarray:
    ok = torch.isfinite(model.means).all(1) & torch.isfinite(model.log_scales).all(1)
    ok &= torch.isfinite(model.quats).all(1) & (model.quats.norm(dim=1) > 0)
    ok &= torch.isfinite(model.sh[:, 0]).all(1)
    return ok.cpu().numpy()


@dataclass
class Cloud:
    points: np.ndarray  # (N, 3) float64, in the model's own coordinates
    normals: np.ndarray  # (N, 3) unit, sign-free
    colours: np.ndarray  # (N, 3) RGB from the SH DC term
    unit: float  # the cloud's length unit: median nearest-neighbour spacing (scale-covariant)
    n_model: int  # Gaussians in the model
    _tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def __len__(self) -> int:
        return len(self.points)


def _nn_spacing(p: np.ndarray) -> float:
    if len(p) < 2:
        return 1.0
    if len(p) > 20000:
        p = p[np.random.default_rng(0).choice(len(p), 20000, replace=False)]
    d, _ = cKDTree(p).query(p, k=2, workers=-1)
    u = float(np.median(d[:, 1]))
    return u if u > 0 else 1.0


def subsample_rate(models, max_points: int) -> float:
    """One subsampling rate for all models (so their point densities stay comparable)."""
    n = max(int(_finite_rows(m).sum()) for m in models)
    return min(1.0, max_points / max(n, 1))


CLOUD_POINTS = 20000  # points per model at most in the clouds the view-free stages share


def model_clouds(model_a, model_b, *, seed: int = 0, max_points: int = CLOUD_POINTS) -> tuple[Cloud, Cloud]:
    """Both models' clouds as every view-free stage uses them (features3d, axes, the verifier's 3D
    agreement): one subsampling rate for both, seeds seed (A) and seed + 1 (B). Built once per
    registration and handed to each stage; each stage builds the same clouds itself when not given them."""
    rate = subsample_rate([model_a, model_b], max_points)
    return model_cloud(model_a, rate=rate, seed=seed), model_cloud(model_b, rate=rate, seed=seed + 1)


def model_cloud(model, *, rate: float = 1.0, seed: int = 0, smooth_k: int = 16) -> Cloud:
    """A random subset (fraction `rate`, deterministic in seed) of a model's finite Gaussians as a cloud.

    unit = the median nearest-neighbour spacing of the cloud's points (scale-covariant)."""
    ok = _finite_rows(model)
    idx = np.flatnonzero(ok)
    if rate < 1.0:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(idx, max(1, int(round(rate * len(idx)))), replace=False))
    p = model.means.detach().double().numpy()[idx]
    sel = torch.from_numpy(idx)
    q = model.quats.detach().double()[sel]
    Rm = quat_to_matrix(q / q.norm(dim=1, keepdim=True))  # columns: the Gaussian's local axes
    ls = model.log_scales.detach().double()[sel]
    k = ls.argmin(dim=1)
    n = Rm[torch.arange(len(sel)), :, k].numpy()
    rgb = (C0 * model.sh.detach().double()[sel, 0] + 0.5).numpy()
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    if smooth_k and len(p) > smooth_k:
        p = smooth_along_normals(p, n, smooth_k)
    return Cloud(p, n, rgb, _nn_spacing(p), len(model))


def smooth_along_normals(p: np.ndarray, n: np.ndarray, k: int) -> np.ndarray:
    """Move each point along its own normal onto the mean of its k nearest neighbours (a plane fit
    with the Gaussian's normal): divides position noise across the surface by ~sqrt(k), keeps the
    in-plane positions, and commutes with any similarity transform."""
    _, j = cKDTree(p).query(p, k=k, workers=-1)
    off = np.einsum("ij,ij->i", p[j].mean(1) - p, n)
    return p + off[:, None] * n


# ----------------------------------------------------------------------------------------------
# alignment: apply, refine (trimmed ICP with scale), score
# ----------------------------------------------------------------------------------------------
def apply_np(T: Sim3, p: np.ndarray) -> np.ndarray:
    s, R, t = float(T.scale), T.R.detach().numpy(), T.t.detach().numpy()
    return s * p @ R.T + t


def nearest(tree: cKDTree, q: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact nearest neighbours (distance, index) of q in tree: searched within bound first (a
    bounded search prunes most of the tree), then without one for the points that found none."""
    d, j = tree.query(q, distance_upper_bound=bound, workers=-1)
    far = np.flatnonzero(~np.isfinite(d))
    if len(far):
        d[far], j[far] = tree.query(q[far], workers=-1)
    return d, j


def _within(tree: cKDTree, q: np.ndarray, r: float) -> np.ndarray:
    """Indices of the points of q with a point of tree within r (a superset by 1e-9 r: rounding)."""
    return np.flatnonzero(np.isfinite(tree.query(q, distance_upper_bound=r * (1 + 1e-9), workers=-1)[0]))


def _pairs(src_pts, src_n, src_c, dst_pts, dst_n, dst_tree, dst_tree3, unit, thr, normal_cos, colour_scale):
    """Nearest-neighbour pairs src -> dst within thr (3D) whose normals agree; with colour_scale > 0
    the neighbour is searched in (position / unit, colour * colour_scale) space (dst_tree is then 6D,
    dst_tree3 the 3D tree of dst_pts)."""
    if colour_scale > 0:
        # a point with no dst point within thr in 3D loses its pair whatever its 6D neighbour: only
        # the others are searched in 6D (the same pairs, a fraction of the search)
        cand = _within(dst_tree3, src_pts, thr)
        qry = np.concatenate([src_pts[cand] / unit, src_c[cand] * colour_scale], 1)
        j = np.full(len(src_pts), len(dst_pts))
        j[cand] = nearest(dst_tree, qry, 2 * thr / unit)[1]
        d = np.full(len(src_pts), np.inf)
        d[cand] = np.linalg.norm(dst_pts[j[cand]] - src_pts[cand], axis=1)
        d[d > thr] = np.inf
    else:
        d, j = dst_tree.query(src_pts, distance_upper_bound=thr, workers=-1)
    ok = np.flatnonzero(np.isfinite(d))
    cos = np.abs(np.einsum("ij,ij->i", src_n[ok], dst_n[j[ok]]))
    ok = ok[cos >= normal_cos]
    return ok, j[ok]


def subsample(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """All of range(n), or max_points of it drawn without replacement (sorted)."""
    return np.arange(n) if n <= max_points else np.sort(rng.choice(n, max_points, replace=False))


def symmetric_pairs(a: Cloud, ia: np.ndarray, xb: np.ndarray, nb: np.ndarray, cb: np.ndarray | None, thr: float,
                    normal_cos: float, colour_scale: float = 0.0, a_tree: cKDTree | None = None):
    """Nearest-neighbour pairs both ways between A and B's points moved into A's frame (xb, normals nb,
    colours cb): each moved B point to all of A, and A's points `ia` to the moved B points, within thr
    and with agreeing normals (see _pairs). Returns (x, q, m): the moved B point of each pair, its A
    partner and that partner's normal. a_tree: A's search tree (6D with colour_scale > 0; default
    a.tree), so that a caller pairing many times builds it once."""
    u = a.unit
    pa, na, ca = a.points[ia], a.normals[ia], a.colours[ia]
    a_tree = a.tree if a_tree is None else a_tree
    bt3 = cKDTree(xb)
    bt = cKDTree(np.concatenate([xb / u, cb * colour_scale], 1)) if colour_scale > 0 else bt3
    sb, ja = _pairs(xb, nb, cb, a.points, a.normals, a_tree, a.tree, u, thr, normal_cos, colour_scale)
    sa, jb = _pairs(pa, na, ca, xb, nb, bt, bt3, u, thr, normal_cos, colour_scale)
    return (np.concatenate([xb[sb], xb[jb]]), np.concatenate([a.points[ja], pa[sa]]),
            np.concatenate([a.normals[ja], na[sa]]))


def icp_sim3(a: Cloud, b: Cloud, T: Sim3, *, iterations: int = 15, start_units: float = 8.0,
             end_units: float = 3.0, normal_cos: float = 0.8, max_points: int = 4000,
             plane_weight: float = 0.2, colour_scale: float = 0.0, seed: int = 0) -> Sim3:
    """Symmetric trimmed ICP with scale (point-to-plane plus a little point-to-point), from T (B -> A).

    Pairs are nearest neighbours in both directions (B -> A and A -> B, so neither model's boundary
    pulls the scale) within a threshold shrinking geometrically from start_units to end_units (A units)
    whose normals agree to |cos| >= normal_cos. Each step is a Gauss-Newton step on the 7 parameters
    (log-scale, rotation, translation) about the paired points' centroid."""
    rng = np.random.default_rng(seed)
    ib = subsample(len(b), max_points, rng)
    ia = subsample(len(a), max_points, rng)
    pb0, nb0, cb0 = b.points[ib], b.normals[ib], b.colours[ib]
    a_tree = cKDTree(np.concatenate([a.points / a.unit, a.colours * colour_scale], 1)) if colour_scale > 0 else a.tree
    s, R, t = float(T.scale), T.R.detach().numpy().copy(), T.t.detach().numpy().copy()
    for it in range(iterations):
        f = it / max(1, iterations - 1)
        thr = a.unit * start_units * (end_units / start_units) ** f
        x, q, m = symmetric_pairs(a, ia, s * pb0 @ R.T + t, nb0 @ R.T, cb0, thr, normal_cos, colour_scale, a_tree)
        if len(x) < 12:
            break
        c = x.mean(0)
        xc = x - c
        # residual rows: plane (1 per pair) and point (3 per pair, down-weighted)
        wp, wq = math.sqrt(plane_weight), math.sqrt(1 - plane_weight)
        Jp = np.concatenate([np.einsum("ij,ij->i", m, xc)[:, None], np.cross(xc, m), m], 1)
        rp = np.einsum("ij,ij->i", m, x - q)
        eye = np.eye(3)
        Jq = np.concatenate([xc[:, :, None], -np.einsum("ijk,nk->nij", _SKEW, xc), np.broadcast_to(eye, (len(x), 3, 3))], 2)
        rq = x - q
        J = np.concatenate([wp * Jp, wq * Jq.reshape(-1, 7)])
        r = np.concatenate([wp * rp, wq * rq.reshape(-1)])
        H = J.T @ J + 1e-9 * np.eye(7) * np.trace(J.T @ J)
        delta = -np.linalg.solve(H, J.T @ r)
        if not np.isfinite(delta).all():
            break
        # a trust region: degenerate pairs (e.g. all points at one place) can ask for any step
        delta[0] = float(np.clip(delta[0], -0.5, 0.5))
        wn = float(np.linalg.norm(delta[1:4]))
        if wn > 0.5:
            delta[1:4] *= 0.5 / wn
        ds, w, dt = delta[0], delta[1:4], delta[4:]
        dR = rotvec_np(w)
        # x' = (1 + ds) dR (x - c) + c + dt, applied on top of T
        s_new = s * math.exp(ds)
        R = dR @ R
        t = math.exp(ds) * (dR @ (t - c)) + c + dt
        s = s_new
    return Sim3(torch.tensor(s, dtype=torch.float64), torch.from_numpy(R), torch.from_numpy(t))


# skew tensor: (_SKEW @ v) = [v]x, i.e. cross(w, v) = -[v]x w
_SKEW = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],
                  [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                  [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=np.float64)


def rotvec_np(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


def overlap_score(a: Cloud, b: Cloud, T: Sim3, *, units: float = 3.0, normal_cos: float = 0.8,
                  colour_tol: float | None = 0.1, max_points: int = 4000, seed: int = 0) -> dict:
    """How well T (B -> A) lays B onto A: the symmetric inlier fraction.

    An inlier is a point with a point of the other cloud (after T) within units * A's unit whose normal
    agrees to |cos| >= normal_cos and (unless colour_tol is None) whose RGB differs by at most
    colour_tol (Euclidean); the neighbour is searched in (position / unit, RGB / colour_tol * units)
    space so that a same-coloured point slightly further away is preferred. Returns the fractions of
    B's and A's points that are inliers, their geometric mean `fraction` (in [0, 1]) and the inliers'
    RMS distance in A units."""
    rng = np.random.default_rng(seed)
    u = a.unit
    R = T.R.detach().numpy()
    xb, nbr = apply_np(T, b.points), b.normals @ R.T
    cw = 0.0 if colour_tol is None else units / colour_tol

    def side(sp, sn, sc, dp, dn, dc):
        idx = np.arange(len(sp)) if len(sp) <= max_points else rng.choice(len(sp), max_points, replace=False)
        tree = cKDTree(np.concatenate([dp / u, dc * cw], 1))
        # an inlier's neighbour lies within units (position) and units (colour, scaled) in this space,
        # so a point with no neighbour within units * sqrt(2) is no inlier: the search is bounded by that
        dist6, j = tree.query(np.concatenate([sp[idx] / u, sc[idx] * cw], 1),
                              distance_upper_bound=units * math.sqrt(2) * (1 + 1e-9), workers=-1)
        found = np.isfinite(dist6)
        j = np.where(found, j, 0)
        d = np.linalg.norm(dp[j] - sp[idx], axis=1)
        inl = found & (d <= units * u) & (np.abs(np.einsum("ij,ij->i", sn[idx], dn[j])) >= normal_cos)
        if colour_tol is not None:
            inl &= np.linalg.norm(dc[j] - sc[idx], axis=1) <= colour_tol
        return (inl.mean() if len(idx) else 0.0), d[inl]

    fb, db = side(xb, nbr, b.colours, a.points, a.normals, a.colours)
    fa, da = side(a.points, a.normals, a.colours, xb, nbr, b.colours)
    d = np.concatenate([db, da])
    rms = float(np.sqrt(np.mean(d**2)) / u) if len(d) else math.inf
    return {"fraction": float(math.sqrt(max(fa, 0) * max(fb, 0))), "fraction_b": float(fb),
            "fraction_a": float(fa), "rms_units": rms}


def sim3_distance(T1: Sim3, T2: Sim3, points_b: np.ndarray, unit_a: float) -> float:
    """RMS distance (in A units) between where T1 and T2 put a set of B points."""
    return float(np.sqrt(np.mean(np.sum((apply_np(T1, points_b) - apply_np(T2, points_b)) ** 2, 1)))) / unit_a
