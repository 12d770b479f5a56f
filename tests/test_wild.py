"""Regression on a real trained model (../shared/data/wild, a Brush-trained object without cameras):
two independent-looking parts of it under a random Sim(3) register; the part against its mirror
image does not. The truth comes from the cut (photoreg/eval/pairs.py)."""

from pathlib import Path

import pytest

import photoreg
from photoreg.eval.pairs import errors, make_pair, mirrored, random_sim3, robust_extent
from photoreg.geometry.transform import transform_model
from photoreg.registration.pipeline import RegistrationConfig, register

WILD = Path(__file__).resolve().parents[2] / "shared" / "data" / "wild" / "leica_sofort_top8192" / "leica-sofort-top8192.ply"
pytestmark = pytest.mark.skipif(not WILD.is_file(), reason=f"real model not found at {WILD} (../shared/data)")
CONFIG = RegistrationConfig(refine_widths=(64, 128), progress=False)


@pytest.fixture(scope="module")
def model():
    return photoreg.load_model(WILD)


def test_two_perturbed_parts_of_a_real_model_register_without_cameras(model):
    p = make_pair(model, 0.5, seed=7)
    r = register(p.a, p.b, config=CONFIG)
    e = errors(r.transform, p.truth, p.b.means, robust_extent(p.a.means))
    assert r.success, r.reason
    # the benchmark's success bound (benchmarks/wild.py); its measured errors are 0.2-0.5 deg here
    assert e["rot_deg"] < 2.0 and e["trans_pct"] < 2.0 and e["scale_pct"] < 2.0, e


