"""Fine-tuning a fused model on every input model's images (photoreg/training/finetune.py, `photoreg finetune`)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import photoreg  # noqa: F401  (sets OMP_WAIT_POLICY before torch spins up its threads)
from photoreg import cli
from photoreg.camera import Camera
from photoreg.eval.metrics import psnr
from photoreg.geometry.rotation import rotvec_to_matrix
from photoreg.geometry.sim3 import Sim3
from photoreg.io import load_model, read_cameras, save_model, write_cameras_json
from photoreg.model import GaussianModel
from photoreg.rendering import render
from photoreg.training import TrainingData
from photoreg.training.finetune import combine_data, finetune
from photoreg.training.trainer import evaluate

from _scenes import corner_scene

W, H = 64, 48
# model B's frame: x_B = G(x_A)
G = Sim3(torch.tensor(2.5, dtype=torch.float64), rotvec_to_matrix(torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64)),
         torch.tensor([1.0, -2.0, 0.7], dtype=torch.float64))


def _cams(angles, name):
    return [Camera.look_at((2.6 * math.sin(a), -2.6 * math.cos(a) + 0.3, 1.3), (-0.3, 0.4, 0.5), fov_deg=65, width=W,
                           height=H, name=f"{name}{i:02d}") for i, a in enumerate(angles)]


@pytest.fixture(scope="module")
def two_robots():
    """The truth in A's frame; robot A saw the left views, robot B the right ones (its cameras in B's frame)."""
    truth = corner_scene(seed=3, n_base=500, n_blob=400)
    cams_a, cams_b, test = _cams(np.linspace(-0.7, 0.1, 6), "a"), _cams(np.linspace(-0.1, 0.7, 6), "b"), \
        _cams([-0.45, 0.0, 0.45], "t")
    with torch.no_grad():
        img = lambda cams: [render(truth, c, backend="numba").rgb.float() for c in cams]  # noqa: E731
        data_a = TrainingData(cams_a, img(cams_a))
        data_b = TrainingData([G.apply_to_camera(c) for c in cams_b], img(cams_b))
        return truth, data_a, data_b, test, img(test)


def _degraded(truth: GaussianModel, seed=0) -> GaussianModel:
    """What a fusion of two partial models looks like: the right Gaussians, wrong colours and opacities."""
    g = torch.Generator().manual_seed(seed)
    sh = truth.sh.clone()
    sh[:, 0] += 0.6 * torch.randn(sh[:, 0].shape, generator=g)
    op = truth.opacity_logits + 1.5 * torch.randn(truth.opacity_logits.shape, generator=g)
    return GaussianModel(truth.means.clone(), truth.quats.clone(), truth.log_scales.clone(), op, sh)


def test_combined_cameras_see_the_first_frame_as_each_robot_saw_its_own(two_robots):
    truth, data_a, data_b, _, _ = two_robots
    data = combine_data([data_a, data_b], [None, G.inverse()])
    assert len(data) == 12 and data.images[6] is data_b.images[0]
    with torch.no_grad():
        for cam, img in zip(data.cameras, data.images):  # the truth (A's frame) reproduces every image
            assert psnr(render(truth, cam, backend="numba").rgb, img) > 40
        # the other direction puts B's cameras somewhere else
        wrong = combine_data([data_b], [G])
        assert psnr(render(truth, wrong.cameras[0], backend="numba").rgb, data_b.images[0]) < 20
    with pytest.raises(ValueError):
        combine_data([data_a, data_b], [None])


def test_finetune_recovers_held_out_views_and_keeps_the_model_shape(two_robots):
    truth, data_a, data_b, test, test_imgs = two_robots
    start = _degraded(truth)
    before = evaluate(start, test, test_imgs)["psnr"]
    res = finetune(start, [data_a, data_b], [Sim3.identity(), G.inverse()], iterations=80, seed=0)
    after = evaluate(res.model, test, test_imgs)["psnr"]
    assert after > before + 4, (before, after)
    assert len(res.model) == len(start) and res.model.sh_degree == start.sh_degree and not res.densify_log
    # only B's images, with B's cameras left in B's frame: the model (in A's frame) is fitted to the wrong views
    wrong = finetune(start, [data_a, data_b], [None, None], iterations=80, seed=0)
    assert evaluate(wrong.model, test, test_imgs)["psnr"] < after - 2


def test_finetune_starts_with_every_sh_band_of_the_model_active(two_robots):
    """Images rendered from the model itself: the first step's loss is ~0 only if all SH bands are used."""
    truth, data_a, _, _, _ = two_robots
    g = torch.Generator().manual_seed(1)
    sh = torch.cat([truth.sh[:, :1], 0.8 * torch.randn(len(truth), 15, 3, generator=g)], 1)
    model = GaussianModel(truth.means, truth.quats, truth.log_scales, truth.opacity_logits, sh)
    with torch.no_grad():
        own = [render(model, c, backend="numba").rgb.float() for c in data_a.cameras]
        dc_only = render(model.with_sh_degree(0), data_a.cameras[0], backend="numba").rgb
    assert psnr(dc_only, own[0]) < 30  # the higher bands matter in these images
    losses = []
    finetune(model, [TrainingData(data_a.cameras, own)], iterations=2, callback=lambda s, l, p: losses.append(l))
    assert losses[0] < 2e-3, losses


