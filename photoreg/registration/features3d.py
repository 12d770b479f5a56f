"""Sim(3) hypotheses from 3D feature matching on the Gaussians themselves (no viewpoints).

Nothing below depends on a global length scale, so the two models may differ in scale by any factor:
descriptors live on k-nearest-neighbour neighbourhoods measured in their own radius, and every
distance threshold is a number of A's units (the median nearest-neighbour spacing of A's cloud).

1. Cloud (:func:`hypotheses.model_cloud`): both models subsampled at ONE common random rate (so their
   point densities stay comparable) to at most MAX_SUPPORT points; per point a sign-free normal (the
   Gaussian's smallest covariance axis, from quats + log_scales), an RGB colour (SH DC), and the
   position moved along its normal onto the mean of its 16 nearest neighbours (cuts position noise
   across the surface, commutes with any similarity).
2. Descriptor (:func:`describe`) at up to MAX_KEYPOINTS random keypoints, for each k in NEIGHBOURS
   (16, 64, 256 nearest points): sign-free point-pair-feature histograms (|n_p.n_q| x |n_p.d| in two
   distance shells, and |n_q.d|, d the unit offset; Hellinger-embedded), the local covariance shape
   (eigenvalue ratios, agreement of the PCA normal with n_p, centroid offset over the radius) and the
   neighbourhood's mean and spread of colour, plus the keypoint's own colour. Every entry is invariant
   under x -> s R x + t and under flipping any normal.
3. Matching: mutual nearest neighbours in descriptor space (weight 1) plus ratio-test (0.9) survivors
   in either direction (weight 0.5).
4. RANSAC with 2-point-plus-normals minimal samples (scale from the separations, rotation from the
   separation and one normal, checked on the other normal), pre-filtered by sign-free point-pair
   features, scored preemptively by weighted correspondences agreeing in position (5 units) and normal.
5. Up to 12 distinct hypotheses are pre-scored with a tolerant overlap score; the best
   max(max_hypotheses, 4) get a colour-aware symmetric trimmed ICP with scale (8 -> 3 units, pairs
   searched in (position, RGB) space), the best two a polishing ICP on 4000 points, and all are ranked
   by their overlap score (:func:`hypotheses.overlap_score`).

Score: ``score`` = the symmetric inlier fraction after refinement (geometric mean of the fractions of
A's and B's cloud points that have a neighbour in the other cloud within 3 units with a
normal agreeing to |cos| >= 0.8 and an RGB within 0.1), in [0, 1]. It is about the overlap fraction
times the share of overlapping points that find a partner (~0.26 at overlap 0.5, ~0.16 at 0.3, ~0.09 at
0.15 on the wild pairs). Below ``FAILURE_SCORE`` (0.03): no alignment (random clouds score < 0.01).
Between that and ``CONFIDENT_SCORE`` (0.1): ambiguous, a verifier must decide (a mirrored copy or
an unrelated real object reaches 0.05-0.075, as does a true 15 % overlap). info["confidence"] says which
band ("none", "ambiguous", "confident"); all are returned unless ``min_score`` is given.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry.sim3 import Sim3, umeyama
from .hypotheses import (CLOUD_POINTS, Cloud, Hypothesis, icp_sim3, model_clouds, overlap_score, sim3_distance,
                         subsample_rate)

MAX_SUPPORT = CLOUD_POINTS  # support points per model at most (hypotheses.model_clouds)
MAX_KEYPOINTS = 4000  # descriptor keypoints per model at most
NEIGHBOURS = (16, 64, 256)  # descriptor neighbourhood sizes (points)
COLOUR_WEIGHT = 2.0  # weight of the colour block against the (unit-norm) geometric blocks
RATIO = 0.9  # ratio test for non-mutual matches
INLIER_UNITS = 5.0  # RANSAC inlier distance, in A units
RANSAC_SAMPLES = 20000
ICP_START_UNITS, ICP_END_UNITS = 8.0, 3.0  # trimmed-ICP pairing distance, shrinking, in A units
SCORE_UNITS = 3.0  # overlap-score inlier distance, in A units
ICP_POINTS_FAST = 1500  # points per side in the first ICP of every refined hypothesis
ICP_POINTS = 4000  # points per side in the polishing ICP of the best POLISHED
POLISHED = 2
MIN_REFINED = 4  # hypotheses refined by ICP at least
DISTINCT_UNITS = 20.0  # RANSAC hypotheses closer than this (RMS over B points, A units) are one
DUPLICATE_UNITS = 10.0  # refined hypotheses closer than this are one
ICP_COLOUR_SCALE = 100.0  # ICP pairs by (position / unit, RGB * this): 0.01 of colour weighs 1 unit
FAILURE_SCORE = 0.03  # below: no alignment (a model against a random cloud scores < 0.01)
CONFIDENT_SCORE = 0.1  # above: no negative we tried reached it (unrelated or mirrored real objects: <= 0.075)


def confidence(score: float, failure: float = FAILURE_SCORE, confident: float = CONFIDENT_SCORE) -> str:
    return "none" if score < failure else ("confident" if score >= confident else "ambiguous")


def _neighbourhood_blocks(c: Cloud, centres: np.ndarray, cn: np.ndarray, k: int) -> tuple:
    """Per-keypoint blocks over its k nearest cloud points (see module docstring)."""
    k = min(k, len(c) - 1)
    dist, j = c.tree.query(centres, k=k + 1, workers=-1)
    stride = max(1, k // 96)  # large neighbourhoods: every stride-th neighbour is enough for histograms
    dist, j = dist[:, 1::stride], j[:, 1::stride]  # drop the point itself
    k = dist.shape[1]
    K = len(centres)
    r = np.maximum(dist[:, -1:], 1e-300)  # this neighbourhood's own radius: scale-covariant
    d = (c.points[j] - centres[:, None, :]).astype(np.float32)  # (K, k, 3)
    dist = dist.astype(np.float32)
    r = r.astype(np.float32)
    dh = d / np.maximum(dist, 1e-30)[:, :, None]
    nq = c.normals[j].astype(np.float32)
    cn = cn.astype(np.float32)
    alpha = np.abs(np.einsum("ki,kni->kn", cn, nq))
    beta = np.abs(np.einsum("ki,kni->kn", cn, dh))
    gamma = np.abs(np.einsum("kni,kni->kn", nq, dh))
    shell = (dist * dist > 0.5 * r * r).astype(np.int64)
    nb_b, nb_a, nb_g = 4, 3, 4
    bi = np.minimum((beta * nb_b).astype(np.int64), nb_b - 1)
    ai = np.minimum((alpha * nb_a).astype(np.int64), nb_a - 1)
    gi = np.minimum((gamma * nb_g).astype(np.int64), nb_g - 1)
    rows = np.repeat(np.arange(K), k)
    nj = 2 * nb_b * nb_a
    joint = np.bincount((rows * nj + (shell * nb_b * nb_a + bi * nb_a + ai).ravel()), minlength=K * nj).reshape(K, nj)
    gh = np.bincount(rows * nb_g + gi.ravel(), minlength=K * nb_g).reshape(K, nb_g)
    hist = np.sqrt(np.concatenate([joint, gh], 1) / k) / math.sqrt(2.0)  # Hellinger; norm 1
    # local covariance shape
    mean = d.mean(1)
    dc = d - mean[:, None, :]
    cov = np.einsum("kni,knj->kij", dc, dc) / k
    ev, evec = np.linalg.eigh(cov.astype(np.float64) + 1e-12 * (r * r)[:, :, None] * np.eye(3))
    ev = np.maximum(ev, 0)
    l1 = np.maximum(ev[:, 2], 1e-30)
    shape = np.stack([ev[:, 1] / l1, ev[:, 0] / l1, np.abs(np.einsum("ij,ij->i", evec[:, :, 0], cn)),
                      np.linalg.norm(mean, axis=1) / r[:, 0]], 1)
    rgb = c.colours[j].astype(np.float32)
    return hist, shape.astype(np.float64), np.concatenate([rgb.mean(1), rgb.std(1)], 1).astype(np.float64)


def describe(cloud: Cloud, keypoints: np.ndarray, *, neighbours=NEIGHBOURS, colour_weight=COLOUR_WEIGHT
             ) -> np.ndarray:
    """Descriptors (K, D) of cloud points `keypoints` (indices), invariant under Sim(3) and normal flips.

    Each block is computed over the keypoint's k nearest points for k in `neighbours`, with distances
    measured in that neighbourhood's own radius: no global length unit enters."""
    centres, cn = cloud.points[keypoints], cloud.normals[keypoints]
    blocks = [colour_weight * cloud.colours[keypoints] / math.sqrt(len(neighbours) + 1)]
    for k in neighbours:
        hist, shape, col = _neighbourhood_blocks(cloud, centres, cn, k)
        blocks += [hist, 0.5 * shape, colour_weight * col / math.sqrt(len(neighbours) + 1)]
    return np.concatenate(blocks, 1)


