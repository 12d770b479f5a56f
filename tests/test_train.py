"""The compact 3DGS trainer (photoreg/training): optimisation, densification, pruning, undistortion, CLI."""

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
from photoreg.io import load_model, read_cameras
from photoreg.model import GaussianModel
from photoreg.rendering import render
from photoreg.training import DensifyConfig, DensifyStrategy, TrainConfig, TrainingData, train_model
from photoreg.training.data import Distortion, _undistort
from photoreg.training.trainer import Adam, dssim_loss, evaluate, ssim_loss

from _scenes import corner_scene

W, H = 64, 48


def _cameras(n=8, width=W, height=H):
    cams = []
    for i in range(n):
        a = -0.6 + 1.2 * i / max(1, n - 1)
        eye = (2.6 * math.sin(a), -2.6 * math.cos(a) + 0.3, 1.3)
        cams.append(Camera.look_at(eye, (-0.3, 0.4, 0.5), fov_deg=65, width=width, height=height, name=f"v{i:02d}"))
    return cams


@pytest.fixture(scope="module")
def scene():
    from photoreg.training.trainer import render_train

    model = corner_scene(seed=3, n_base=500, n_blob=400)
    cams = _cameras()
    # The targets come from the training renderer itself, with autograd on as in training, so the
    # true model reproduces them bit for bit on any CPU. render() without autograd takes the numba
    # projection, which matches the torch one only to float32 rounding (~1e-6) on some CPUs (AMD
    # EPYC, torch 2.13): L1's gradient at a 1e-6 mismatch is full-size, and densification would fire.
    params = {k: v.detach().clone().requires_grad_(True) for k, v in model.tensors().items()}
    imgs = [render_train(params, c, 0, torch.zeros(3))[0].detach().clone() for c in cams]
    return model, cams, imgs


def test_training_from_random_init_fits_the_views(scene):
    _, cams, imgs = scene
    data = TrainingData(cams, imgs)
    cfg = TrainConfig(iterations=120, max_gaussians=1500, init_points=500, sh_degree=1, seed=0)
    init = photoreg.training.initial_model(data, cfg)[0]
    before = evaluate(init, cams, imgs)["psnr"]
    res = train_model(data, cfg)
    losses = [l for _, l in res.losses]
    assert np.mean(losses[-2:]) < 0.7 * losses[0]
    after = evaluate(res.model, cams, imgs)
    assert after["psnr"] > before + 4.0
    assert after["psnr"] > 19.0
    assert len(res.model) <= 3000
    assert torch.isfinite(res.model.means).all() and torch.isfinite(res.model.sh).all()
    assert res.densify_log, "densification never ran"
    # quaternions stay unit length
    assert torch.allclose(res.model.quats.norm(dim=1), torch.ones(len(res.model)), atol=1e-4)


def test_densification_adds_gaussians_where_the_image_is_not_yet_explained(scene):
    """The true scene with the texture blobs of its left part (x < -0.3) removed: one pass of the
    training loss's gradients over all views (the renderer's real screen-space gradients), then a
    refinement step. New Gaussians must come where the images are not explained (the left part), none
    where the model is exact; and a short training run from there lowers the loss on the views."""
    from photoreg.training.trainer import render_train

    model, cams, imgs = scene
    m = model.means
    blob = torch.arange(len(model)) >= 500
    init = model.subset(~(blob & (m[:, 0] < -0.3)))
    params = {k: v.detach().clone().requires_grad_(True) for k, v in init.tensors().items()}
    s = DensifyStrategy(DensifyConfig(refine_start=0, refine_stop=10, refine_every=1, reset_every=0,
                                      max_gaussians=10_000), extent=3.0)
    bg = torch.zeros(3)
    for cam, img in zip(cams, imgs):
        rgb, p = render_train(params, cam, 0, bg)
        (0.8 * (rgb - img).abs().mean() + 0.2 * dssim_loss(rgb, img)).backward()
        s.accumulate(len(init), p.index, p.means2d.grad, p.radii, cam.width, cam.height)
    opt = Adam(params, {k: 0.0 for k in params})
    grads = s.grad_acc / s.count.clamp_min(1)
    chosen = grads >= s.cfg.grad_threshold
    entry = s.step(1, params, opt)
    assert entry["cloned"] + entry["split"] == int(chosen.sum()) > 50
    assert len(params["means"]) == len(init) + entry["cloned"] + entry["split"] - entry["pruned"]
    # the Gaussians chosen lie in (or within a Gaussian's size of) the part whose blobs were removed
    x = init.means[:, 0]
    assert float((x[chosen] < 0.05).float().mean()) > 0.97
    assert float((x < 0.05).float().mean()) < 0.7
    # where the model is exact there is no gradient: none chosen right of the removed part
    assert int((chosen & (x > 0.3)).sum()) == 0


