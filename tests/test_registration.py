"""End-to-end registration against known transforms (the demo's ground truth), through the Python API
and the CLI; negative pairs must fail."""

import json
import os

import numpy as np
import pytest
import torch

from photoreg.cli import main
from photoreg.demo.run import make_demo_pair, make_negative_pair, run_demo
from photoreg.eval.metrics import transform_errors
from photoreg.geometry.sim3 import Sim3
from photoreg.io import load_model, save_model, write_cameras_json
from photoreg.fusion.fuse import fuse


@pytest.fixture(scope="module")
def demo_run():
    return run_demo(overlap=0.5, seed=0, evaluate_psnr=False)


def test_demo_registration_meets_accuracy(demo_run):
    r, e = demo_run["result"], demo_run["errors"]
    assert r.success and r.confidence >= 0.5
    f, c = e["final"], e["coarse"]
    assert f["rotation_deg"] < 0.2
    assert f["translation_frac"] < 0.005
    assert f["scale_rel"] < 0.005
    # refinement improves on the coarse estimate over the whole model
    assert f["rms_point_frac"] < c["rms_point_frac"]
    # result object: Open3D-style fields agree with the transform
    M = r.transformation
    assert M.shape == (4, 4)
    np.testing.assert_allclose(M[:3, :3], float(r.transform.scale) * r.transform.R.numpy(), atol=1e-12)
    assert 0 < r.fitness <= 1 and r.inlier_rmse > 0
    assert set(r.timings) >= {"views", "retrieval", "coarse", "scale", "refine", "total"}


def test_fused_model_is_both_models_in_a_frame(demo_run):
    d, r = demo_run["data"], demo_run["result"]
    fused = r.fuse(d["model_a"], d["model_b"])
    assert len(fused) == len(d["model_a"]) + len(d["model_b"])
    torch.testing.assert_close(fused.means[: len(d["model_a"])], d["model_a"].means)
    placed = fused.means[len(d["model_a"]):].double()
    truth = d["truth"].apply(d["model_b"].means.double())
    extent = float(d["meta"]["extent"])
    assert float((placed - truth).norm(dim=1).median()) < 0.005 * extent


def test_resolve_fusion_keeps_one_model_per_voxel(demo_run):
    from photoreg.geometry.transform import transform_model
    from photoreg.fusion.fuse import _resolve_overlap

    d, r = demo_run["data"], demo_run["result"]
    voxel = 0.2
    resolved = fuse([d["model_a"], d["model_b"]], [Sim3.identity(), r.transform], mode="resolve", voxel=voxel)
    assert len(d["model_a"]) // 2 < len(resolved) < len(d["model_a"]) + len(d["model_b"])
    parts = _resolve_overlap([d["model_a"], transform_model(d["model_b"], r.transform)], voxel)
    assert sum(len(p) for p in parts) == len(resolved)
    owners = {}
    for i, p in enumerate(parts):
        for key in map(tuple, np.floor(p.means.double().numpy() / voxel).astype(np.int64)):
            owners.setdefault(key, set()).add(i)
    assert all(len(v) == 1 for v in owners.values())  # no voxel keeps Gaussians of both models
    assert sum(len(v) for v in owners.values()) > 0 and len({i for v in owners.values() for i in v}) == 2


@pytest.mark.parametrize("kind", ["unrelated", "disjoint"])
def test_negative_pairs_fail(kind):
    from photoreg.registration.pipeline import register

    d = make_negative_pair(kind, seed=4)
    r = register(d["model_a"], d["model_b"], d["cams_a"], d["cams_b"])
    assert not r.success
    assert r.confidence < 0.5


def _write_pair(tmp_path, d):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(d["model_a"], a)
    save_model(d["model_b"], b)
    return a, b


