"""The registration front-end: viewpoints for models without cameras, and the hypothesis verifier."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import photoreg  # noqa: F401
from photoreg.geometry.sim3 import Sim3
from photoreg.geometry.rotation import rotvec_to_matrix
from photoreg.model import GaussianModel
from photoreg.registration.hypotheses import Hypothesis
from photoreg.registration.verify import margins, rank_hypotheses, verify
from photoreg.registration.views import choose_viewpoints

from _scenes import shell_object


def _rotated(model: GaussianModel, seed: int) -> GaussianModel:
    from scipy.spatial.transform import Rotation

    R = torch.as_tensor(Rotation.random(random_state=seed).as_matrix())
    return Sim3(torch.tensor(1.0), R, torch.zeros(3, dtype=torch.float64)).apply_to_model(model)


def test_a_shell_object_is_viewed_from_outside_whatever_its_up_axis():
    """A trained object is a surface shell with almost nothing near its centre: from inside, every
    view is a close-up blur (the old rule called it "hollow" and looked from inside)."""
    obj = shell_object(seed=0)
    for seed in (0, 1):
        cams, info = choose_viewpoints(_rotated(obj, seed), n=6, width=64, height=48)
        assert info["chosen"].startswith("outside"), info
        for c in cams:  # every camera outside the shell, looking at it
            assert float(c.center.norm()) > 1.5
            assert float(torch.dot(c.R[2], -c.center / c.center.norm())) > 0.95


def test_a_room_is_covered_by_the_chosen_viewpoints():
    """A room (the demo's, open at the top): whichever layout the probe renders prefer, the views
    together see nearly all of it (frustum and front of the cameras), and each view shows the room."""
    from photoreg.demo.scene import make_room
    from photoreg.rendering import render
    from photoreg.rendering.projection import frustum_cull

    room, _ = make_room(seed=0, n_gaussians=20_000)
    cams, info = choose_viewpoints(room, n=12, width=64, height=48)
    seen = torch.zeros(len(room), dtype=torch.bool)
    for c in cams:
        seen[frustum_cull(room.means, c, 1e-3)] = True
        assert float((render(room, c).alpha > 0.5).float().mean()) > 0.3
    assert float(seen.float().mean()) > 0.9, info


def test_an_object_inside_background_is_viewed_around_its_core_with_the_background_cropped():
    """An object (a small textured shell) inside a large sphere of background Gaussians (sky, far
    walls) that outnumber it: views centred on the bulk would look through the background."""
    obj = shell_object(seed=1, n=5000, radius=0.5)
    g = np.random.default_rng(2)
    bg = shell_object(seed=3, n=9000, radius=12.0)
    bg = bg.replace(means=bg.means + torch.as_tensor(g.normal(0, 1.5, (len(bg), 3)), dtype=torch.float32),
                    log_scales=bg.log_scales + math.log(4.0))
    scene = GaussianModel.concatenate([obj, bg])
    cams, info = choose_viewpoints(scene, n=6, width=64, height=48)
    assert info["chosen"] in ("outside_core", "outside_inner"), info
    centre, radius = info["crop"]
    assert np.linalg.norm(centre) < 0.3 and 0.4 < radius < 3.0, info["crop"]


@pytest.fixture(scope="module")
def demo_pair():
    from photoreg.demo.run import make_demo_pair

    return make_demo_pair(0.5, seed=4, n_gaussians=20_000, width=128)


def test_the_verifier_prefers_the_true_transform_among_decoys(demo_pair):
    d = demo_pair
    truth = d["truth"]
    pivot = d["model_a"].means.double().mean(0)

    def about_pivot(rotvec, scale=1.0):
        R = rotvec_to_matrix(torch.as_tensor(rotvec, dtype=torch.float64))
        D = Sim3(torch.tensor(scale), R, pivot - scale * (R @ pivot))
        return D @ truth

    decoys = [about_pivot([0, 0, math.radians(8)]), about_pivot([0, 0, 0], 1.15), about_pivot([math.pi, 0, 0]),
              about_pivot([0.3, -0.2, 0.5], 0.8), Sim3.identity()]
    hyps = [Hypothesis(T, f"decoy{k}", 1.0) for k, T in enumerate(decoys)] + [Hypothesis(truth, "truth", 0.0)]
    ranked = rank_hypotheses(d["model_a"], d["model_b"], hyps, d["cams_a"], d["cams_b"],
                             extent_a=float(d["meta"]["extent"]))
    assert ranked[0][0].source == "truth"
    best = ranked[0][1]
    # every decoy verifies at less than half as well in the renders, and the truth lays more of the
    # centres onto each other than any decoy (the same Gaussians in both parts: a large share)
    margin, _ = margins(ranked, d["model_b"].means, float(d["meta"]["extent"]))
    assert margin > 0.5 * best.score > 0
    assert best.geometric > max(v.geometric for h, v in ranked if h.source != "truth")
    # the truth's agreeing pixels are in the overlap: their centroid lies inside A's bounds
    lo, hi = d["model_a"].means.double().min(0).values, d["model_a"].means.double().max(0).values
    p = torch.as_tensor(ranked[0][1].points)
    assert bool(((p > lo) & (p < hi)).all())


def test_the_verifier_is_invariant_to_the_frames_of_both_models(demo_pair):
    """Moving A and B by any similarity (and the hypothesis with them) changes nothing it measures
    beyond rendering rounding: its tolerances are relative."""
    d = demo_pair
    ext = float(d["meta"]["extent"])
    base = verify(d["model_a"], d["model_b"], d["truth"], d["cams_a"], d["cams_b"])
    G = Sim3(torch.tensor(3.7), rotvec_to_matrix(torch.tensor([0.4, 1.1, -0.3], dtype=torch.float64)),
             torch.tensor([5.0, -2.0, 1.0], dtype=torch.float64))
    moved = verify(G.apply_to_model(d["model_a"]), d["model_b"], G @ d["truth"],
                   [G.apply_to_camera(c) for c in d["cams_a"]], d["cams_b"])
    assert abs(moved.score - base.score) < 0.02 and base.score > 0.1
    assert ext > 0


def test_known_point_pairs_are_one_more_hypothesis(demo_pair):
    """register(points=...) with no other generator: the fit of noisy pairs is verified and refined,
    and lands on the truth within the pairs' noise (0.1 % of the extent, 30 pairs: ~0.02 % expected)."""
    from photoreg.eval.metrics import transform_errors
    from photoreg.registration.pipeline import RegistrationConfig, register

    d = demo_pair
    ext = float(d["meta"]["extent"])
    g = torch.Generator().manual_seed(0)
    src = d["model_b"].means.double()[torch.randperm(len(d["model_b"]), generator=g)[:30]]
    dst = d["truth"].apply(src) + 1e-3 * ext * torch.randn(30, 3, generator=g, dtype=torch.float64)
    cfg = RegistrationConfig(generators=(), refine=False, progress=False)
    r = register(d["model_a"], d["model_b"], d["cams_a"], d["cams_b"], config=cfg,
                 points=(src.numpy(), dst.numpy(), None))
    assert [h["source"] for h in r.stages["hypotheses"]] == ["points"]
    e = transform_errors(r.transform, d["truth"], d["model_b"].means, ext)
    # least squares from N pairs with noise sigma (per axis): rotation error ~ sqrt(3/2) sigma / (r sqrt(N)),
    # r the RMS distance of the points from their centroid; 5x that is a bound a correct fit meets
    spread = float((src - src.mean(0)).norm(dim=1).pow(2).mean().sqrt())
    bound_deg = math.degrees(5 * math.sqrt(1.5) * 1e-3 * ext / (spread * math.sqrt(30)))
    assert e["rotation_deg"] < bound_deg and e["translation_frac"] < 5e-3 and e["scale_rel"] < 5e-3, (e, bound_deg)
    assert r.success, r.reason


def test_a_refinement_that_verifies_worse_than_its_start_is_not_kept(monkeypatch):
    """Refinement is a polish: when its result verifies clearly worse than the hypothesis it started
    from, register() keeps the hypothesis (and says so). The refinement here is replaced by one that
    moves 8 deg away; the oracle is the winning hypothesis' own transform."""
    from photoreg.demo.run import make_demo_pair
    from photoreg.registration import pipeline, refine as refine_mod

    d = make_demo_pair(0.5, seed=0, n_gaussians=8_000, width=128)

    real_refine = refine_mod.refine

    def wandering(model_a, model_b, T, cams, **kw):
        if kw.get("max_iters") == 0:  # the residual at the start, measured as the refinement measures it
            return real_refine(model_a, model_b, T, cams, **kw)
        R = rotvec_to_matrix(torch.tensor([0.0, math.radians(8.0), 0.0], dtype=torch.float64))
        moved = Sim3(T.scale, R @ T.R, T.t)
        return refine_mod.RefineResult(moved, 0.1, 0.05, 0.5, [(64, 0, 0.1)], 1)

    monkeypatch.setattr(pipeline, "refine", wandering)
    cfg = pipeline.RegistrationConfig(match_width=128, generators=("keypoints",), progress=False)
    r = pipeline.register(d["model_a"], d["model_b"], d["cams_a"], d["cams_b"], config=cfg)
    start = r.stages["hypotheses"][0]["transform"]["matrix"]
    assert r.stages["refine"]["kept"] is False
    assert r.stages["refine"]["verify_refined"] < (1 - pipeline.REFINED_WORSE) * r.evidence["verify_score"]
    np.testing.assert_allclose(r.transform.matrix().numpy(), np.asarray(start), atol=1e-9)
    assert r.evidence["coarse_refined_deg"] > 7.9  # the stability term still sees how far it wanted to go
    # the kept hypothesis' photometric evidence is over the pixels where both models show the same
    # surface, as for a refined answer; over every pixel both render (where one model's missing part
    # shows the other's far side) it is larger
    from photoreg.registration.refine import photometric_residual
    from photoreg.registration.views import robust_bounds

    T = r.transform  # the refinement's views for a keypoint hypothesis: the best pairs' cameras
    cams = [c for p in r.pairs[:5] for c in (d["cams_a"][p["a"]], T.apply_to_camera(d["cams_b"][p["b"]]))][:10]
    near = 1e-3 * robust_bounds(d["model_a"])[1]
    _, everywhere = photometric_residual(d["model_a"], d["model_b"], T, cams, width=256, near=near)
    assert 0 < r.evidence["photometric_residual"] < everywhere


def test_a_model_against_itself_agrees_on_every_covisible_pixel_of_the_overlap_views(demo_pair):
    """Closed form: B = A moved by G and T = G^-1 render the same images, so every pixel both render
    agrees (depth and colour weights exp(0) = 1, up to rendering rounding)."""
    from photoreg.registration.verify import verify_on_overlap

    d = demo_pair
    a = d["model_a"]
    G = Sim3(torch.tensor(0.4), rotvec_to_matrix(torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64)),
             torch.tensor([3.0, 1.0, -2.0], dtype=torch.float64))
    v = verify_on_overlap(a, G.apply_to_model(a), G.inverse(), d["cams_a"], [G.apply_to_camera(c) for c in d["cams_a"]],
                          extent=float(d["meta"]["extent"]))
    assert len(v.cameras) > 0
    assert v.surface_agreement > 0.98 and v.covisible > 0.9


