"""Viewpoint-free Sim(3) hypothesis generators (registration.features3d, registration.axes) against
independent oracles: the known transform of eval.pairs.make_pair, a transformed copy for the
descriptor's invariance, a random cloud for failure, and a second run for determinism."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from photoreg.demo.scene import make_room
from photoreg.eval.pairs import errors, make_pair, robust_extent
from photoreg.geometry.rotation import random_rotation
from photoreg.geometry.sim3 import Sim3
from photoreg.geometry.transform import transform_model
from photoreg.model import GaussianModel
from photoreg.registration import axes, features3d
from photoreg.registration.hypotheses import Hypothesis, model_cloud


def _shared_data() -> Path:
    env = os.environ.get("PHOTOREG_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


LEICA = _shared_data() / "wild" / "leica_sofort_top8192" / "leica-sofort-top8192.ply"
TOL = {"rot_deg": 2.0, "trans_pct": 2.0, "scale_pct": 2.0}  # the coarse target (a refinement follows)


def _ok(e):
    return all(e[k] < v for k, v in TOL.items())


def _random_cloud(n, seed):
    """Gaussians at uniformly random places with random orientations, sizes and colours."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return GaussianModel(torch.rand(n, 3, generator=g) * 4, q / q.norm(dim=1, keepdim=True),
                         torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.005), torch.full((n,), 2.0),
                         torch.randn(n, 1, 3, generator=g))


@pytest.fixture(scope="module")
def room():
    return make_room(seed=0, n_gaussians=12000)[0]


@pytest.fixture(scope="module")
def room_pair(room):
    return make_pair(room, 0.4, seed=3)


@pytest.fixture(scope="module")
def room_hyps(room_pair):
    return features3d.geometric_hypotheses(room_pair.a, room_pair.b, seed=0)


# --- the type ----------------------------------------------------------------------------------
def test_hypothesis_is_json_serialisable(room_hyps):
    assert room_hyps and all(isinstance(h, Hypothesis) and h.source == "features3d" for h in room_hyps)
    doc = json.loads(json.dumps([h.to_dict() for h in room_hyps]))
    assert len(doc[0]["transform"]["matrix"]) == 4 and doc[0]["score"] == room_hyps[0].score
    assert [h.score for h in room_hyps] == sorted((h.score for h in room_hyps), reverse=True)


# --- features3d --------------------------------------------------------------------------------
def test_descriptor_invariant_under_sim3_and_normal_flips(room_pair):
    """Every descriptor entry is a function of angles between unit vectors and of distance ratios within
    a k-NN neighbourhood, and the k-NN sets themselves are preserved by a similarity, so a transformed
    copy must give the same descriptors up to rounding. The model and cloud are float64 (the cloud of
    the copy equals the transformed cloud to ~1e-14), the descriptor arithmetic is float32: unit
    vectors, dot products and colour means carry a few float32 roundings (eps 6e-8), and the covariance
    shape ratios, normalised by the largest eigenvalue, an error of the same order times a small
    conditioning factor: measured <= 5e-7; we allow 1e-5 (~170 eps). A neighbour sitting within that of
    a histogram-bin edge, or a near-tie for the k-th neighbour, may flip one count (a discrete change):
    allowed for at most 1 % of the keypoints. (A perturbed part, not the room itself: the room is tiled
    on grids, whose exact distance ties a k-d tree may break either way.)"""
    m = room_pair.a.to(dtype=torch.float64)
    T = Sim3(torch.tensor(7.3, dtype=torch.float64), random_rotation(torch.Generator().manual_seed(5)), torch.tensor([40.0, -3.0, 11.0]))
    c1 = model_cloud(m)
    c2 = model_cloud(transform_model(m, T))
    assert c2.unit == pytest.approx(float(T.scale) * c1.unit, rel=1e-9)
    assert np.abs(c2.points - (T.apply(torch.from_numpy(c1.points)).numpy())).max() < 1e-9 * 7.3 * np.abs(c1.points).max() * 100
    keys = np.arange(0, len(c1), 7)
    d1, d2 = features3d.describe(c1, keys), features3d.describe(c2, keys)
    row = np.abs(d1 - d2).max(1)
    assert np.mean(row < 1e-5) >= 0.99, np.sort(row)[-10:]
    # sign-free normals: flipping every normal changes nothing at all
    c1.normals = -c1.normals
    assert np.abs(features3d.describe(c1, keys) - d1).max() == 0


def test_features3d_recovers_room_parts(room_pair, room_hyps):
    ext = robust_extent(room_pair.a.means)
    e = errors(room_hyps[0].transform, room_pair.truth, room_pair.b.means, ext)
    assert _ok(e), e
    assert room_hyps[0].score >= features3d.CONFIDENT_SCORE
    assert room_hyps[0].info["confidence"] == "confident"


@pytest.mark.skipif(not LEICA.exists(), reason=f"shared wild model {LEICA} is absent "
                    "(set PHOTOREG_SHARED_DATA to the shared data folder)")
