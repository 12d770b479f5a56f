"""eval/pairs.py: a pair's index arrays name each row's source Gaussian, and the correspondence floor
(Umeyama on the Gaussians both parts kept) is exact without position noise and within its
closed-form error bound with it."""

import math

import numpy as np
import torch

from photoreg.eval.pairs import Perturbation, correspondence_floor, errors, make_pair, robust_extent

from _scenes import shell_object


def test_index_arrays_name_the_source_gaussian_of_every_kept_row():
    src = shell_object(seed=4, n=4000)
    p = make_pair(src, 0.4, seed=2, perturbation=Perturbation(jitter=0.0))
    assert len(p.index_a) == len(p.a) < len(src) and len(p.index_b) == len(p.b)
    # no position noise: A's rows are the source's means, B's rows are them moved by the truth's inverse
    torch.testing.assert_close(p.a.means, src.means[torch.as_tensor(p.index_a)], rtol=0, atol=0)
    back = p.truth.apply(p.b.means.double())
    torch.testing.assert_close(back, src.means[torch.as_tensor(p.index_b)].double(), rtol=0, atol=1e-5)


def test_the_correspondence_floor_is_exact_without_position_noise():
    src = shell_object(seed=5, n=4000)
    p = make_pair(src, 0.3, seed=1, perturbation=Perturbation(jitter=0.0))
    e = errors(correspondence_floor(p), p.truth, p.b.means, robust_extent(p.a.means))
    # float32 means (about 1e-7 relative) are the only error left
    assert e["rot_deg"] < 1e-4 and e["trans_pct"] < 1e-4 and e["scale_pct"] < 1e-4, e


def test_the_correspondence_floor_rotation_error_is_within_its_noise_bound():
    """With isotropic noise sigma on both parts' means, the least-squares rotation of N correspondences
    has per-axis standard deviation about sigma * sqrt(2) / sqrt(sum of squared lever arms about that
    axis) (small-angle linearisation); its norm exceeds 5x the largest such deviation with negligible
    probability, and the noise must show (the floor is not exact)."""
    src = shell_object(seed=6, n=6000)
    pert = Perturbation(jitter=0.004)
    p = make_pair(src, 0.3, seed=3, perturbation=pert)
    ext = robust_extent(src.means)  # make_pair's jitter is relative to the source's extent
    _, ra, _ = np.intersect1d(p.index_a, p.index_b, return_indices=True)
    x = p.a.means[torch.as_tensor(ra)].double().numpy()
    x = x - x.mean(0)
    sigma = pert.jitter * ext
    # lever arms about axis k: the spread in the other two coordinates (principal frame is not needed
    # for a bound: the smallest eigenvalue of the inertia tensor gives the worst axis)
    inertia = np.eye(3) * (x * x).sum() - x.T @ x
    worst = sigma * math.sqrt(2) / math.sqrt(np.linalg.eigvalsh(inertia)[0])
    e = errors(correspondence_floor(p), p.truth, p.b.means, robust_extent(p.a.means))
    assert 1e-4 < e["rot_deg"] < 5 * math.degrees(worst), (e, math.degrees(worst))
