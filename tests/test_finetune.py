"""Fine-tuning registered models and their transforms on their images (training/finetune.py, `photoreg finetune`)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import photoreg  # noqa: F401  (sets OMP_WAIT_POLICY before torch spins up its threads)
from photoreg import cli
from photoreg.camera import Camera
from photoreg.eval.metrics import psnr, transform_errors
from photoreg.geometry.rotation import rotvec_to_matrix
from photoreg.geometry.sim3 import Sim3
from photoreg.io import load_model, read_cameras, save_model, write_cameras_json
from photoreg.model import GaussianModel
from photoreg.training.finetune import FinetuneConfig, combine_data, finetune
from photoreg.fusion.fuse import fuse
from photoreg.rendering import render
from photoreg.training import TrainingData
from photoreg.training.trainer import evaluate

from _scenes import corner_scene

W, H = 64, 48
f64 = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
# model B's frame: x_B = G(x_A); the registration's answer is G^-1
G = Sim3(f64(2.5), rotvec_to_matrix(f64([0.3, -0.8, 0.5])), f64([1.0, -2.0, 0.7]))
# a registration 1.5 deg, 2 % in scale and a few cm off (applied in A's frame)
ERROR = Sim3(f64(1.02), rotvec_to_matrix(f64([0.0, 0.0, math.radians(1.5)])), f64([0.03, -0.02, 0.0]))
# a registration 4 deg off (about A's origin): beyond a 1 deg trust region
FAR_START = Sim3(f64(1.0), rotvec_to_matrix(f64([0.0, 0.0, math.radians(4.0)])), f64([0.0, 0.0, 0.0])) @ G.inverse()


def _cams(angles, name):
    return [Camera.look_at((2.6 * math.sin(a), -2.6 * math.cos(a) + 0.3, 1.3), (-0.3, 0.4, 0.5), fov_deg=65, width=W,
                           height=H, name=f"{name}{i:02d}") for i, a in enumerate(angles)]


@pytest.fixture(scope="module")
def two_robots():
    """The truth in A's frame. Robot A saw the left views and modelled the left part of the room, robot B
    the right ones (its model and cameras in B's frame); their parts overlap in the middle."""
    truth = corner_scene(seed=3, n_base=500, n_blob=400)
    cams_a, cams_b = _cams(np.linspace(-0.7, 0.1, 6), "a"), _cams(np.linspace(-0.1, 0.7, 6), "b")
    test = _cams([-0.45, 0.0, 0.45], "t")
    x = truth.means[:, 0]
    model_a, model_b = truth.subset(x < 0.4), G.apply_to_model(truth.subset(x > -0.4))
    with torch.no_grad():
        img = lambda cams: [render(truth, c, backend="numba").rgb.float() for c in cams]  # noqa: E731
        data_a = TrainingData(cams_a, img(cams_a))
        data_b = TrainingData([G.apply_to_camera(c) for c in cams_b], img(cams_b))
        return dict(truth=truth, a=model_a, b=model_b, data_a=data_a, data_b=data_b, test=test, test_imgs=img(test))


def _degraded(model: GaussianModel, seed=0) -> GaussianModel:
    """The right Gaussians with wrong colours and opacities."""
    g = torch.Generator().manual_seed(seed)
    sh = model.sh.clone()
    sh[:, 0] += 0.6 * torch.randn(sh[:, 0].shape, generator=g)
    op = model.opacity_logits + 1.5 * torch.randn(model.opacity_logits.shape, generator=g)
    return GaussianModel(model.means.clone(), model.quats.clone(), model.log_scales.clone(), op, sh)


def test_combined_cameras_see_the_first_frame_as_each_robot_saw_its_own(two_robots):
    r = two_robots
    data = combine_data([r["data_a"], r["data_b"]], [None, G.inverse()])
    assert len(data) == 12 and data.images[6] is r["data_b"].images[0]
    with torch.no_grad():
        for cam, img in zip(data.cameras, data.images):  # the truth (A's frame) reproduces every image
            assert psnr(render(r["truth"], cam, backend="numba").rgb, img) > 40
        wrong = combine_data([r["data_b"]], [G])  # the other direction puts B's cameras elsewhere
        assert psnr(render(r["truth"], wrong.cameras[0], backend="numba").rgb, r["data_b"].images[0]) < 20
    with pytest.raises(ValueError):
        combine_data([r["data_a"], r["data_b"]], [None])


def test_finetune_corrects_the_transform_against_the_truth(two_robots):
    r = two_robots
    start = ERROR @ G.inverse()
    e0 = transform_errors(start, G.inverse(), r["b"].means, 4.0)
    res = finetune([r["a"], r["b"]], [None, start], [r["data_a"], r["data_b"]], config=FinetuneConfig(iterations=150))
    e1 = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)
    assert e1["rotation_deg"] < 0.1 * e0["rotation_deg"] and e1["scale_rel"] < 0.1 * e0["scale_rel"], (e0, e1)
    assert e1["translation_frac"] < 0.3 * e0["translation_frac"], (e0, e1)
    assert torch.equal(res.transforms[0].matrix(), Sim3.identity().matrix())
    assert len(res.model) == sum(res.kept) and res.kept[0] <= len(r["a"]) and res.kept[1] <= len(r["b"])
    # the fused model is better on held-out views than the fusion with the starting transform
    before = fuse([r["a"], r["b"]], [Sim3.identity(), start], mode="visibility",
                  cameras=[r["data_a"].cameras, r["data_b"].cameras])
    assert evaluate(res.model, r["test"], r["test_imgs"])["psnr"] > evaluate(before, r["test"], r["test_imgs"])["psnr"] + 1
    change = res.to_dict()["transform_change"][1]
    assert abs(change["rotation_deg"] - e0["rotation_deg"]) < 0.5  # it reports how far the transform moved