def test_the_overlap_views_look_at_the_overlap_and_a_transform_without_one_has_none():
    """Two halves of a textured plane (x in [0, 10], shared x in [4, 6]): of a camera aimed at the
    shared strip and one aimed at x = 1 (its frustum ends at x ~ 1.6), the first ranks first and the
    second, seeing none of the overlap, is left out; a transform that moves B far away leaves none."""
    from photoreg.camera import Camera
    from photoreg.geometry.sh import C0
    from photoreg.registration.verify import overlap_cameras, verify_on_overlap

    g = np.random.default_rng(0)
    n = 6000
    p = np.stack([g.uniform(0, 10, n), g.uniform(-1, 1, n), np.zeros(n)], 1)
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    ls = torch.log(torch.tensor([[0.06, 0.06, 0.005]])).expand(n, 3).clone()
    col = torch.tensor(g.uniform(0.1, 0.9, (n, 1)) * np.ones((1, 3)), dtype=torch.float32)
    plane = GaussianModel(torch.tensor(p, dtype=torch.float32), q, ls, torch.full((n,), 4.0),
                          ((col - 0.5) / C0)[:, None, :])
    x = plane.means[:, 0]
    a, b = plane.subset(torch.nonzero(x <= 6).squeeze(1)), plane.subset(torch.nonzero(x >= 4).squeeze(1))

    def looking_at(cx):
        return Camera.look_at((cx, 0.0, -3.0), (cx, 0.0, 0.0), up=(0.0, -1.0, 0.0), fov_deg=20, width=64, height=48)

    at_shared, at_only_a = looking_at(5.0), looking_at(1.0)
    cams = overlap_cameras(a, b, Sim3.identity(), [at_only_a, at_shared], [], extent=10.0, k=2)
    assert cams == [at_shared]
    v = verify_on_overlap(a, b, Sim3.identity(), [at_only_a, at_shared], [], extent=10.0)
    assert v.surface_agreement > 0.98  # the same Gaussians, the same images
    far = Sim3(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
               torch.tensor([1000.0, 0.0, 0.0], dtype=torch.float64))
    assert overlap_cameras(a, b, far, [at_only_a, at_shared], [], extent=10.0) == []
    assert verify_on_overlap(a, b, far, [at_only_a, at_shared], [], extent=10.0).surface_agreement == 0.0


