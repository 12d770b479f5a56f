"""Sim(3) hypotheses from the models' centroids and principal axes (no viewpoints, no features).

For models that show (mostly) the same content, e.g. symmetric or featureless ones where descriptor
matching has nothing to hold on to. Each model is reduced to a cloud (see hypotheses.model_cloud); its
centroid and covariance (after twice trimming the 10 % of points farthest in Mahalanobis distance: floaters and background) give an
orthonormal principal frame and, from the trace ratio, a scale (the extent ratio). Every axis
assignment is tried whose eigenvalues agree (within AXIS_RATIO, after the scale) - always the sorted
one, all permutations of near-equal axes - each with the 4 sign combinations that make a proper
rotation. Each seed is refined by a few iterations of symmetric trimmed ICP with scale and ranked by
the same overlap score as features3d (:func:`hypotheses.overlap_score`: symmetric inlier fraction in
[0, 1] with position, normal and colour agreement; the same bands: below ``FAILURE_SCORE`` (0.03) no
alignment, above ``CONFIDENT_SCORE`` (0.1) confident, ambiguous between; info["confidence"]).

It cannot work when the models cover different parts of a scene (their principal frames then differ):
that is features3d's job.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from .features3d import confidence
from .hypotheses import Hypothesis, icp_sim3, model_cloud, overlap_score, sim3_distance, subsample_rate

MAX_POINTS = 20000
TRIM = 0.1  # fraction of points farthest (Mahalanobis) from the centre left out of the frame (floaters)
ICP_POINTS = 1500
AXIS_RATIO = 1.5  # eigenvalue ratio (after scale) under which two axes may be swapped
ICP_START_UNITS, ICP_END_UNITS, ICP_ITERATIONS = 20.0, 3.0, 12
SCORE_UNITS = 3.0
FAILURE_SCORE, CONFIDENT_SCORE = 0.03, 0.1  # as features3d (the same score)


def principal_frame(points: np.ndarray, trim: float = TRIM):
    """(centroid, eigenvalues descending, eigenvectors as columns) of points, trimmed of outliers."""
    c = points.mean(0)
    cov = np.cov((points - c).T)
    for _ in range(2):
        ev, E = np.linalg.eigh(cov)
        ev = np.maximum(ev, 1e-300)
        m = (((points - c) @ E) ** 2 / ev).sum(1)
        keep = m <= np.quantile(m, 1 - trim)
        c = points[keep].mean(0)
        cov = np.cov((points[keep] - c).T)
    ev, E = np.linalg.eigh(cov)
    order = np.argsort(-ev)
    return c, np.maximum(ev[order], 0), E[:, order]


def axis_seeds(ca, eva, Ea, cb, evb, Eb, axis_ratio: float = AXIS_RATIO) -> list[tuple[Sim3, tuple, tuple]]:
    """Seed transforms B -> A: (Sim3, permutation, signs) for every admissible axis assignment."""
    s = math.sqrt(eva.sum() / max(evb.sum(), 1e-300))
    seeds = []
    for perm in itertools.permutations(range(3)):
        ratios = [eva[i] / max(s * s * evb[perm[i]], 1e-300) for i in range(3)]
        if perm != (0, 1, 2) and not all(1 / axis_ratio <= r <= axis_ratio for r in ratios):
            continue
        for signs in itertools.product((1.0, -1.0), repeat=3):
            # R maps B's axis perm[i] onto +-A's axis i
            R = sum(signs[i] * np.outer(Ea[:, i], Eb[:, perm[i]]) for i in range(3))
            if np.linalg.det(R) < 0:
                continue
            t = ca - s * R @ cb
            seeds.append((Sim3(torch.tensor(s), torch.from_numpy(R), torch.from_numpy(t)), perm, signs))
    return seeds


def principal_axes_hypotheses(model_a, model_b, *, max_hypotheses: int = 8, seed: int = 0,
                              min_score: float | None = None) -> list[Hypothesis]:
    """Sim(3) hypotheses mapping model_b into model_a's frame from centroids and principal axes.

    Returns up to max_hypotheses, best first by score (the symmetric inlier fraction after ICP, see
    the module docstring); [] when a model has fewer than 10 usable Gaussians, or when min_score is
    given and nothing reaches it. Deterministic for a given seed."""
    import time

    t0 = time.perf_counter()
    rate = subsample_rate([model_a, model_b], MAX_POINTS)
    a, b = model_cloud(model_a, rate=rate, seed=seed), model_cloud(model_b, rate=rate, seed=seed + 1)
    if len(a) < 10 or len(b) < 10:
        return []
    ca, eva, Ea = principal_frame(a.points)
    cb, evb, Eb = principal_frame(b.points)
    seeds = axis_seeds(ca, eva, Ea, cb, evb, Eb)
    hyps = []
    for T0, perm, signs in seeds:
        T = icp_sim3(a, b, T0, iterations=ICP_ITERATIONS, start_units=ICP_START_UNITS,
                     end_units=ICP_END_UNITS, max_points=ICP_POINTS, seed=seed)
        o = overlap_score(a, b, T, units=SCORE_UNITS, max_points=2000, seed=seed)
        hyps.append(Hypothesis(T.detach(), "axes", o["fraction"], {
            "permutation": list(perm), "signs": list(signs), "seed_scale": float(T0.scale),
            "eigenvalues_a": eva.tolist(), "eigenvalues_b": evb.tolist(),
            "overlap_a": o["fraction_a"], "overlap_b": o["fraction_b"], "rms_units": o["rms_units"],
            "unit_a": a.unit, "unit_b": b.unit, "confidence": confidence(o["fraction"])}))
    hyps.sort(key=lambda h: -h.score)
    ref = b.points[np.random.default_rng(seed).choice(len(b), min(500, len(b)), replace=False)]
    out: list[Hypothesis] = []
    for h in hyps:
        if all(sim3_distance(h.transform, o.transform, ref, a.unit) > 10 for o in out):
            out.append(h)
    if min_score is not None:
        out = [h for h in out if h.score >= min_score]
    dt = time.perf_counter() - t0
    for h in out:
        h.info["seconds"] = dt
    return out[:max_hypotheses]