def test_cli_register_without_cameras(tmp_path, capsys):
    d = make_demo_pair(overlap=0.6, seed=1)
    a, b = _write_pair(tmp_path, d)
    out = tmp_path / "out"
    code = main(["register", str(a), str(b), "-o", str(out), "--quiet", "--report"])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "registration.json").read_text())
    assert doc["models"][0]["file"] == "a.ply" and doc["models"][1]["file"] == "b.ply"
    page = (out / "report.html").read_text()
    assert page.count("<img") >= 6 and "data:image/png;base64," in page
    np.testing.assert_allclose(doc["models"][0]["matrix"], np.eye(4))
    T = Sim3.from_matrix(doc["models"][1]["matrix"])
    err = transform_errors(T, d["truth"], d["model_b"].means, float(d["meta"]["extent"]))
    assert err["rotation_deg"] < 1.0 and err["scale_rel"] < 0.02 and err["translation_frac"] < 0.01
    assert (out / "fused.ply").exists()
    assert len(load_model(out / "fused.ply")) == len(d["model_a"]) + len(d["model_b"])
    # a second run refuses to overwrite
    assert main(["register", str(a), str(b), "-o", str(out), "--quiet"]) == 2


def test_cli_register_unrelated_exits_3(tmp_path, capsys):
    d = make_negative_pair("unrelated", seed=5)
    a, b = _write_pair(tmp_path, d)
    ca, cb = tmp_path / "ca.json", tmp_path / "cb.json"
    write_cameras_json(d["cams_a"], ca)
    write_cameras_json(d["cams_b"], cb)
    out = tmp_path / "out"
    code = main(["register", str(a), str(b), "--cameras-a", str(ca), "--cameras-b", str(cb), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3
    assert "registration failed" in err and len(err.strip().splitlines()) == 1
    assert not (out / "fused.ply").exists()
    doc = json.loads((out / "registration.json").read_text())
    assert doc["success"] is False and doc["models"][1]["matrix"] is None


def test_cli_demo_writes_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    # accuracy with refinement is checked above; this checks the command and its files (coarse only)
    code = main(["demo", "-o", str(out), "--seed", "2", "--overlap", "0.5", "--quiet", "--gaussians", "30000",
                 "--no-refine"])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "registration.json").read_text())
    errors = doc["demo"]["errors"]
    assert errors["final"]["rotation_deg"] < 1.0 and errors["final"]["scale_rel"] < 0.02
    assert "refine" not in doc["stages"]
    assert errors["psnr_concat"] > errors["psnr_concat_with_true_transform"] - 0.5
    # the fusion drops surfaces a misregistration displaces: the coarse transform costs more
    assert errors["psnr_fused"] > errors["psnr_fused_with_true_transform"] - 1.0
    # both models' cameras are known, so the fusion drops what the other model's views contradict:
    # better held-out images than stacking both models (the true transform in both)
    assert errors["psnr_fused_with_true_transform"] > errors["psnr_concat_with_true_transform"] + 0.05
    assert doc["fusion"]["mode"] == "select"  # a pair with both models' cameras (fuse.fusion_mode)
    assert doc["fusion"]["fused_gaussians"] == len(load_model(out / "fused.ply"))
    for name in ("fused.ply", "model_a.ply", "model_b.ply", "cameras_a.json", "cameras_b.json", "report.html"):
        assert (out / name).exists()
    assert not [p for p in os.listdir(out) if p.endswith(".part")]


def test_register_drops_unusable_gaussians_and_estimates_large_models_on_a_subset():
    from photoreg.registration.pipeline import RegistrationConfig, _for_estimation

    d = make_demo_pair(0.5, 0, 4000, width=64)
    m = d["model_b"].clone()
    n = len(m)
    m.means[0, 1] = float("nan")
    m.quats[1] = 0.0
    out, info = _for_estimation(m, "model B", RegistrationConfig())
    assert len(out) == n - 2 and info["non_finite"] == 1 and info["zero_quat"] == 1 and info["estimated_on"] == n - 2
    k = n // 3
    sub, info = _for_estimation(d["model_b"], "model B", RegistrationConfig(max_gaussians=k))
    assert len(sub) == info["estimated_on"] == k
    # the kept ones are the most visible: every kept Gaussian's opacity x area >= every dropped one's
    ls = d["model_b"].log_scales.double()
    vis = (torch.nn.functional.logsigmoid(d["model_b"].opacity_logits.double()) + ls.sum(1) - ls.min(1).values)
    kept = torch.zeros(n, dtype=torch.bool)
    idx = torch.cdist(sub.means.double(), d["model_b"].means.double()).argmin(1)
    kept[idx] = True
    assert int(kept.sum()) == k and float(vis[kept].min()) >= float(vis[~kept].max())


