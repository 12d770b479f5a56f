"""Coarse registration: keypoints lifted with rendered depth -> Sim(3); the depth-ratio scale."""

import numpy as np
import pytest
import torch

from photoreg.camera import Camera
from photoreg.errors import InputError
from photoreg.geometry.rotation import matrix_to_rotvec, rotvec_to_matrix
from photoreg.geometry.sim3 import Sim3
from photoreg.registration.coarse import (COARSE_BACKENDS, depth_ratio_scale, estimate_coarse, sample_depth)
from photoreg.registration.matching import Matches, extract_features
from photoreg.registration.retrieval import PairScore, rank_pairs
from photoreg.registration.views import View
from _scenes import corner_scene
from photoreg.rendering import render

W, H = 96, 72


# --- a tiny synthetic scene ------------------------------------------------------------------------

def look_at(eye, target, fov_deg=60.0):
    """OpenCV camera at eye looking at target, world +z shown up."""
    return Camera.look_at(eye, target, (0.0, 0.0, 1.0), fov_deg=fov_deg, width=W, height=H)


def make_view(model, cam, idx=0):
    with torch.no_grad():
        o = render(model, cam, backend="torch")
    return View(cam, o.rgb.numpy().astype(np.float32).clip(0, 1), o.depth.numpy().astype(np.float32),
                o.alpha.numpy().astype(np.float32), idx)


T_TRUE = Sim3(torch.tensor(2.5, dtype=torch.float64),
              rotvec_to_matrix(torch.tensor([0.3, -0.5, 0.9], dtype=torch.float64)),
              torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))  # B -> A

# camera (eye, target) in A's frame; A holds x < 0.6 of the scene, B holds x > -0.6
SPEC_A = [([-0.2, -2.3, 1.5], [0.0, 0.6, 0.5]), ([0.5, -2.2, 1.3], [0.1, 0.5, 0.4])]
SPEC_B = [([0.3, -2.4, 1.6], [0.1, 0.6, 0.5]), ([-0.4, -2.2, 1.2], [-0.1, 0.5, 0.6])]


@pytest.fixture(scope="module")
def scene_views():
    full = corner_scene(0)
    x = full.means[:, 0]
    model_a = full.subset(x < 0.6)
    model_b = T_TRUE.inverse().apply_to_model(full.subset(x > -0.6))
    views_a = [make_view(model_a, look_at(e, t), k) for k, (e, t) in enumerate(SPEC_A)]
    views_b = [make_view(model_b, T_TRUE.inverse().apply_to_camera(look_at(e, t)), k)
               for k, (e, t) in enumerate(SPEC_B)]
    return views_a, views_b, model_b


def _errors(T_est: Sim3, T_true: Sim3, pts_b: torch.Tensor):
    rot = float(np.degrees(float(matrix_to_rotvec(T_est.R @ T_true.R.T).norm())))
    scale = abs(float(T_est.scale / T_true.scale) - 1)
    mapped = T_true.apply(pts_b)
    size = float((mapped.max(0).values - mapped.min(0).values).norm())
    trans = float((T_est.apply(pts_b) - mapped).norm(dim=1).max()) / size
    return rot, scale, trans


# --- tests -----------------------------------------------------------------------------------------

def test_recovers_known_sim3(scene_views):
    views_a, views_b, model_b = scene_views
    pairs = rank_pairs(views_a, views_b, top_k=None)
    res = estimate_coarse(views_a, views_b, pairs)
    assert res.ok, res.message
    rot, scale, trans = _errors(res.transform, T_TRUE, model_b.means.double())
    assert rot < 1.0, rot
    assert scale < 0.02, scale
    assert trans < 0.02, trans  # worst mapped Gaussian centre, as a fraction of the scene diagonal
    assert res.n_inliers >= 12 and 0 < res.inlier_ratio <= 1
    assert res.src_b.shape == res.dst_a.shape == (res.n_correspondences, 3)
    assert res.inliers.shape == (res.n_correspondences,) and res.inliers.sum() == res.n_inliers
    # rmse is the inlier residual in A's units, below the inlier threshold
    assert 0 <= res.rmse < res.threshold
    assert set(res.pairs_used) <= {(p.i, p.j) for p in pairs}
    # deterministic
    res2 = estimate_coarse(views_a, views_b, pairs)
    assert torch.equal(res2.transform.matrix(), res.transform.matrix())
    # plain (i, j) pairs work too (matches recomputed), and so does ratio weighting
    res3 = estimate_coarse(views_a, views_b, [(p.i, p.j) for p in pairs], weighting="ratio")
    assert res3.ok and _errors(res3.transform, T_TRUE, model_b.means.double())[0] < 1.0


def test_unrelated_scenes_fail(scene_views):
    views_a, _, _ = scene_views
    other = corner_scene(seed=7)
    T = Sim3(torch.tensor(0.7, dtype=torch.float64), rotvec_to_matrix(torch.tensor([0.0, 0.4, -0.2], dtype=torch.float64)),
             torch.tensor([0.3, 0.1, -1.0], dtype=torch.float64))
    other = T.apply_to_model(other)
    views_b = [make_view(other, T.apply_to_camera(look_at(e, t)), k) for k, (e, t) in enumerate(SPEC_B)]
    pairs = rank_pairs(views_a, views_b, top_k=None)
    res = estimate_coarse(views_a, views_b, pairs)
    assert res.transform is None
    assert res.message