def test_features3d_recovers_wild_model_parts():
    from photoreg import load_model

    pair = make_pair(load_model(LEICA), 0.3, seed=5)  # a hold-out seed: parameters were chosen on 0-4
    hyps = features3d.geometric_hypotheses(pair.a, pair.b)
    e = errors(hyps[0].transform, pair.truth, pair.b.means, robust_extent(pair.a.means))
    assert _ok(e), e
    assert hyps[0].info["seconds"] < 60  # ~4 s of CPU on an idle machine; generous for a shared one


def test_features3d_reports_failure_on_random_cloud(room_pair):
    hyps = features3d.geometric_hypotheses(room_pair.a, _random_cloud(4000, 1))
    assert all(h.score < features3d.FAILURE_SCORE and h.info["confidence"] == "none" for h in hyps)


def test_features3d_is_deterministic(room_pair, room_hyps):
    again = features3d.geometric_hypotheses(room_pair.a, room_pair.b, seed=0)
    assert len(again) == len(room_hyps)
    for h, g in zip(room_hyps, again):
        assert torch.equal(h.transform.matrix(), g.transform.matrix()) and h.score == g.score


def test_shared_clouds_give_the_same_hypotheses(room_pair, room_hyps):
    """register() builds both clouds once and hands them to every view-free stage: the same
    hypotheses as each stage building its own (the second implementation here)."""
    from photoreg.registration.hypotheses import model_clouds
    from photoreg.registration.verify import geometric_agreement

    clouds = model_clouds(room_pair.a, room_pair.b, seed=0)
    given = features3d.geometric_hypotheses(room_pair.a, room_pair.b, seed=0, clouds=clouds)
    assert [h.score for h in given] == [h.score for h in room_hyps]
    assert all(torch.equal(h.transform.matrix(), g.transform.matrix()) for h, g in zip(room_hyps, given))
    own = axes.principal_axes_hypotheses(room_pair.a, room_pair.b, seed=0)
    shared = axes.principal_axes_hypotheses(room_pair.a, room_pair.b, seed=0, clouds=clouds)
    assert [h.score for h in shared] == [h.score for h in own]
    Ts = [h.transform for h in room_hyps]
    assert geometric_agreement(room_pair.a, room_pair.b, Ts, clouds=clouds) == \
        geometric_agreement(room_pair.a, room_pair.b, Ts)