def test_fixed_transforms_keep_them_and_still_fit_the_gaussians(two_robots):
    r = two_robots
    a, b = _degraded(r["a"]), _degraded(r["b"], seed=1)
    start = fuse([a, b], [Sim3.identity(), G.inverse()], mode="visibility",
                 cameras=[r["data_a"].cameras, r["data_b"].cameras])
    res = finetune([a, b], [None, G.inverse()], [r["data_a"], r["data_b"]],
                   config=FinetuneConfig(iterations=80, refine_transforms=False))
    assert torch.equal(res.transforms[1].matrix(), G.inverse().matrix())
    before, after = (evaluate(m, r["test"], r["test_imgs"])["psnr"] for m in (start, res.model))
    assert after > before + 4, (before, after)
    assert len(res.model) == len(start) and res.model.sh_degree == start.sh_degree
    # with B's cameras left in B's frame, the Gaussians are fitted to views that do not match them
    wrong = finetune([a, b], [None, G.inverse()], [r["data_a"], TrainingData(
        [G.inverse().apply_to_camera(c) for c in r["data_b"].cameras], r["data_b"].images)],
        config=FinetuneConfig(iterations=80, refine_transforms=False))
    assert evaluate(wrong.model, r["test"], r["test_imgs"])["psnr"] < after - 2


def test_finetune_starts_with_every_sh_band_of_the_model_active(two_robots):
    """Images rendered from the model itself: the first step's loss is ~0 only if all SH bands are used."""
    r = two_robots
    g = torch.Generator().manual_seed(1)
    a = r["a"]
    model = GaussianModel(a.means, a.quats, a.log_scales, a.opacity_logits,
                          torch.cat([a.sh[:, :1], 0.8 * torch.randn(len(a), 15, 3, generator=g)], 1))
    cams = r["data_a"].cameras
    with torch.no_grad():
        own = [render(model, c, backend="numba").rgb.float() for c in cams]
        dc_only = render(model.with_sh_degree(0), cams[0], backend="numba").rgb
    assert psnr(dc_only, own[0]) < 30  # the higher bands matter in these images
    losses = []
    finetune([model], [None], [TrainingData(cams, own)], config=FinetuneConfig(iterations=2),
             callback=lambda s, l: losses.append(l))
    assert losses[0] < 2e-3, losses


def test_finetune_is_deterministic(two_robots):
    r = two_robots
    cfg = FinetuneConfig(iterations=8, seed=5)
    r1, r2 = (finetune([r["a"], r["b"]], [None, ERROR @ G.inverse()], [r["data_a"], r["data_b"]], config=cfg)
              for _ in range(2))
    assert torch.equal(r1.transforms[1].matrix(), r2.transforms[1].matrix())
    for k, v in r1.model.tensors().items():
        assert torch.equal(v, r2.model.tensors()[k]), k