def test_finetune_is_deterministic(two_robots):
    truth, data_a, data_b, _, _ = two_robots
    start = _degraded(truth, seed=2)
    r1 = finetune(start, [data_a, data_b], [None, G.inverse()], iterations=10, seed=5)
    r2 = finetune(start, [data_a, data_b], [None, G.inverse()], iterations=10, seed=5)
    for k, v in r1.model.tensors().items():
        assert torch.equal(v, r2.model.tensors()[k]), k


def _write_data(folder, data: TrainingData):
    from PIL import Image

    (folder / "images").mkdir(parents=True)
    for cam, img in zip(data.cameras, data.images):
        Image.fromarray((img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(
            folder / "images" / f"{cam.name}.png")
    write_cameras_json(data.cameras, folder / "cameras.json")


def test_cli_finetune_with_a_registration_json(tmp_path, two_robots, capsys):
    truth, data_a, data_b, test, test_imgs = two_robots
    _write_data(tmp_path / "robot_a", data_a)
    _write_data(tmp_path / "robot_b", data_b)
    save_model(_degraded(truth), tmp_path / "fused.ply")
    reg = {"models": [{"file": "a.ply", **Sim3.identity().to_dict()}, {"file": "b.ply", **G.inverse().to_dict()}]}
    (tmp_path / "registration.json").write_text(json.dumps(reg))
    (tmp_path / "out").mkdir()
    out = tmp_path / "out" / "tuned.ply"
    args = ["finetune", str(tmp_path / "fused.ply"), "--data", str(tmp_path / "robot_a"), "--data",
            str(tmp_path / "robot_b"), "--registration", str(tmp_path / "registration.json"), "-o", str(out),
            "--iterations", "60", "--width", "0", "--quiet", "--json"]
    assert cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["images"] == 12 and report["train_psnr_after"] > report["train_psnr_before"] + 3
    before = evaluate(load_model(tmp_path / "fused.ply"), test, test_imgs)["psnr"]
    assert evaluate(load_model(out), test, test_imgs)["psnr"] > before + 3
    cams = read_cameras(out.parent / "cameras.json")  # every camera, in A's frame
    expected = G.inverse().apply(data_b.cameras[0].center[None].double())[0]
    assert len(cams) == 12 and torch.allclose(cams[6].center.double(), expected, atol=1e-5)
    # bad input: exit 2 with a message, outputs untouched
    mtime = out.stat().st_mtime_ns
    assert cli.main(args) == 2  # output exists
    assert "output exists" in capsys.readouterr().err
    one = args[:4] + args[6:]  # robot_a only
    assert cli.main(one + ["--overwrite"]) == 2
    assert "2 models but 1 --data" in capsys.readouterr().err
    (tmp_path / "failed.json").write_text(json.dumps({"models": [reg["models"][0], {"file": "b.ply", "matrix": None}]}))
    failed = [str(tmp_path / "failed.json") if a == str(tmp_path / "registration.json") else a for a in args]
    assert cli.main(failed + ["--overwrite"]) == 2
    assert "model 1 (b.ply) has no transform" in capsys.readouterr().err
    assert cli.main(["finetune", str(tmp_path / "fused.ply"), "--data", str(tmp_path / "nope"), "-o",
                     str(tmp_path / "out" / "x.ply"), "--quiet"]) == 2
    assert out.stat().st_mtime_ns == mtime