def _match(da: np.ndarray, db: np.ndarray, ratio: float = RATIO) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correspondences (ia, ib, weight): mutual nearest neighbours (weight 1) plus ratio-test survivors."""
    ta, tb = torch.from_numpy(da).float(), torch.from_numpy(db).float()
    D = torch.cdist(tb, ta)  # (Kb, Ka); the two nearest both ways, then in double for the ratios
    v2, j2 = D.topk(2, dim=1, largest=False)
    va2, ja2 = D.topk(2, dim=0, largest=False)
    v2, va2 = v2.double(), va2.double()
    b2a = j2[:, 0].numpy()
    a2b = ja2[0].numpy()
    ib = np.arange(len(db))
    mutual = a2b[b2a] == ib
    r = (v2[:, 0] / v2[:, 1].clamp_min(1e-12)).numpy()
    keep = mutual | (r < ratio)
    ra = (va2[0] / va2[1].clamp_min(1e-12)).numpy()
    extra_a = np.flatnonzero((ra < ratio) & (b2a[a2b] != np.arange(len(da))))
    ia = np.concatenate([b2a[keep], extra_a])
    ibb = np.concatenate([ib[keep], a2b[extra_a]])
    w = np.concatenate([np.where(mutual[keep], 1.0, 0.5), np.full(len(extra_a), 0.5)])
    # unique pairs
    key = ia.astype(np.int64) * (len(db) + 1) + ibb
    _, u = np.unique(key, return_index=True)
    return ia[u], ibb[u], w[u]


def _batched_umeyama(S: np.ndarray, D: np.ndarray):
    ms, md = S.mean(1, keepdims=True), D.mean(1, keepdims=True)
    xs, xd = S - ms, D - md
    cov = np.einsum("nki,nkj->nij", xd, xs) / S.shape[1]
    U, Sv, Vh = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vh))
    sign[sign == 0] = 1
    Dg = np.ones((len(S), 3))
    Dg[:, 2] = sign
    R = U @ (Dg[:, :, None] * Vh)
    var = (xs * xs).sum((1, 2)) / S.shape[1]
    s = (Sv * Dg).sum(1) / np.maximum(var, 1e-300)
    t = md[:, 0] - s[:, None] * np.einsum("nij,nj->ni", R, ms[:, 0])
    return s, R, t, var


def _frames(d: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal frames (columns e1 = d, e2 = n without its d part, e3) and |n without d|."""
    e1 = d / np.linalg.norm(d, axis=1, keepdims=True)
    n_perp = n - np.einsum("ij,ij->i", n, e1)[:, None] * e1
    ln = np.linalg.norm(n_perp, axis=1)
    e2 = n_perp / np.maximum(ln, 1e-300)[:, None]
    return np.stack([e1, e2, np.cross(e1, e2)], 2), ln