def test_strategy_clone_split_prune_and_adam_state():
    n = 4
    params = {
        "means": torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]]),
        "quats": torch.tensor([[1.0, 0, 0, 0]] * n),
        "log_scales": torch.log(torch.tensor([[0.001] * 3, [0.5, 0.1, 0.1], [0.001] * 3, [0.001] * 3])),
        "opacity_logits": torch.tensor([2.0, 2.0, 2.0, math.log(0.001 / 0.999)]),
        "sh": torch.arange(n * 3, dtype=torch.float32).reshape(n, 1, 3),
    }
    params = {k: v.clone().requires_grad_(True) for k, v in params.items()}
    opt = Adam(params, {k: 0.01 for k in params})
    for k in params:
        opt.m[k] += 1.0  # recognisable state
    s = DensifyStrategy(DensifyConfig(refine_start=0, refine_stop=100, refine_every=1, reset_every=0,
                                      grad_threshold=0.001, percent_dense=0.01), extent=10.0)
    # screen-space gradients in pixels: high for Gaussians 0 (small) and 1 (large), low for 2 and 3
    g = torch.tensor([[0.01, 0.0], [0.0, 0.01], [1e-6, 0.0], [0.01, 0.0]])
    s.accumulate(n, torch.arange(n), g, torch.full((n,), 3.0), width=100, height=100)
    torch.manual_seed(0)
    entry = s.step(1, params, opt)
    assert entry["cloned"] == 1  # Gaussian 0 (small); 3 has a high gradient too but is transparent: pruned
    assert entry["split"] == 1 and entry["pruned"] == 1  # 1 is replaced by two samples
    means = params["means"].detach()
    assert len(means) == 4 - 1 - 1 + 1 + 2  # kept 0, 2; the clone of 0; two samples of 1
    assert torch.equal(means[0], torch.tensor([0.0, 0, 0])) and torch.equal(means[1], torch.tensor([2.0, 0, 0]))
    assert torch.equal(means[2], torch.tensor([0.0, 0, 0]))  # the clone of Gaussian 0
    samples = means[3:]
    assert ((samples - torch.tensor([1.0, 0, 0])).abs() < torch.tensor([2.5, 0.5, 0.5])).all()
    assert torch.allclose(params["log_scales"].detach()[3:], (torch.log(torch.tensor([0.5, 0.1, 0.1])) - math.log(1.6)).expand(2, 3))
    # Adam state: kept rows keep theirs, new rows start at zero
    assert torch.all(opt.m["means"][:2] == 1.0) and torch.all(opt.m["means"][2:] == 0.0)
    assert all(p.requires_grad and p.shape[0] == 5 for p in params.values())


def test_opacity_reset_and_pruning_of_transparent_gaussians():
    params = {"means": torch.zeros(3, 3), "quats": torch.tensor([[1.0, 0, 0, 0]] * 3),
              "log_scales": torch.full((3, 3), -3.0), "opacity_logits": torch.tensor([3.0, -2.0, -8.0]),
              "sh": torch.zeros(3, 1, 3)}
    params = {k: v.clone().requires_grad_(True) for k, v in params.items()}
    opt = Adam(params, {k: 0.01 for k in params})
    s = DensifyStrategy(DensifyConfig(refine_start=0, refine_stop=10, refine_every=5, reset_every=4,
                                      reset_opacity=0.01), extent=1.0)
    s.step(4, params, opt)  # reset: every opacity at most 0.01
    assert float(torch.sigmoid(params["opacity_logits"].detach()).max()) <= 0.0100001
    assert len(params["means"]) == 3
    e = s.step(5, params, opt)  # refine: sigmoid(-8) = 3e-4 < 0.005 is pruned, the others (0.01) stay
    assert e["pruned"] == 1 and len(params["means"]) == 2


def _ssim_textbook_f64(x, y):
    """Wang et al.'s SSIM map in float64, zero-padded 11x11 Gaussian window (an independent oracle:
    a direct 2D convolution, not the trainer's separable matrix blur)."""
    import torch.nn.functional as F

    g = torch.exp(-((torch.arange(11, dtype=torch.float64) - 5) ** 2) / (2 * 1.5**2))
    g = g / g.sum()
    k = (g[:, None] * g[None, :]).expand(3, 1, 11, 11)
    blur = lambda z: F.conv2d(z, k, padding=5, groups=3)  # noqa: E731
    x, y = x.permute(2, 0, 1)[None].double(), y.permute(2, 0, 1)[None].double()
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))