def test_confidence_is_measured_against_the_pairs_own_chance_level():
    """The agreement and margin terms compare the answer with what the wrong hypotheses verify at on
    the same pair (pipeline._chance), so a pair whose every verify score is lower by one factor (a
    darker or plainer object fills fewer agreeing pixels for every hypothesis alike) gets the same
    terms, as long as the scores stay above the absolute floors; an answer no better than chance
    gets nothing from either, however high its score."""
    from photoreg.registration.pipeline import CONFIDENCE_TERMS, confidence_from

    def evidence(final, null, runner_up):
        return {"verify_final": final, "verify_score": final, "verify_margin": final - runner_up,
                "verify_null": null, "overlap_fraction": 0.3, "residual_ratio": 0.4, "coarse_refined_deg": 0.2,
                "coarse_refined_scale": 0.001}

    def terms(e):
        return {k: float(np.clip(CONFIDENCE_TERMS[k](e), 0, 1)) for k in ("agreement", "margin")}

    # small margins: the ratio route decides; the absolute floors are met at both levels
    low, high = evidence(0.045, 0.015, 0.025), evidence(0.09, 0.03, 0.05)
    assert terms(low)["margin"] == pytest.approx(terms(high)["margin"], abs=1e-9)
    assert terms(low)["agreement"] == pytest.approx(terms(high)["agreement"], abs=1e-9)
    assert 0 < terms(low)["agreement"] < 1 and 0 < terms(low)["margin"] < 1
    assert confidence_from(low)[0] == pytest.approx(confidence_from(high)[0], abs=1e-9)
    # at chance: the answer verifies like the wrong hypotheses and hardly better than the runner-up
    at_chance = evidence(0.30, 0.29, 0.295)
    assert terms(at_chance)["agreement"] == 0.0 and terms(at_chance)["margin"] == 0.0
    assert confidence_from(at_chance)[0] <= 0.25