def _brute_nearest(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Index of each src row's nearest dst row, by computing every distance (the oracle for the trees)."""
    out = np.empty(len(src), np.int64)
    for i in range(0, len(src), 256):
        out[i:i + 256] = ((src[i:i + 256, None, :] - dst[None]) ** 2).sum(-1).argmin(1)
    return out


def _brute_pairs(src_p, src_n, src_c, dst_p, dst_n, dst_c, unit, thr, normal_cos, colour_scale):
    j = _brute_nearest(np.concatenate([src_p / unit, src_c * colour_scale], 1),
                       np.concatenate([dst_p / unit, dst_c * colour_scale], 1))
    ok = (np.linalg.norm(dst_p[j] - src_p, axis=1) <= thr) & (np.abs((src_n * dst_n[j]).sum(1)) >= normal_cos)
    return np.flatnonzero(ok), j[ok]


@pytest.mark.parametrize("wrong", [False, True])
def test_pairs_and_overlap_score_match_brute_force(room_pair, wrong):
    """The colour-aware ICP pairs and the overlap score search their neighbours with pruned k-d tree
    queries; the same pairs and fractions as nearest neighbours found by computing every distance,
    at the true transform and at one 3 deg and 3 % off (fewer points paired, more searched in full)."""
    from photoreg.registration.hypotheses import apply_np, model_clouds, overlap_score, symmetric_pairs

    a, b = model_clouds(room_pair.a, room_pair.b, seed=0)
    T = room_pair.truth
    if wrong:
        from scipy.spatial.transform import Rotation

        # x -> c + 1.03 dR (T(x) - c), about A's centroid c
        dR = torch.from_numpy(Rotation.from_rotvec(np.radians(3.0) * np.array([0.6, 0.0, 0.8])).as_matrix())
        c = torch.from_numpy(a.points.mean(0))
        T = Sim3(T.scale * 1.03, dR @ T.R, c + 1.03 * dR @ (T.t - c))
    rng = np.random.default_rng(0)
    ia = np.sort(rng.choice(len(a), 3000, replace=False))
    ib = np.sort(rng.choice(len(b), 3000, replace=False))
    xb, nb, cb = apply_np(T, b.points[ib]), b.normals[ib] @ T.R.numpy().T, b.colours[ib]
    u, thr, cs = a.unit, 3.0 * a.unit, 100.0
    from scipy.spatial import cKDTree

    a6 = cKDTree(np.concatenate([a.points / u, a.colours * cs], 1))
    x, q, m = symmetric_pairs(a, ia, xb, nb, cb, thr, 0.8, cs, a6)
    sb, ja = _brute_pairs(xb, nb, cb, a.points, a.normals, a.colours, u, thr, 0.8, cs)
    sa, jb = _brute_pairs(a.points[ia], a.normals[ia], a.colours[ia], xb, nb, cb, u, thr, 0.8, cs)
    assert len(sb) + len(sa) > (50 if wrong else 2000)
    np.testing.assert_array_equal(x, np.concatenate([xb[sb], xb[jb]]))
    np.testing.assert_array_equal(q, np.concatenate([a.points[ja], a.points[ia][sa]]))
    np.testing.assert_array_equal(m, np.concatenate([a.normals[ja], a.normals[ia][sa]]))
    # the overlap score: every point of each side (no subsampling), brute-force neighbours in the
    # (position / unit, RGB * units / colour_tol) space it documents
    n = max(len(a), len(b))
    o = overlap_score(a, b, T, units=3.0, max_points=n)
    xa_all, na_all = apply_np(T, b.points), b.normals @ T.R.numpy().T
    cw = 3.0 / 0.1
    fr = []
    for sp, sn, sc, dp, dn, dc in ((xa_all, na_all, b.colours, a.points, a.normals, a.colours),
                                   (a.points, a.normals, a.colours, xa_all, na_all, b.colours)):
        j = _brute_nearest(np.concatenate([sp / u, sc * cw], 1), np.concatenate([dp / u, dc * cw], 1))
        inl = ((np.linalg.norm(dp[j] - sp, axis=1) <= 3.0 * u) & (np.abs((sn * dn[j]).sum(1)) >= 0.8)
               & (np.linalg.norm(dc[j] - sc, axis=1) <= 0.1))
        fr.append(inl.mean())
    assert o["fraction_b"] == pytest.approx(fr[0], abs=1e-12) and o["fraction_a"] == pytest.approx(fr[1], abs=1e-12)
    assert (o["fraction"] < 0.3) if wrong else (o["fraction"] > 0.3)


def test_tiny_models_give_no_hypotheses(room):
    assert features3d.geometric_hypotheses(room.subset(torch.arange(5)), room) == []


# --- axes --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def full_pair(room):
    return make_pair(room, 0.9, seed=1)  # both parts hold ~all of the room


def test_axes_recovers_full_overlap(full_pair):
    hyps = axes.principal_axes_hypotheses(full_pair.a, full_pair.b)
    assert 1 <= len(hyps) <= 8 and all(h.source == "axes" for h in hyps)
    e = errors(hyps[0].transform, full_pair.truth, full_pair.b.means, robust_extent(full_pair.a.means))
    assert _ok(e), e
    assert hyps[0].score >= axes.CONFIDENT_SCORE
    # proper rotations only, and the seeds cover the 4 sign combinations of the sorted assignment
    assert all(float(torch.det(h.transform.R)) > 0 for h in hyps)
    json.dumps([h.to_dict() for h in hyps])
    # deterministic
    again = axes.principal_axes_hypotheses(full_pair.a, full_pair.b)
    assert [h.score for h in again] == [h.score for h in hyps]
    assert torch.equal(again[0].transform.matrix(), hyps[0].transform.matrix())


def test_axis_seeds_are_proper_and_complete():
    rng = np.random.default_rng(0)
    E = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    distinct = axes.axis_seeds(np.zeros(3), np.array([9.0, 4.0, 1.0]), E, np.zeros(3), np.array([9.0, 4.0, 1.0]), E)
    assert len(distinct) == 4  # one assignment, 4 proper sign combinations
    R = [s[0].R.numpy() for s in distinct]
    assert all(abs(np.linalg.det(r) - 1) < 1e-9 for r in R)
    assert any(np.allclose(r, np.eye(3), atol=1e-9) for r in R)
    near = axes.axis_seeds(np.zeros(3), np.array([1.0, 1.0, 1.0]), E, np.zeros(3), np.array([1.0, 1.0, 1.0]), E)
    assert len(near) == 24  # all 6 permutations x 4 signs when the eigenvalues are equal
    # two close eigenvalues: the in-plane angle is sampled every 30 deg, both ways round the third
    # axis; a B rotated by 100 deg about that axis then has a seed within 15 deg of the truth
    from scipy.spatial.transform import Rotation
    Rt = Rotation.from_rotvec(np.radians(100) * E[:, 2]).as_matrix()  # maps B onto A
    plane = axes.axis_seeds(np.zeros(3), np.array([5.0, 4.5, 1.0]), E, np.zeros(3), np.array([5.0, 4.5, 1.0]), Rt.T @ E)
    assert len(plane) == 24 and all(abs(np.linalg.det(s[0].R.numpy()) - 1) < 1e-9 for s in plane)
    best = min(np.degrees(np.arccos(np.clip((np.trace(s[0].R.numpy() @ Rt.T) - 1) / 2, -1, 1))) for s in plane)
    assert best <= 15.0 + 1e-6


def test_axes_reports_failure_on_random_cloud(room_pair):
    hyps = axes.principal_axes_hypotheses(room_pair.a, _random_cloud(3000, 2))
    assert all(h.score < axes.FAILURE_SCORE for h in hyps)


def test_generators_do_not_import_the_cli():
    code = ("import sys; import photoreg.registration.features3d, photoreg.registration.axes; "
            "sys.exit('photoreg.cli' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0
