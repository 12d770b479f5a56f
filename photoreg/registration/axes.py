"""Sim(3) hypotheses from the models' centroids and principal axes (no viewpoints, no features).

For models that show (mostly) the same content, e.g. symmetric or featureless ones where descriptor
matching has nothing to hold on to. Each model is reduced to a cloud (see hypotheses.model_cloud); its
centroid and covariance (after twice trimming the 10 % of points farthest in Mahalanobis distance: floaters and background) give an
orthonormal principal frame and, from the trace ratio, a scale (the extent ratio). Seeds
(:func:`axis_seeds`): with distinct eigenvalues the sorted axis assignment with the 4 sign combinations
that make a proper rotation; when two eigenvalues are within AXIS_RATIO the axes in their plane are
undetermined and the rotation about the third axis is sampled every 30 degrees; when all three are,
all 6 permutations x 4 signs. Each seed is refined by a few iterations of symmetric trimmed ICP with scale and ranked by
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
from .hypotheses import CLOUD_POINTS, Cloud, Hypothesis, icp_sim3, model_clouds, overlap_score, sim3_distance

MAX_POINTS = CLOUD_POINTS
TRIM = 0.1  # fraction of points farthest (Mahalanobis) from the centre left out of the frame (floaters)
ICP_POINTS = 1500
AXIS_RATIO = 1.5  # eigenvalue ratio (after scale) under which two axes may be swapped
ICP_START_UNITS, ICP_END_UNITS, ICP_ITERATIONS = 20.0, 3.0, 12
SCORE_UNITS = 3.0
POLISHED = 2  # best seeds refined further
ICP_COLOUR_SCALE = 100.0  # as features3d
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


def _close(ev: np.ndarray, i: int, j: int, ratio: float) -> bool:
    return max(ev[i], ev[j]) <= ratio * max(min(ev[i], ev[j]), 1e-300)


def axis_seeds(ca, eva, Ea, cb, evb, Eb, axis_ratio: float = AXIS_RATIO, angle_step_deg: float = 30.0
               ) -> list[tuple[Sim3, tuple, tuple]]:
    """Seed transforms B -> A: (Sim3, permutation, signs-or-angle) for every admissible axis assignment.

    Distinct eigenvalues: the sorted assignment with its 4 proper sign combinations. Two eigenvalues
    within axis_ratio (in either model): the axes inside that plane are undetermined, so the rotation
    about the third axis is sampled every angle_step_deg (each with the third axis kept or flipped),
    which also covers swapping the two. All three close: every permutation with its 4 signs."""
    s = math.sqrt(eva.sum() / max(evb.sum(), 1e-300))
    pairs = [(i, j) for i, j in ((0, 1), (1, 2), (0, 2))
             if _close(eva, i, j, axis_ratio) or _close(evb, i, j, axis_ratio)]
    seeds = []

    def add(R, perm, tag):
        t = ca - s * R @ cb
        seeds.append((Sim3(torch.tensor(s, dtype=torch.float64), torch.from_numpy(R), torch.from_numpy(t)), perm, tag))

    if len(pairs) == 1 and pairs[0] != (0, 2):
        i, j = pairs[0]
        k = 3 - i - j
        for flip in (1.0, -1.0):
            for ang in np.arange(0.0, 360.0, angle_step_deg):
                c, sn = math.cos(math.radians(ang)), math.sin(math.radians(ang))
                # B's axes i, j rotated by ang in their plane onto A's i, j; axis k onto +-A's k
                bi, bj = c * Eb[:, i] + sn * Eb[:, j], -sn * Eb[:, i] + c * Eb[:, j]
                R = np.outer(Ea[:, i], bi) + flip * np.outer(Ea[:, j], bj) + flip * np.outer(Ea[:, k], Eb[:, k])
                add(R, (0, 1, 2), (float(ang), flip))
        return seeds
    perms = list(itertools.permutations(range(3))) if pairs else [(0, 1, 2)]
    for perm in perms:
        for signs in itertools.product((1.0, -1.0), repeat=3):
            # R maps B's axis perm[i] onto +-A's axis i
            R = sum(signs[i] * np.outer(Ea[:, i], Eb[:, perm[i]]) for i in range(3))
            if np.linalg.det(R) < 0:
                continue
            add(R, perm, signs)
    return seeds


def principal_axes_hypotheses(model_a, model_b, *, max_hypotheses: int = 8, seed: int = 0,
                              min_score: float | None = None,
                              clouds: tuple[Cloud, Cloud] | None = None) -> list[Hypothesis]:
    """Sim(3) hypotheses mapping model_b into model_a's frame from centroids and principal axes.

    Returns up to max_hypotheses, best first by score (the symmetric inlier fraction after ICP, see
    the module docstring); [] when a model has fewer than 10 usable Gaussians, or when min_score is
    given and nothing reaches it. Deterministic for a given seed. clouds: as features3d's."""
    import time

    t0 = time.perf_counter()
    a, b = clouds or model_clouds(model_a, model_b, seed=seed, max_points=MAX_POINTS)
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
            "permutation": list(perm), "signs_or_angle": list(signs), "seed_scale": float(T0.scale),
            "eigenvalues_a": eva.tolist(), "eigenvalues_b": evb.tolist(),
            "overlap_a": o["fraction_a"], "overlap_b": o["fraction_b"], "rms_units": o["rms_units"],
            "unit_a": a.unit, "unit_b": b.unit, "confidence": confidence(o["fraction"])}))
    hyps.sort(key=lambda h: -h.score)
    # polish the best few: more points, more iterations, colour-aware pairing (as features3d)
    for h in hyps[:POLISHED]:
        T = icp_sim3(a, b, h.transform, iterations=15, start_units=2 * ICP_END_UNITS, end_units=ICP_END_UNITS,
                     colour_scale=ICP_COLOUR_SCALE, max_points=4000, seed=seed)
        o = overlap_score(a, b, T, units=SCORE_UNITS, seed=seed)
        h.transform, h.score = T.detach(), o["fraction"]
        h.info.update(overlap_a=o["fraction_a"], overlap_b=o["fraction_b"], rms_units=o["rms_units"],
                      confidence=confidence(o["fraction"]), polished=True)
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