def _write_data(folder, data: TrainingData):
    from PIL import Image

    (folder / "images").mkdir(parents=True)
    for cam, img in zip(data.cameras, data.images):
        Image.fromarray((img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(
            folder / "images" / f"{cam.name}.png")
    write_cameras_json(data.cameras, folder / "cameras.json")


def test_cli_finetune_after_register(tmp_path, two_robots, capsys):
    r = two_robots
    _write_data(tmp_path / "robot_a", r["data_a"])
    _write_data(tmp_path / "robot_b", r["data_b"])
    save_model(r["a"], tmp_path / "a.ply")
    save_model(r["b"], tmp_path / "b.ply")
    start = ERROR @ G.inverse()
    reg = {"models": [{"file": "a.ply", **Sim3.identity().to_dict()}, {"file": "b.ply", **start.to_dict()}]}
    (tmp_path / "registration.json").write_text(json.dumps(reg))
    out = tmp_path / "tuned"
    args = ["finetune", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--data", str(tmp_path / "robot_a"),
            "--data", str(tmp_path / "robot_b"), "--registration", str(tmp_path / "registration.json"), "-o", str(out),
            "--iterations", "150", "--width", "0", "--quiet", "--json"]
    assert cli.main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["finetune"]["images"] == 12 and doc["finetune"]["psnr_images_after"] > doc["finetune"]["psnr_images_before"]
    T = Sim3.from_matrix(torch.tensor(json.loads((out / "registration.json").read_text())["models"][1]["matrix"]))
    e0, e1 = (transform_errors(X, G.inverse(), r["b"].means, 4.0)["rotation_deg"] for X in (start, T))
    assert e1 < 0.3 * e0
    fused = load_model(out / "fused.ply")
    assert len(fused) == doc["fusion"]["fused_gaussians"]
    cams = read_cameras(out / "cameras.json")  # every camera, in A's frame, placed by the fine-tuned transform
    assert len(cams) == 12 and torch.allclose(cams[6].center, T.apply(r["data_b"].cameras[0].center[None])[0], atol=1e-5)
    # bad input: exit 2 with a message, outputs untouched
    mtime = (out / "fused.ply").stat().st_mtime_ns
    assert cli.main(args) == 2 and "output exists" in capsys.readouterr().err
    assert cli.main(args[:5] + args[7:] + ["--overwrite"]) == 2  # one --data for two models
    assert "2 models but 1 --data" in capsys.readouterr().err
    swapped = args[:1] + [args[2], args[1]] + args[3:]
    assert cli.main(swapped + ["--overwrite"]) == 2 and "lists a.ply where b.ply was given" in capsys.readouterr().err
    (tmp_path / "failed.json").write_text(json.dumps({"models": [reg["models"][0], {"file": "b.ply", "matrix": None}]}))
    failed = [str(tmp_path / "failed.json") if a == str(tmp_path / "registration.json") else a for a in args]
    assert cli.main(failed + ["--overwrite"]) == 2
    assert "model 1 (b.ply) has no transform" in capsys.readouterr().err
    into_input = args[:args.index("-o") + 1] + [str(tmp_path)] + args[args.index("-o") + 2:]
    assert cli.main(into_input + ["--overwrite"]) == 2 and "overwrite an input" in capsys.readouterr().err
    assert (out / "fused.ply").stat().st_mtime_ns == mtime


def test_finetune_corrects_every_transform_of_three_models(two_robots):
    """A third robot in its own frame, between the other two: both moving transforms are corrected."""
    r = two_robots
    x = r["truth"].means[:, 0]
    G3 = Sim3(f64(0.4), rotvec_to_matrix(f64([-1.0, 0.2, 0.3])), f64([-0.5, 0.3, 2.0]))
    cams_c = _cams(np.linspace(-0.4, 0.4, 5), "c")
    with torch.no_grad():
        data_c = TrainingData([G3.apply_to_camera(c) for c in cams_c],
                              [render(r["truth"], c, backend="numba").rgb.float() for c in cams_c])
    model_c = G3.apply_to_model(r["truth"].subset(x.abs() < 0.8))
    err_c = Sim3(f64(0.985), rotvec_to_matrix(f64([math.radians(1.2), 0.0, 0.0])), f64([0.0, 0.02, -0.02]))
    starts = [None, ERROR @ G.inverse(), err_c @ G3.inverse()]
    res = finetune([r["a"], r["b"], model_c], starts, [r["data_a"], r["data_b"], data_c],
                   config=FinetuneConfig(iterations=200))
    for k, truth in ((1, G.inverse()), (2, G3.inverse())):
        e0 = transform_errors(starts[k], truth, r["truth"].means, 4.0)
        e1 = transform_errors(res.transforms[k], truth, r["truth"].means, 4.0)
        assert e1["rotation_deg"] < 0.05 * e0["rotation_deg"] and e1["scale_rel"] < 0.05 * e0["scale_rel"], (k, e0, e1)


# ------------------------------------------------------------------------------------------------
# phase 1 (transforms only, trust region, held-out choice): the oracle is the known transform G
# ------------------------------------------------------------------------------------------------
def _phase1(r, start, models=None, **kw):
    cfg = FinetuneConfig(iterations=0, **kw)
    return finetune(models or [r["a"], r["b"]], [None, start], [r["data_a"], r["data_b"]], config=cfg)


def test_started_from_the_truth_it_stays_there(two_robots):
    r = two_robots
    res = _phase1(r, G.inverse())
    e = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)
    assert e["rotation_deg"] < 0.05 and e["scale_rel"] < 1e-3 and e["translation_frac"] < 1e-3, e
    ph = res.config["phase1"]
    assert ph["held_out_images"] == 2 and ph["checkpoints"][0][0] == 0  # min(2, 6 // 4) of each dataset


def test_started_from_a_registration_it_ends_closer_and_within_the_trust_region(two_robots):
    r = two_robots
    start = ERROR @ G.inverse()
    res = _phase1(r, start)
    e0 = transform_errors(start, G.inverse(), r["b"].means, 4.0)
    e1 = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)
    assert e1["rotation_deg"] < 0.2 * e0["rotation_deg"] and e1["scale_rel"] < 0.3 * e0["scale_rel"], (e0, e1)
    # a start beyond the trust region: the transform moves at most trust_rotation_deg, and towards the truth
    far = FAR_START
    res = _phase1(r, far, trust_rotation_deg=1.0, trust_rounds=1)
    moved = transform_errors(res.transforms[1], far, r["b"].means, 4.0)["rotation_deg"]
    e_far = transform_errors(far, G.inverse(), r["b"].means, 4.0)["rotation_deg"]
    e_end = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)["rotation_deg"]
    assert moved <= 1.0 + 1e-6 and e_end <= e_far + 1e-9, (moved, e_far, e_end)