def test_confidence_is_capped_by_its_weakest_term(monkeypatch):
    """One term barely above the level of wrong answers must not carry a registration on the others:
    with four terms at 1, the geometric mean of a fifth at 0.05 is 0.55, above the success threshold.
    Oracle: the closed form, min(geometric mean, 0.25 + 2.5 * weakest term), and the cap's two ends (0.25
    where a term is 0, as before; no effect from a weakest term of 0.3 up)."""
    from photoreg.registration import pipeline
    from photoreg.registration.config import RegistrationConfig

    def conf_with(values):
        monkeypatch.setattr(pipeline, "CONFIDENCE_TERMS", {f"t{i}": (lambda e, v=v: v) for i, v in enumerate(values)})
        return pipeline.confidence_from({})

    threshold = RegistrationConfig().min_confidence
    for weak in (0.0, 0.01, 0.05, 0.09, 0.1, 0.2, 0.3, 0.6, 1.0):
        values = [1.0, 1.0, weak, 1.0, 1.0]
        mean = max(weak, 1e-6) ** (1 / 5)
        conf, weakest = conf_with(values)
        assert weakest == "t2" or weak == 1.0
        assert conf == pytest.approx(min(mean, 0.25 + 2.5 * weak), abs=1e-12)
        assert (conf >= threshold) == (weak >= 0.1 - 1e-12)
    assert conf_with([0.3, 0.9, 0.8, 1.0, 0.7])[0] == pytest.approx((0.3 * 0.9 * 0.8 * 0.7) ** (1 / 5))  # no cap
    # as the weakest term leaves 0 the confidence rises with it, never above the cap: 0.05 is not a success
    w = np.linspace(0.0, 0.4, 401)
    steps = np.array([conf_with([1.0, 1.0, 1.0, 1.0, x])[0] for x in w])
    assert (np.diff(steps) >= 0).all() and (steps <= 0.25 + 2.5 * w + 1e-12).all()