def test_scrambled_correspondences_are_rejected(scene_views):
    """Matches that passed verification but pair the wrong keypoints: RANSAC must not guess."""
    views_a, views_b, _ = scene_views
    pairs = rank_pairs(views_a, views_b, top_k=None)
    rng = np.random.default_rng(0)
    scrambled = []
    for p in pairs:
        fa, fb = extract_features(views_a[p.i]), extract_features(views_b[p.j])
        n = min(len(fa), len(fb))
        m = Matches(np.stack([rng.permutation(len(fa))[:n], rng.permutation(len(fb))[:n]], 1),
                    np.full(n, 0.5, np.float32), True, n)
        scrambled.append(PairScore(p.i, p.j, float(n), float(n), m, "sift", {}))
    res = estimate_coarse(views_a, views_b, scrambled)
    assert res.n_correspondences >= 40  # plenty of (wrong) 3D pairs were formed
    assert res.transform is None and "inlier" in res.message


def test_unknown_backend():
    with pytest.raises(ValueError, match="keypoints"):
        estimate_coarse([], [], [], backend="nope")
    assert {"keypoints", "dust3r"} <= set(COARSE_BACKENDS)


def test_dust3r_needs_checkout_and_checkpoint(tmp_path):
    v = View(look_at([0, -2, 1], [0, 0, 0.5]), np.zeros((H, W, 3), np.float32), np.ones((H, W), np.float32),
             np.ones((H, W), np.float32))
    with pytest.raises(InputError, match="repo=.*checkpoint="):
        estimate_coarse([v], [v], [(0, 0)], backend="dust3r")
    with pytest.raises(InputError, match="file not found"):
        estimate_coarse([v], [v], [(0, 0)], backend="dust3r", repo=str(tmp_path),
                        checkpoint=str(tmp_path / "missing.pth"))


def test_sample_depth_rejects_edges_and_discontinuities():
    depth = np.full((10, 12), 2.0, np.float32)
    depth[:, 6:] = 3.0  # a step: discontinuity between columns 5 and 6
    alpha = np.ones_like(depth)
    alpha[0:4, 0:3] = 0.5  # translucent corner
    view = View(look_at([0, -2, 1], [0, 0, 0.5]), np.zeros((10, 12, 3), np.float32), depth, alpha)
    # pixel (row 5, col 2) centre is uv (2.5, 5.5); bilinear between equal depths
    uv = np.array([[2.5, 5.5], [3.0, 6.0], [5.5, 5.0], [1.5, 1.5], [0.5, 5.5], [9.5, 5.5]])
    d, ok = sample_depth(view, uv)
    assert ok.tolist() == [True, True, False, False, False, True]
    np.testing.assert_allclose(d[ok], [2.0, 2.0, 3.0])


def test_depth_ratio_scale_known_scale():
    rng = np.random.default_rng(0)
    true_geom_1 = rng.uniform(1, 5, (30, 40))  # metric depth of image 1, image 2
    true_geom_2 = rng.uniform(2, 6, (30, 40))
    k_ref = 0.37  # foundation-model units per metre (shared by both of its depth maps)
    s_a, s_b = 1.8, 0.45  # model units per metre: B -> A scale is s_a / s_b = 4
    noise = lambda shape: np.exp(rng.normal(0, 0.05, shape))  # noqa: E731
    D1, D2 = s_a * true_geom_1, s_b * true_geom_2
    D1bar, D2bar = k_ref * true_geom_1 * noise(D1.shape), k_ref * true_geom_2 * noise(D2.shape)
    C1, C2 = rng.uniform(1, 10, D1.shape), rng.uniform(1, 3, D2.shape)  # different confidence totals
    D1[:5] = 0  # nothing rendered: ignored
    D2bar[-3:, :] = np.nan  # invalid prediction: ignored
    s = depth_ratio_scale(D1, D1bar, C1, D2, D2bar, C2)
    assert abs(s / 4.0 - 1) < 0.01
    # the literal paper expression equals the normalised one when the confidence totals agree
    C2_eq = C2 * (C1[D1 > 0].sum() / C2[np.isfinite(D2bar)].sum())
    lit = depth_ratio_scale(D1, D1bar, C1, D2, D2bar, C2_eq, normalize=False)
    assert abs(lit / depth_ratio_scale(D1, D1bar, C1, D2, D2bar, C2_eq) - 1) < 1e-9
    # exact without noise
    assert depth_ratio_scale(D1, k_ref * true_geom_1, C1, D2, k_ref * true_geom_2, C2) == pytest.approx(4.0, rel=1e-12)
    with pytest.raises(ValueError, match="no valid pixels"):
        depth_ratio_scale(np.zeros(4), np.ones(4), np.ones(4), np.ones(4), np.ones(4), np.ones(4))