def test_a_start_beyond_the_trust_region_is_reached_in_rounds(two_robots):
    """4 deg off with a 1 deg region: each round ends on the region's edge, is accepted by the held-out
    images and re-centres the region, so the rounds walk to the truth, each at most 1 deg."""
    r = two_robots
    far = FAR_START
    res = _phase1(r, far, trust_rotation_deg=1.0, trust_rounds=8)
    rounds = res.config["phase1"]["rounds"]
    e_end = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)["rotation_deg"]
    assert e_end < 0.5, (e_end, rounds)
    assert 4 <= len(rounds) <= 8 and all(ro["at_boundary"] for ro in rounds[:3]), rounds


def test_it_never_reports_a_transform_the_held_out_images_reject(two_robots):
    """Wrong Gaussians in B (colours and opacities): the photometric optimum of the transform is no
    longer where the truth is; from the truth the fine-tune keeps it, from a registration it ends no
    further from the truth than it started."""
    r = two_robots
    models = [r["a"], _degraded(r["b"], seed=2)]
    res = _phase1(r, G.inverse(), models=models)
    e = transform_errors(res.transforms[1], G.inverse(), r["b"].means, 4.0)
    assert e["rotation_deg"] < 0.05 and e["scale_rel"] < 1e-3, e
    start = ERROR @ G.inverse()
    res = _phase1(r, start, models=models)
    e0, e1 = (transform_errors(T, G.inverse(), r["b"].means, 4.0) for T in (start, res.transforms[1]))
    assert e1["rotation_deg"] <= e0["rotation_deg"] and e1["scale_rel"] <= e0["scale_rel"] + 1e-9, (e0, e1)