def test_dssim_loss_is_one_minus_textbook_ssim_and_exactly_flat_where_images_agree():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(40, 50, 3, generator=g, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(40, 50, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    # the same function: in float64 the two forms agree to rounding (values are O(1); 1e-12 is ~1e4 ulp)
    assert abs(float(dssim_loss(a, b)) - float(1 - _ssim_textbook_f64(a, b).mean())) < 1e-12
    # a finite-difference check of its gradient (float64, central differences, step 1e-6: error ~1e-9)
    x = b.clone().requires_grad_(True)
    dssim_loss(x, a).backward()
    for idx in [(3, 4, 0), (20, 25, 1), (39, 49, 2)]:
        e = torch.zeros_like(b)
        e[idx] = 1e-6
        fd = (float(dssim_loss(b + e, a)) - float(dssim_loss(b - e, a))) / 2e-6
        assert abs(fd - float(x.grad[idx])) < 1e-7 + 1e-5 * abs(fd)
    # identical float32 images: loss and gradient exactly zero (not a rounding floor of ~1e-8)
    a32 = a.float().requires_grad_(True)
    loss = dssim_loss(a32, a.float())
    loss.backward()
    assert float(loss.detach()) == 0.0 and float(a32.grad.abs().max()) == 0.0


def test_no_screen_space_gradient_where_the_model_is_exact(scene):
    """The premise of densification: where the model reproduces the image the training loss has no
    gradient on the screen-space means. Bound: 1e-6 of the densification threshold (2e-4)."""
    from photoreg.training.trainer import render_train

    model, cams, imgs = scene
    params = {k: v.detach().clone().requires_grad_(True) for k, v in model.tensors().items()}
    worst = 0.0
    for cam, img in zip(cams, imgs):
        rgb, p = render_train(params, cam, 0, torch.zeros(3))
        assert float((rgb.detach() - img).abs().max()) == 0.0  # the renderer reproduces its target
        p.means2d.retain_grad()
        (0.8 * (rgb - img).abs().mean() + 0.2 * dssim_loss(rgb, img)).backward()
        worst = max(worst, float(p.means2d.grad.norm(dim=-1).max()))
    assert worst < 1e-6 * DensifyConfig().grad_threshold


def test_ssim_loss_matches_the_metric():
    from photoreg.eval.metrics import ssim

    g = torch.Generator().manual_seed(0)
    a = torch.rand(40, 50, 3, generator=g)
    b = (a + 0.1 * torch.rand(40, 50, 3, generator=g)).clamp(0, 1)
    assert abs(float(ssim_loss(a, a)) - 1.0) < 1e-6
    # zero padding (the trainer's) vs valid region (the metric's): close, not equal
    assert abs(float(ssim_loss(a, b)) - ssim(a, b)) < 0.02


def test_undistortion_puts_points_where_the_pinhole_camera_projects_them():
    import cv2

    cam = Camera.look_at((0.0, -3.0, 0.5), (0.0, 0.0, 0.5), fov_deg=70, width=320, height=240)
    dist = Distortion(cam.fx, cam.fy, cam.cx, cam.cy, 320, 240, (0.15, -0.05, 0.002, -0.001))
    gx, gz = np.meshgrid(np.linspace(-1.5, 1.5, 4), np.linspace(-0.4, 1.4, 3))  # well-separated dots
    pts = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], 1)
    # the distorted photo: dots where OpenCV's distortion model puts them (OpenCV pixel centres at 0)
    K = np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1]])
    rvec, _ = cv2.Rodrigues(cam.R.numpy())
    uv_d, _ = cv2.projectPoints(pts, rvec, cam.t.numpy(), K, np.array(dist.coeffs))
    img = np.zeros((240, 320, 3), np.uint8)
    for (u, v) in uv_d[:, 0]:
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 3 * 16, (255, 255, 255), -1, shift=4)
    und = _undistort(img, dist, cam)
    uv, _ = cam.project(torch.from_numpy(pts))
    for (u, v) in uv.numpy():
        j, i = int(u), int(v)
        patch = und[max(0, i - 8):i + 9, max(0, j - 8):j + 9, 0].astype(float)
        ys, xs = np.mgrid[max(0, i - 8):i + 9, max(0, j - 8):j + 9]
        cu, cv_ = (patch * (xs + 0.5)).sum() / patch.sum(), (patch * (ys + 0.5)).sum() / patch.sum()
        assert abs(cu - u) < 0.35 and abs(cv_ - v) < 0.35
    # without undistortion the dots are off by pixels (the test would see it)
    assert np.abs(uv_d[:, 0] + 0.5 - uv.numpy()).max() > 3