def _inlier_scores(s, R, t, pa, na, pb, nb, w, thr, normal_cos, chunk=2048):
    """Weighted count of correspondences within thr (A units) whose normals agree, for each
    hypothesis (s, R, t), with |s R b + t - a|^2 and |a^T R n_b| expanded into BLAS products."""
    Rf = R.reshape(len(s), 9)
    PP = (pa[:, :, None] * pb[:, None, :]).reshape(len(pa), 9)  # a_i b_j
    NN = (na[:, :, None] * nb[:, None, :]).reshape(len(pa), 9)
    a2, b2 = (pa * pa).sum(1), (pb * pb).sum(1)
    out = np.zeros(len(s))
    for i0 in range(0, len(s), chunk):
        sl = slice(i0, i0 + chunk)
        ss, tt = s[sl, None], t[sl]
        Rtt = np.einsum("nji,nj->ni", R[sl], tt)  # R^T t
        # in place, in the order of ss^2 b2 + a2 + |t|^2 - 2 t.a + 2 s (R^T t).b - 2 s R:(a b^T)
        err2 = ss * ss * b2[None]
        err2 += a2[None]
        err2 += (tt * tt).sum(1)[:, None]
        err2 -= 2 * tt @ pa.T
        term = Rtt @ pb.T
        term *= 2 * ss
        err2 += term
        np.matmul(Rf[sl], PP.T, out=term)
        term *= 2 * ss
        err2 -= term
        ok = err2 < thr * thr
        np.matmul(Rf[sl], NN.T, out=term)
        np.abs(term, out=term)
        ok &= term >= normal_cos
        out[sl] = ok @ w
    return out


