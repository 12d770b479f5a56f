"""Retrieval of overlapping cross-model view pairs: SIFT (default) and DINOv2 backends."""

import importlib.util

import numpy as np
import pytest
import torch

from photoreg.camera import Camera
from photoreg.geometry.rotation import rotvec_to_matrix
from photoreg.geometry.sim3 import Sim3
from photoreg.registration.matching import (FEATURE_BACKENDS, extract_features, match_features, match_views,
                                        verify_matches)
from photoreg.registration.retrieval import RETRIEVAL_BACKENDS, rank_pairs, shortlist_scores
from photoreg.registration.views import View
from _scenes import corner_scene
from photoreg.rendering import render

W, H = 96, 72


textured_wall_scene = corner_scene


def look_at(eye, target, fov_deg=60.0):
    return Camera.look_at(eye, target, (0.0, 0.0, 1.0), fov_deg=fov_deg, width=W, height=H)


def make_view(model, cam, idx=0):
    with torch.no_grad():
        o = render(model, cam, backend="torch")
    return View(cam, o.rgb.numpy().astype(np.float32).clip(0, 1), o.depth.numpy().astype(np.float32),
                o.alpha.numpy().astype(np.float32), idx)


T_TRUE = Sim3(torch.tensor(0.4, dtype=torch.float64),
              rotvec_to_matrix(torch.tensor([-0.6, 0.2, 1.4], dtype=torch.float64)),
              torch.tensor([-3.0, 0.5, 2.0], dtype=torch.float64))  # B -> A

# (eye, target) in A's frame. A holds x < 0.6 of the scene, B holds x > -0.6.
SPEC_A = [([-0.2, -2.3, 1.5], [0.0, 0.6, 0.5]),   # 0: the shared middle
          ([0.3, -0.6, 0.9], [-1.5, 0.2, 0.8])]   # 1: the side wall x=-L, in A only
SPEC_B = [([-0.4, -2.2, 1.2], [-0.1, 0.5, 0.6]),  # 0: the shared middle
          ([0.4, -0.6, 0.9], [1.5, 1.0, 0.4])]    # 1: the far right corner, in B only
OVERLAP, DISJOINT = (0, 0), (1, 1)


@pytest.fixture(scope="module")
def views():
    full = textured_wall_scene(0)
    x = full.means[:, 0]
    model_a = full.subset(x < 0.6)
    model_b = T_TRUE.inverse().apply_to_model(full.subset(x > -0.6))
    va = [make_view(model_a, look_at(e, t), k) for k, (e, t) in enumerate(SPEC_A)]
    vb = [make_view(model_b, T_TRUE.inverse().apply_to_camera(look_at(e, t)), k) for k, (e, t) in enumerate(SPEC_B)]
    return va, vb


def test_sift_ranks_overlap_first_and_disjoint_last(views):
    va, vb = views
    ranked = rank_pairs(va, vb, top_k=None)
    assert len(ranked) == 4 and {(p.i, p.j) for p in ranked} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert (ranked[0].i, ranked[0].j) == OVERLAP
    assert ranked[0].score >= 12 and ranked[0].n_matches == ranked[0].score
    disjoint = next(p for p in ranked if (p.i, p.j) == DISJOINT)
    assert disjoint.score == min(p.score for p in ranked) == 0
    assert (ranked[-1].i, ranked[-1].j) == DISJOINT or ranked[-1].score == disjoint.score
    # best first, and the matches are the verified ones, indexing the cached features
    assert all(a.score >= b.score for a, b in zip(ranked, ranked[1:]))
    fa, fb = extract_features(va[0]), extract_features(vb[0])
    m = ranked[0].matches
    assert m.verified and m.pairs[:, 0].max() < len(fa) and m.pairs[:, 1].max() < len(fb)
    # deterministic, and top_k truncates the same ranking
    again = rank_pairs(va, vb, top_k=None)
    assert [(p.i, p.j, p.score) for p in again] == [(p.i, p.j, p.score) for p in ranked]
    top1 = rank_pairs(va, vb, top_k=1)
    assert len(top1) == 1 and (top1[0].i, top1[0].j) == OVERLAP