def test_cli_train_on_a_transforms_json_folder(tmp_path, scene):
    from PIL import Image

    model, _, _ = scene
    cams = _cameras(6, 96, 72)
    (tmp_path / "data" / "images").mkdir(parents=True)
    frames = []
    for c in cams:
        with torch.no_grad():
            rgb = render(model, c, backend="numba").rgb
        Image.fromarray((rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(
            tmp_path / "data" / "images" / f"{c.name}.png")
        M = np.eye(4)
        M[:3, :3] = c.R_c2w.numpy() @ np.diag([1.0, -1.0, -1.0])  # OpenCV -> OpenGL axes
        M[:3, 3] = c.center.numpy()
        frames.append({"file_path": f"images/{c.name}.png", "transform_matrix": M.tolist()})
    tj = {"fl_x": cams[0].fx, "fl_y": cams[0].fy, "cx": cams[0].cx, "cy": cams[0].cy, "w": 96, "h": 72,
          "frames": frames}
    (tmp_path / "data" / "transforms.json").write_text(json.dumps(tj))
    out = tmp_path / "out" / "model.ply"
    out.parent.mkdir()
    rc = cli.main(["train", str(tmp_path / "data"), "-o", str(out), "--iterations", "30", "--width", "48",
                   "--max-gaussians", "2000", "--quiet", "--json"])
    assert rc == 0
    m = load_model(out)
    assert 0 < len(m) <= 2000
    rc_cams = read_cameras(out.parent / "cameras.json")
    assert len(rc_cams) == 6 and rc_cams[0].width == 48 and rc_cams[0].height == 36
    assert torch.allclose(rc_cams[2].center, cams[2].center, atol=1e-6)
    assert abs(rc_cams[0].fx - cams[0].fx / 2) < 1e-6
    # refuses to overwrite; bad input is exit 2
    assert cli.main(["train", str(tmp_path / "data"), "-o", str(out), "--iterations", "1", "--quiet"]) == 2
    assert cli.main(["train", str(tmp_path / "nope"), "-o", str(tmp_path / "x.ply"), "--quiet"]) == 2


def test_training_from_a_given_model_keeps_its_sh_bands_active(scene):
    """Images rendered from a degree-3 model: training it from itself starts at ~0 loss only if every
    SH band it has is used from the first step (a fresh model starts at degree 0)."""
    model, cams, _ = scene
    g = torch.Generator().manual_seed(2)
    m3 = GaussianModel(model.means, model.quats, model.log_scales, model.opacity_logits,
                       torch.cat([model.sh[:, :1], 0.8 * torch.randn(len(model), 15, 3, generator=g)], 1))
    with torch.no_grad():
        own = [render(m3, c, backend="numba").rgb.float() for c in cams]
    losses = []
    res = train_model(TrainingData(cams, own), TrainConfig(iterations=2, sh_degree=3, seed=0), init=m3,
                      callback=lambda s, l, p: losses.append(l))
    assert losses[0] < 2e-3, losses
    assert res.model.sh_degree == 3


def test_cli_train_on_an_llff_folder(tmp_path, scene):
    """images/ + poses_bounds.npy (LLFF: columns [down, right, backwards], centre, (H, W, focal); row i is
    the i-th image in sorted name order), the images at half the poses' resolution as LLFF's images_2."""
    from PIL import Image

    model, _, _ = scene
    cams = _cameras(5, 96, 72)
    (tmp_path / "llff" / "images").mkdir(parents=True)
    rows = []
    for k, c in enumerate(cams):
        with torch.no_grad():
            rgb = render(model, c.resized(48), backend="numba").rgb
        Image.fromarray((rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(
            tmp_path / "llff" / "images" / f"img_{k:02d}.png")
        R = c.R_c2w.double().numpy()
        M = np.stack([R[:, 1], R[:, 0], -R[:, 2], c.center.double().numpy(), [72, 96, c.fx]], axis=1)
        rows.append(np.concatenate([M.reshape(-1), [0.5, 20.0]]))
    np.save(tmp_path / "llff" / "poses_bounds.npy", np.stack(rows))
    out = tmp_path / "out" / "model.ply"
    out.parent.mkdir()
    rc = cli.main(["train", str(tmp_path / "llff"), "-o", str(out), "--iterations", "20", "--width", "48",
                   "--max-gaussians", "1000", "--quiet", "--json"])
    assert rc == 0
    got = read_cameras(out.parent / "cameras.json")
    assert [c.name for c in got] == [f"img_{k:02d}.png" for k in range(5)]
    for a, b in zip(got, cams):
        assert torch.allclose(a.center.double(), b.center.double(), atol=1e-6)
        assert torch.allclose(a.R.double(), b.R.double(), atol=1e-6)
        assert abs(a.fx - b.fx / 2) < 1e-6 and a.width == 48