def _ransac(pa, na, pb, nb, w, unit_a, unit_b, rng, *, samples=RANSAC_SAMPLES, inlier_units=INLIER_UNITS,
            normal_cos=0.8, top=40):
    """Top hypotheses of a 2-point-with-normals RANSAC over correspondences (A <- B).

    A minimal sample is two correspondences: the scale is the ratio of their separations, the
    rotation carries B's separation and first normal onto A's (both signs of the sign-free normal are
    tried) and must carry the second normal too. Samples whose sign-free point-pair features
    (|n1.d|, |n2.d|, |n1.n2|) disagree between the models are rejected before any scoring.
    Returns [(Sim3 refit on its inliers, weighted inlier count, inlier count)], best first."""
    m = len(pa)
    if m < 2:
        return []
    i = rng.integers(0, m, size=samples)
    j = rng.integers(0, m, size=samples)
    keep = i != j
    i, j = i[keep], j[keep]
    dA, dB = pa[j] - pa[i], pb[j] - pb[i]
    la, lb = np.linalg.norm(dA, axis=1), np.linalg.norm(dB, axis=1)
    ok = (la > 6 * unit_a) & (lb > 6 * unit_b)
    i, j, dA, dB, la, lb = i[ok], j[ok], dA[ok], dB[ok], la[ok], lb[ok]
    uA, uB = dA / la[:, None], dB / lb[:, None]
    tol = 0.2  # on |cos| differences
    fa = np.abs(np.stack([np.einsum("ij,ij->i", na[i], uA), np.einsum("ij,ij->i", na[j], uA),
                          np.einsum("ij,ij->i", na[i], na[j])], 1))
    fb = np.abs(np.stack([np.einsum("ij,ij->i", nb[i], uB), np.einsum("ij,ij->i", nb[j], uB),
                          np.einsum("ij,ij->i", nb[i], nb[j])], 1))
    ok = (np.abs(fa - fb) < tol).all(1)
    i, j, dA, dB, la, lb = i[ok], j[ok], dA[ok], dB[ok], la[ok], lb[ok]
    FA, lnA = _frames(dA, na[i])
    FB, lnB = _frames(dB, nb[i])
    ok = (lnA > 0.3) & (lnB > 0.3)
    i, j, FA, FB, la, lb = i[ok], j[ok], FA[ok], FB[ok], la[ok], lb[ok]
    flip = np.diag([1.0, -1.0, -1.0])
    R = np.concatenate([FA @ FB.transpose(0, 2, 1), (FA @ flip) @ FB.transpose(0, 2, 1)])
    i, j = np.concatenate([i, i]), np.concatenate([j, j])
    s = np.concatenate([la / lb, la / lb])
    c2 = np.abs(np.einsum("nij,nj,ni->n", R, nb[j], na[j]))
    ok = c2 >= normal_cos
    R, s, i, j = R[ok], s[ok], i[ok], j[ok]
    if len(s) == 0:
        return []
    t = 0.5 * (pa[i] + pa[j]) - s[:, None] * np.einsum("nij,nj->ni", R, 0.5 * (pb[i] + pb[j]))
    thr = inlier_units * unit_a
    # preemptive scoring: all hypotheses on a subset of correspondences, the best tenth on all of them
    sub = np.sort(rng.choice(m, min(m, 256), replace=False))
    first = _inlier_scores(s, R, t, pa[sub], na[sub], pb[sub], nb[sub], w[sub], thr, normal_cos)
    best = np.argsort(-first, kind="stable")[: max(200, len(s) // 10)]
    s, R, t = s[best], R[best], t[best]
    scores = _inlier_scores(s, R, t, pa, na, pb, nb, w, thr, normal_cos)
    order = np.argsort(-scores, kind="stable")[: top * 5]
    out = []
    for k in order:
        pred = s[k] * pb @ R[k].T + t[k]
        inl = np.linalg.norm(pred - pa, axis=1) < thr
        inl &= np.abs(np.einsum("ij,ij->i", nb @ R[k].T, na)) >= normal_cos
        if inl.sum() >= 3:
            T = umeyama(torch.from_numpy(pb[inl]), torch.from_numpy(pa[inl]), torch.from_numpy(w[inl]))
        else:
            T = Sim3(torch.tensor(float(s[k])), torch.from_numpy(R[k]), torch.from_numpy(t[k]))
        out.append((T, float(scores[k]), int(inl.sum())))
        if len(out) >= top:
            break
    return out


def geometric_hypotheses(model_a, model_b, *, max_hypotheses: int = 5, seed: int = 0,
                         min_score: float | None = None, clouds: tuple[Cloud, Cloud] | None = None) -> list[Hypothesis]:
    """Sim(3) hypotheses mapping model_b into model_a's frame from 3D descriptors of the Gaussians.

    Returns at most max_hypotheses, best first (score = symmetric inlier fraction after ICP, see the
    module docstring; below FAILURE_SCORE means "no consistent alignment found"). Returns [] when there
    are too few points or correspondences, or when min_score is given and nothing reaches it.
    Deterministic for a given seed. clouds: hypotheses.model_clouds(model_a, model_b, seed=seed), when
    the caller has built them already."""
    import time

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    rate = subsample_rate([model_a, model_b], MAX_SUPPORT)
    ca, cb = clouds or model_clouds(model_a, model_b, seed=seed, max_points=MAX_SUPPORT)
    if len(ca) < 10 or len(cb) < 10:
        return []
    ka = np.sort(rng.choice(len(ca), min(MAX_KEYPOINTS, len(ca)), replace=False))
    kb = np.sort(rng.choice(len(cb), min(MAX_KEYPOINTS, len(cb)), replace=False))
    da = describe(ca, ka)
    db = describe(cb, kb)
    ia, ib, w = _match(da, db)
    t_desc = time.perf_counter() - t0
    if len(ia) < 3:
        return []
    pa, na = ca.points[ka[ia]], ca.normals[ka[ia]]
    pb, nb = cb.points[kb[ib]], cb.normals[kb[ib]]
    cands = _ransac(pa, na, pb, nb, w, ca.unit, cb.unit, rng)
    # distinct hypotheses, refined and re-scored
    ref_pts = cb.points[rng.choice(len(cb), min(500, len(cb)), replace=False)]
    kept: list[tuple[Sim3, float, int]] = []
    for T, sc, ninl in cands:
        if all(sim3_distance(T, K, ref_pts, ca.unit) > DISTINCT_UNITS for K, _, _ in kept):
            kept.append((T, sc, ninl))
        if len(kept) >= max(2 * max_hypotheses, 12):
            break
    # cheap, tolerant pre-score (coarse transforms can be a few degrees off), then refine the best
    pre = [overlap_score(ca, cb, T, units=2 * SCORE_UNITS, max_points=1500, seed=seed)["fraction"]
           for T, _, _ in kept]
    order = np.argsort(-np.asarray(pre), kind="stable")[: max(max_hypotheses, MIN_REFINED)]
    hyps = []
    for k in order:
        T, sc, ninl = kept[k]
        Tr = icp_sim3(ca, cb, T, iterations=10, start_units=ICP_START_UNITS, end_units=ICP_END_UNITS,
                      colour_scale=ICP_COLOUR_SCALE, max_points=ICP_POINTS_FAST, seed=seed)
        o = overlap_score(ca, cb, Tr, units=SCORE_UNITS, max_points=2000, seed=seed)
        info = {"ransac_inliers": ninl, "ransac_score": sc, "pre_score": float(pre[k]),
                "correspondences": int(len(ia)),
                "overlap_a": o["fraction_a"], "overlap_b": o["fraction_b"], "rms_units": o["rms_units"],
                "unit_a": ca.unit, "unit_b": cb.unit, "subsample_rate": rate,
                "points_a": len(ca), "points_b": len(cb),
                "coarse_matrix": T.detach().matrix().tolist(), "confidence": confidence(o["fraction"])}
        hyps.append(Hypothesis(Tr.detach(), "features3d", o["fraction"], info))
    hyps.sort(key=lambda h: -h.score)
    # polish the best few on more points (the accuracy at low overlap needs them)
    for h in hyps[:POLISHED]:
        Tr = icp_sim3(ca, cb, h.transform, iterations=8, start_units=1.5 * ICP_END_UNITS,
                      end_units=ICP_END_UNITS, colour_scale=ICP_COLOUR_SCALE, max_points=ICP_POINTS, seed=seed)
        o = overlap_score(ca, cb, Tr, units=SCORE_UNITS, seed=seed)
        h.transform, h.score = Tr.detach(), o["fraction"]
        h.info.update(overlap_a=o["fraction_a"], overlap_b=o["fraction_b"], rms_units=o["rms_units"],
                      confidence=confidence(o["fraction"]), polished=True)
    hyps.sort(key=lambda h: -h.score)
    # drop refined duplicates
    out: list[Hypothesis] = []
    for h in hyps:
        if all(sim3_distance(h.transform, o.transform, ref_pts, ca.unit) > DUPLICATE_UNITS for o in out):
            out.append(h)
    if min_score is not None:
        out = [h for h in out if h.score >= min_score]
    t = time.perf_counter() - t0
    for h in out:
        h.info["seconds"] = t
        h.info["seconds_descriptors"] = t_desc
    return out[:max_hypotheses]