def test_with_cameras_a_depth_ratio_scale_that_disagrees_competes_with_the_answer(monkeypatch):
    """Both models' cameras given and the keypoint answer 6 % off in scale: the depth ratio at the
    overlap's views (measured apart from the keypoints) joins the verifier's ranking as a hypothesis,
    rescaled about the overlap's centre, so the registration is not reported at the wrong scale: on
    this sharp model the depth-ratio answer verifies better and is kept, within 2 % of the truth
    (oracle: the demo's true transform; the depth ratio is measured at the wrong answer's views).
    Refinement off, so that the answer is the ranking's."""
    import dataclasses

    from photoreg.registration import coarse as coarse_mod
    from photoreg.registration.pipeline import RegistrationConfig, register
    from photoreg.registration.scale import scale_about

    d = make_demo_pair(0.5, 0, 8000, width=96)
    real = coarse_mod.estimate_coarse

    def off_in_scale(*a, **kw):  # as a fit to correspondences errs: about their centroid, which it keeps in place
        c = real(*a, **kw)
        centre = torch.as_tensor(c.dst_a[c.inliers], dtype=torch.float64).mean(0)
        return dataclasses.replace(c, transform=scale_about(centre, 1.06) @ c.transform)

    monkeypatch.setattr(coarse_mod, "estimate_coarse", off_in_scale)
    cfg = RegistrationConfig(generators=("keypoints",), refine=False)
    r = register(d["model_a"], d["model_b"], d["cams_a"], d["cams_b"], config=cfg)
    assert r.stages["scale"]["competed"] and r.stages["scale"]["rank"] == 0
    e = transform_errors(r.transform, d["truth"], d["model_b"].means, float(d["meta"]["extent"]))
    assert e["scale_rel"] < 0.02
    assert abs(r.stages["scale"]["relative_difference"]) > 0.03  # the keypoint answer was the one off
    # without cameras the views are guessed: the depth ratio does not compete
    r = register(d["model_a"], d["model_b"], config=cfg)
    assert "competed" not in r.stages["scale"]


def test_a_refusal_between_two_scales_of_one_answer_says_so():
    """When the margin that refuses a registration is between the answer and its depth-ratio rescaling,
    the reason names both scales; when the runner-up is another hypothesis, it adds nothing."""
    from types import SimpleNamespace

    from photoreg.registration.hypotheses import Hypothesis
    from photoreg.registration.pipeline import scale_tie_note

    def hyp(source, s):
        return Hypothesis(Sim3(torch.tensor(s, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                               torch.zeros(3, dtype=torch.float64)), source, 1.0)

    kp, dr, other = hyp("keypoints", 1.697), hyp("depth_ratio", 1.800), hyp("features3d", 1.5)
    v = [SimpleNamespace(score=x) for x in (0.097, 0.084, 0.04)]
    note = scale_tie_note([(dr, v[0]), (kp, v[1]), (other, v[2])], (kp, dr))
    assert "1.8 (the depth ratio)" in note and "1.697 (keypoints)" in note and "0.097 against 0.084" in note
    assert scale_tie_note([(dr, v[0]), (other, v[1]), (kp, v[2])], (kp, dr)) == ""
    assert scale_tie_note([(kp, v[0]), (other, v[1])], None) == ""