def test_sift_shortlist(views):
    va, vb = views
    cheap = shortlist_scores(va, vb)
    assert cheap.shape == (2, 2) and cheap[OVERLAP] == cheap.max()
    # only `shortlist` pairs are matched fully, chosen by the cheap score
    ranked = rank_pairs(va, vb, top_k=None, shortlist=1)
    assert [(p.i, p.j) for p in ranked] == [OVERLAP]
    for kind in ("rootsift", "color", "rootsift+color"):
        ranked = rank_pairs(va, vb, top_k=1, shortlist=4, shortlist_kind=kind)
        assert (ranked[0].i, ranked[0].j) == OVERLAP
    with pytest.raises(ValueError, match="putative"):
        rank_pairs(va, vb, shortlist_kind="nope")


def test_features_cached_masked_and_matches_mutual(views):
    va, vb = views
    f = extract_features(va[0])
    assert extract_features(va[0]) is f  # cached per view
    assert len(f) > 20 and f.descriptors.shape == (len(f), 128)
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    ij = np.rint(f.keypoints).astype(int)
    assert (va[0].alpha[ij[:, 1], ij[:, 0]] > 0.9).all() and (va[0].depth[ij[:, 1], ij[:, 0]] > 0).all()
    m = match_features(f, extract_features(vb[0]))
    assert len(np.unique(m.pairs[:, 0])) == len(m) == len(np.unique(m.pairs[:, 1]))  # one-to-one
    assert (m.ratio < 0.8).all()
    v = verify_matches(f, extract_features(vb[0]), m)
    assert v.verified and len(v) <= len(m) and set(map(tuple, v.pairs)) <= set(map(tuple, m.pairs))
    m2 = match_views(va[0], vb[0])
    np.testing.assert_array_equal(m2.pairs, v.pairs)  # deterministic (seeded)
    # a view with nothing rendered has no features
    empty = View(va[0].camera, va[0].rgb, np.zeros_like(va[0].depth), np.zeros_like(va[0].alpha))
    assert len(extract_features(empty)) == 0 and len(match_features(extract_features(empty), f)) == 0


def test_unknown_backends(views):
    va, vb = views
    with pytest.raises(ValueError, match="dinov2.*sift"):
        rank_pairs(va, vb, backend="nope")
    with pytest.raises(ValueError, match="sift"):
        extract_features(va[0], backend="nope")
    assert {"sift", "dinov2"} <= set(RETRIEVAL_BACKENDS) and "sift" in FEATURE_BACKENDS


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None,
                    reason="transformers is not installed (pip install 'photoreg[dinov2]'); dinov2 backend untested")
def test_dinov2_backend_tiny_random_model(views, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                       patch_size=14, image_size=56)
    Dinov2Model(cfg).save_pretrained(tmp_path)
    va, vb = views
    # views against themselves: identical images embed identically, so the diagonal pairs come first
    vs = va + vb
    ranked = rank_pairs(vs, vs, backend="dinov2", top_k=None, model=str(tmp_path), image_size=56)
    assert len(ranked) == 16
    assert {(p.i, p.j) for p in ranked[:4]} == {(k, k) for k in range(4)}
    assert all(abs(p.score - 1) < 1e-5 for p in ranked[:4])
    assert all(a.score >= b.score - 1e-6 for a, b in zip(ranked, ranked[1:]))
    assert all(p.matches is None and p.backend == "dinov2" for p in ranked)
    # cross-model call: well-formed, symmetric options, deterministic
    r1 = rank_pairs(va, vb, backend="dinov2", top_k=3, model=str(tmp_path), pooling="mean", image_size=56)
    r2 = rank_pairs(va, vb, backend="dinov2", top_k=3, model=str(tmp_path), pooling="mean", image_size=56)
    assert len(r1) == 3 and [(p.i, p.j, p.score) for p in r1] == [(p.i, p.j, p.score) for p in r2]
    with pytest.raises(ValueError, match="cls"):
        rank_pairs(va, vb, backend="dinov2", model=str(tmp_path), pooling="max")