def test_inlier_rmse_is_the_answers_3d_inlier_distance_in_a_units(model):
    """Without cameras the keypoint stage finds nothing (its RANSAC rmse is NaN, which inlier_rmse
    reported before); inlier_rmse is now the final answer's: positive, at most the 3 A units an inlier
    may be apart (its definition), and in A's units: with A scaled by 4 it is 4 times larger (the
    two answers differ at the refinement's precision, which moves it by far less than the 10 % allowed)."""
    import math

    import torch

    from photoreg.geometry.sim3 import Sim3
    from photoreg.registration.hypotheses import model_clouds

    p = make_pair(model, 0.5, seed=7)
    r = register(p.a, p.b, config=CONFIG)
    assert r.success, r.reason
    assert math.isnan(r.stages["coarse"].get("rmse", math.nan))
    unit = model_clouds(p.a, p.b, seed=0)[0].unit
    assert 0 < r.inlier_rmse <= 3 * unit * (1 + 1e-9)
    four = Sim3(torch.tensor(4.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                torch.zeros(3, dtype=torch.float64))
    r4 = register(transform_model(p.a, four), p.b, config=CONFIG)
    assert r4.success, r4.reason
    assert r4.inlier_rmse / r.inlier_rmse == pytest.approx(4.0, rel=0.1)


def test_a_part_against_its_mirror_image_is_refused(model):
    import numpy as np

    p = make_pair(model, 0.5, seed=8)
    b = transform_model(mirrored(p.a), random_sim3(np.random.default_rng(3), robust_extent(p.a.means)))
    r = register(p.a, b, config=CONFIG)
    assert not r.success and r.confidence < CONFIG.min_confidence


def test_the_mirror_image_fits_better_only_when_b_is_a_mirror_image(model):
    """chirality_check's ratio (mirror image of B against B, both verified at A's viewpoints): below 1
    for a true pair under its true transform, at least 1 for a part against its own mirror image."""
    import numpy as np

    from photoreg.registration.pipeline import _cameras_for, chirality_check

    p = make_pair(model, 0.5, seed=7)
    ext = robust_extent(p.a.means)
    cams, _, _ = _cameras_for(p.a, None, CONFIG, "A")
    true = chirality_check(p.a, p.b, p.truth, cams, CONFIG, ext, 1e-3 * ext)
    assert true["ratio"] < 1.0, true
    G = random_sim3(np.random.default_rng(3), ext)
    b = transform_model(mirrored(p.a), G)
    # B's placement over A's own region (the mirror image's best proper fit is no better than that)
    neg = chirality_check(p.a, b, G.inverse(), cams, CONFIG, ext, 1e-3 * ext)
    assert neg["ratio"] >= 1.0, neg


def _wild_script():
    return _benchmark_script("wild.py")


def test_sector_truths_map_each_sector_back_onto_the_source_model(model):
    """benchmarks/wild.py's three-sector cases: truth k undoes sector k's random Sim(3), so the
    sector lands on the source model to within the perturbation's jitter; sectors cover the model."""
    import numpy as np
    from scipy.spatial import cKDTree

    wild = _wild_script()
    models, truths = wild.sectors_case("leica", 0)
    src = model.means.double().numpy()
    ext = robust_extent(model.means)
    tree = cKDTree(src)
    assert truths[0] is None and len(models) == 3
    for m, T in zip(models[1:], truths[1:]):
        d, _ = tree.query(T.apply(m.means.double()).numpy())
        # jitter sigma 0.004 extent per axis: the 3D offset's median is ~1.54 sigma (a chi with 3 dof)
        assert np.median(d) < 3 * 0.004 * ext, np.median(d) / ext
        d_wrong, _ = tree.query(m.means.double().numpy())
        assert np.median(d_wrong) > 10 * 0.004 * ext  # the moved sector itself is far from it
    # three sectors of width 120 / (1 - share) deg each keep about 1 / (1 - share) of the model between them
    kept = sum(len(m) for m in models) / 0.7  # before the perturbation's 30 % drop
    assert abs(kept / len(model) - 1 / (1 - wild.SECTOR_SHARE)) < 0.05


def test_ablation_cases_switch_off_exactly_the_named_perturbation(model):
    """benchmarks/wild.py's 'ablation' kind: with nothing perturbed the truth maps every Gaussian of B
    onto the very Gaussian of the source model it was cut from; with only the jitter, B keeps every
    Gaussian and its colours exactly, and sits at the jitter's distance."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    wild = _wild_script()
    src = model.means.double().numpy()
    ext = robust_extent(model.means)
    tree = cKDTree(src)
    _, b_none, _, _, t_none = wild.wild_case("leica", 0.3, 2, wild.Perturbation(**wild.ABLATIONS["none"]))
    d, j = tree.query(t_none.apply(b_none.means.double()).numpy())
    # B is stored in float32: the rounding of its moved coordinates, scaled back by the truth (x4 for
    # the float32 arithmetic of the move itself)
    bound = 4 * float(t_none.scale) * 2.0 ** -24 * float(b_none.means.abs().max()) * 3 ** 0.5
    assert d.max() < bound, (d.max(), bound)
    # colour (DC; the higher bands turn with B) and opacity are the source's, untouched
    assert torch.equal(b_none.sh[:, 0], model.sh[j, 0]) and torch.equal(b_none.opacity_logits, model.opacity_logits[j])
    _, b_jit, _, _, t_jit = wild.wild_case("leica", 0.3, 2, wild.Perturbation(**wild.ABLATIONS["jitter_only"]))
    assert len(b_jit) == len(b_none)  # nothing dropped
    assert torch.equal(b_jit.sh, b_none.sh)
    # neither drops a Gaussian, so both draw the same random numbers before the Sim(3): the same one
    assert torch.equal(t_jit.matrix(), t_none.matrix())
    off = (t_jit.apply(b_jit.means.double()) - t_none.apply(b_none.means.double())).norm(dim=1).numpy()
    # sigma = jitter x extent per axis: the 3D offset's median is ~1.54 sigma (a chi with 3 dof)
    sigma = wild.Perturbation().jitter * ext
    assert 1.2 * sigma < np.median(off) < 1.9 * sigma, np.median(off) / ext


def test_low_texture_room_keeps_one_colour_per_surface_and_height():
    import torch

    from photoreg.demo.scene import C0, make_room

    wild = _wild_script()
    scene, meta = make_room(seed=0, n_gaussians=3000)
    flat = wild.low_texture(scene, meta)
    z = scene.means[:, 2].clamp(0, 3)
    for k in meta["labels"].unique():
        m = meta["labels"] == k
        if m.sum() < 10:
            continue
        dc = flat.sh[m, 0]
        # colour = surface colour x (0.85 + 0.05 z): dividing out the shading leaves one colour
        rgb = C0 * dc + 0.5
        base = rgb / (0.85 + 0.05 * z[m, None])
        unclamped = ((rgb > 1e-4) & (rgb < 1 - 1e-4)).all(1)
        assert float(base[unclamped].std(0).max()) < 1e-4
        assert torch.equal(flat.sh[m, 1:], flat.sh[m, 1:][:1].expand_as(flat.sh[m, 1:]))
    floor = meta["labels"] == meta["label_names"].index("floor")
    assert float((C0 * scene.sh[floor, 0]).std(0).max()) > 0.02  # the room it came from is textured


def _benchmark_script(name):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / name
    spec = importlib.util.spec_from_file_location(name.removesuffix(".py") + "_benchmark", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_peer_rows_are_counted_as_photoregs_are():
    """benchmarks/peers.py: a peer's flagged result is no reported success, and its table counts
    successes, wrong and false successes, unfinished runs and medians as counted here by hand."""
    peers = _benchmark_script("peers.py")
    assert peers.peer_success({"converged": True, "info": {}})
    assert not peers.peer_success({"converged": True, "info": {"ambiguous": True}})
    assert not peers.peer_success({"converged": True, "info": {"success": False}})
    assert not peers.peer_success({"converged": False, "info": {}})
    good = {"rot_deg": 0.4, "trans_pct": 0.2, "scale_pct": 0.3}
    bad = {"rot_deg": 5.0, "trans_pct": 0.2, "scale_pct": 0.3}  # outside wild.py's 2 deg: a wrong success
    pos = dict(kind="wild", overlap=0.3, split="holdout")
    rows = [dict(pos, id="w1", reported_success=True, errors=good, seconds=5.0, reason="ok"),
            dict(pos, id="w2", reported_success=True, errors=bad, seconds=7.0, reason="ok"),
            dict(pos, id="w3", reported_success=False, errors=None, seconds=600.0, reason="timeout after 600 s"),
            dict(kind="negative", negative="mirror", split="tune", id="n1", reported_success=True, errors=None,
                 seconds=3.0, reason="ok")]
    ours = {"w1": dict(pos, reported_success=True, errors=dict(good, rot_deg=0.2)),
            "w2": dict(pos, reported_success=True, errors=dict(good, rot_deg=1.0)),
            "w3": dict(pos, reported_success=False, errors=bad),
            "n1": dict(kind="negative", reported_success=False, errors=None)}
    md = peers.markdown(rows, ours, {"spec": "peer==1", "version": "1", "init": "x", "timeout": 600.0, "machine": "m"})
    table = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")]
             for ln in md.splitlines() if ln.startswith("| wild") or ln.startswith("| negative")}
    # kind, overlap, split, n, ours ok, peer ok, ours wrong, peer wrong, ours median rot, peer median rot (its
    # successes, then all its answers), s, unfinished
    assert table["wild"] == ["wild", "0.3", "holdout", "3", "2/3", "1/3", "0", "1", "0.600", "0.400", "2.700",
                             "7.0", "1"]
    assert table["negative"][4:8] == ["-", "-", "0", "1"]