def test_the_chance_level_leaves_out_the_answers_near_misses():
    """Chance is what answers unrelated to the best verify at. Hypotheses a few degrees from it lay much
    of the same surface onto A and verify nearly as well (a room seen from its cameras); counted as
    chance they refused a right answer. Oracle: the median of the scores of the hypotheses more than
    NEAR_MISS_DEG from the best, by construction of the rotations."""
    from photoreg.registration.pipeline import NEAR_MISS_DEG, chance_level, confidence_from

    def about(axis, deg):
        return rotvec_to_matrix(torch.tensor(axis, dtype=torch.float64) * math.radians(deg))

    best = about([0.3, -0.5, 0.8], 37.0)
    near = [about(axis, f * NEAR_MISS_DEG) @ best for axis, f in (([0, 0, 1], 0.5), ([1, 0, 0], 0.9), ([0, 1, 1], 0.3),
                                                                  ([1, -1, 0], 0.7))]
    far = [about([0, 1, 0], 90.0) @ best, about([1, 1, 0], 170.0) @ best, about([0, 0, 1], 1.5 * NEAR_MISS_DEG) @ best]
    scores = [0.33, 0.31, 0.30, 0.29, 0.28, 0.05, 0.02, 0.08]
    rotations = [best, *near, *far]
    assert chance_level(scores, rotations) == pytest.approx(0.05)  # median of 0.05, 0.02, 0.08
    assert chance_level(scores) == pytest.approx(np.median(scores[1:]))  # without rotations: every other one
    assert chance_level(scores[:5], rotations[:5]) == 0.0  # near misses only: no measure of chance
    assert chance_level(scores[:1], rotations[:1]) == 0.0

    # the same answer and rivals: refused against its near misses, accepted against chance
    e = {"verify_final": 0.33, "verify_score": 0.33, "verify_margin": 0.25, "overlap_fraction": 0.9,
         "residual_ratio": 0.4, "coarse_refined_deg": 0.2, "coarse_refined_scale": 0.001, "combined_ratio": 3.7}
    assert confidence_from({**e, "verify_null": chance_level(scores)})[0] < 0.5
    assert confidence_from({**e, "verify_null": chance_level(scores, rotations)})[0] > 0.9


def test_geometric_agreement_is_one_for_the_truth_and_zero_without_overlap_whatever_the_frames():
    """A model against a similarity-moved copy of itself: under the inverse of that move every centre
    lies on the other's surface (the same points, normals and colours: the fraction is 1 up to float
    rounding); under a transform that puts the copy beyond the model, none does (0); a 90 deg turn
    about the centre lays far fewer onto each other."""
    from photoreg.registration.verify import geometric_agreement

    a = shell_object(seed=2, n=3000)
    G = Sim3(torch.tensor(0.3), rotvec_to_matrix(torch.tensor([0.4, 1.1, -0.3], dtype=torch.float64)),
             torch.tensor([5.0, -2.0, 1.0], dtype=torch.float64))
    b = G.apply_to_model(a)
    c = a.means.double().mean(0)
    turn = Sim3(torch.tensor(1.0), rotvec_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)),
                torch.zeros(3, dtype=torch.float64))
    turn = Sim3(torch.tensor(1.0), turn.R, c - turn.R @ c) @ G.inverse()
    far = Sim3(torch.tensor(1.0), torch.eye(3, dtype=torch.float64),
               torch.tensor([1e4, 0.0, 0.0], dtype=torch.float64)) @ G.inverse()
    g_truth, g_turn, g_far = geometric_agreement(a, b, [G.inverse(), turn, far])
    assert g_truth > 0.999
    assert g_far == 0.0
    assert g_turn < 0.5 * g_truth


def test_each_margin_is_measured_against_its_own_best_different_answer():
    """margins(): the render margin against the different answer with the highest render score, the
    combined ratio against the one with the highest combined score, a duplicate of the best counting
    for neither (the bug this guards against: the render margin taken against the combined ranking's
    runner-up let a held-out negative through at confidence 0.53, wild.md)."""
    from photoreg.registration.verify import GEOMETRIC_FLOOR, Verified, margins

    pts = torch.as_tensor(np.random.default_rng(0).normal(size=(200, 3)))
    best_T = Sim3.identity()

    def turn(rotvec):
        return Sim3(torch.tensor(1.0, dtype=torch.float64), rotvec_to_matrix(torch.tensor(rotvec, dtype=torch.float64)),
                    torch.zeros(3, dtype=torch.float64))

    near = turn([0.0, 0.0, 1e-3])  # the same answer as the best (0.06 deg)

    def hv(T, score, geometric, name):
        v = Verified(score, 0.5, 0.5, 0.5)
        v.geometric = geometric
        return Hypothesis(T, name, 0.0), v

    ranked = [hv(best_T, 0.030, 0.09, "best"), hv(near, 0.040, 0.05, "duplicate"),
              hv(turn([0.0, 0.5, 0.0]), 0.020, 0.05, "combined runner-up"),
              hv(turn([0.0, 1.0, 0.0]), 0.025, 0.01, "render runner-up")]
    assert [h.source for h, _ in sorted(ranked, key=lambda x: -x[1].combined)][0] == "best"
    margin, ratio = margins(ranked, pts, extent=1.0)
    assert margin == pytest.approx(0.030 - 0.025)
    assert ratio == pytest.approx((0.030 * (0.09 + GEOMETRIC_FLOOR)) / (0.020 * (0.05 + GEOMETRIC_FLOOR)))
    assert margins(ranked[:2], pts, extent=1.0) == (pytest.approx(0.030), 1e6)  # no different answer


def test_the_chirality_check_measures_b_as_the_ranking_does(demo_pair):
    """chirality_check's 3D agreement of B at the answer is the ranking's (rank_hypotheses: the same
    clouds and config.seed), not another subsample's: at seed 3 the two subsamples differ (oracle: the
    same call at seed 0 gives another value on these >4000-point clouds)."""
    from photoreg.registration.hypotheses import model_clouds
    from photoreg.registration.pipeline import RegistrationConfig, chirality_check
    from photoreg.registration.verify import geometric_agreement
    from photoreg.registration.views import robust_bounds

    d = demo_pair
    a, b, T = d["model_a"], d["model_b"], d["truth"]
    clouds = model_clouds(a, b, seed=3)
    ranked = geometric_agreement(a, b, [T], seed=3, clouds=clouds)[0]
    assert ranked != geometric_agreement(a, b, [T], seed=0, clouds=clouds)[0]
    extent = robust_bounds(a)[1]
    out = chirality_check(a, b, T, d["cams_a"], RegistrationConfig(seed=3), extent, 1e-3 * extent, clouds)
    assert out["geometric_b"] == ranked
