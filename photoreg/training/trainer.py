"""A compact 3DGS trainer on photoreg's differentiable renderer (CPU-feasible at reduced resolution).

The usual recipe (Kerbl et al. 2023), with iteration-dependent schedules scaled to the run length:
Adam on means (learning rate proportional to the scene extent, decayed exponentially x0.01),
quaternions, log-scales, opacity logits and SH (DC and rest, the rest at lr/20), loss
(1 - lambda) L1 + lambda (1 - SSIM) with lambda = 0.2, SH degree raised by one every
``sh_every`` steps up to ``sh_degree``, densification / pruning / opacity reset by
:class:`photoreg.training.strategy.DensifyStrategy`. Initialisation from SfM points when given,
otherwise random points in the cameras' view volume coloured by the pixel they were drawn from.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..model import GaussianModel, num_sh_coeffs
from ..rendering.numba_backend import composite
from ..rendering.projection import project
from .data import TrainingData, camera_extent, look_at_centre
from .strategy import DensifyConfig, DensifyStrategy

__all__ = ["TrainConfig", "TrainResult", "train_model", "Adam", "ssim_loss", "dssim_loss", "initial_model"]

SH_C0 = 0.28209479177387814


@dataclass
class TrainConfig:
    iterations: int = 2000
    sh_degree: int = 3
    sh_every: int | None = None  # default: iterations // 6 (INRIA: 1000 of 30000... raised sooner here)
    max_gaussians: int = 30_000
    init_points: int = 10_000  # random initialisation (no SfM points); SfM points are subsampled to this x 2
    lambda_dssim: float = 0.2
    lr_means: float = 1.6e-4  # x extent; decays to lr_means_final
    lr_means_final: float = 1.6e-6
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3
    densify: DensifyConfig | None = None  # default: schedule scaled to `iterations`
    background: tuple = (0.0, 0.0, 0.0)
    seed: int = 0
    progress: bool = False
    log_every: int = 50

    def densify_config(self) -> DensifyConfig:
        if self.densify is not None:
            return self.densify
        it = self.iterations
        every = max(10, min(100, it // 20))
        return DensifyConfig(refine_start=max(every, it // 20), refine_stop=int(it * 0.6), refine_every=every,
                             reset_every=max(every * 5, it // 3) if it >= 600 else 0,
                             max_gaussians=self.max_gaussians)


@dataclass
class TrainResult:
    model: GaussianModel
    cameras: list
    losses: list  # (step, loss) every log_every steps
    densify_log: list
    seconds: float
    cpu_seconds: float
    config: dict = field(default_factory=dict)
    train_psnr: float = math.nan


class Adam:
    """Adam over a dict of plain tensors whose rows can be selected and appended (for densification)."""

    def __init__(self, params: dict, lrs: dict, betas=(0.9, 0.999), eps=1e-15):
        self.lrs = dict(lrs)
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.t = 0

    @torch.no_grad()
    def step(self, params: dict):
        self.t += 1
        bc1 = 1 - self.b1**self.t
        bc2 = 1 - self.b2**self.t
        for k, p in params.items():
            if p.grad is None or self.lrs.get(k, 0.0) == 0.0:
                continue
            g = p.grad
            self.m[k].mul_(self.b1).add_(g, alpha=1 - self.b1)
            self.v[k].mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            denom = (self.v[k] / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(self.m[k], denom, value=-self.lrs[k] / bc1)
            p.grad = None

    def zero_state(self, key: str):
        self.m[key].zero_()
        self.v[key].zero_()

    @torch.no_grad()
    def select(self, params: dict, keep: torch.Tensor):
        for k in list(params):
            params[k] = params[k].detach()[keep].clone().requires_grad_(True)
            self.m[k] = self.m[k][keep]
            self.v[k] = self.v[k][keep]

    @torch.no_grad()
    def append(self, params: dict, rows: dict):
        for k in list(params):
            r = rows[k].to(params[k].dtype)
            params[k] = torch.cat([params[k].detach(), r]).requires_grad_(True)
            self.m[k] = torch.cat([self.m[k], torch.zeros_like(r)])
            self.v[k] = torch.cat([self.v[k], torch.zeros_like(r)])


_BLUR_CACHE: dict = {}


def _blur_matrix(n: int, dtype, size=11, sigma=1.5) -> torch.Tensor:
    """(n, n) banded matrix of the 1D Gaussian window with zero padding."""
    key = (n, dtype)
    if key not in _BLUR_CACHE:
        i = torch.arange(n, dtype=torch.float64)
        d = i[:, None] - i[None, :]
        g = torch.exp(-(d**2) / (2 * sigma**2)) * (d.abs() <= size // 2)
        norm = torch.exp(-((torch.arange(size, dtype=torch.float64) - size // 2) ** 2) / (2 * sigma**2)).sum()
        _BLUR_CACHE[key] = (g / norm).to(dtype)
    return _BLUR_CACHE[key]


def _blur(z: torch.Tensor) -> torch.Tensor:
    """Separable 11-tap Gaussian blur with zero padding of (B, H, W) maps, as two matrix products
    (on CPU much faster, forward and backward, than an 11x11 grouped convolution)."""
    gh = _blur_matrix(z.shape[1], z.dtype)
    gw = _blur_matrix(z.shape[2], z.dtype)
    return torch.matmul(gh, torch.matmul(z, gw))


def dssim_loss(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Differentiable mean of 1 - SSIM of (H, W, 3) images (11x11 Gaussian window, zero padding as INRIA).

    Written in the difference d = img - ref: with A = mx^2 + my^2 + c1, B = sxx + syy + c2,
        SSIM = (1 - md^2 / A) (1 - vd / B),   md = blur(d), vd = blur(d^2) - md^2 (the variance of d),
    so 1 - SSIM = md^2/A + vd/B - md^2 vd / (A B) is exactly 0, with an exactly zero gradient, where the
    images agree. The textbook form cancels float32 rounding of ~1e-7 instead, whose gradient (1e-4 on
    screen-space means on some CPUs) is above the densification threshold (tests/test_train.py)."""
    x = img.permute(2, 0, 1)
    y = ref.permute(2, 0, 1)
    d = x - y
    b = _blur(torch.cat([x, y, x * x, y * y, d, d * d]))
    mx, my, bxx, byy, md, bdd = b.split(3)
    c1, c2 = 0.01**2, 0.03**2
    a = md**2 / (mx**2 + my**2 + c1)
    v = (bdd - md**2) / (bxx - mx**2 + byy - my**2 + c2)
    return (a + v - a * v).mean()


def ssim_loss(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Differentiable mean SSIM (1 - dssim_loss; train on dssim_loss, which has no rounding floor)."""
    return 1 - dssim_loss(img, ref)


def _knn_scale(points: np.ndarray) -> np.ndarray:
    """sqrt of the mean squared distance to the 3 nearest neighbours (INRIA's initial scale)."""
    from scipy.spatial import cKDTree

    if len(points) < 4:
        return np.full(len(points), 0.01)
    d, _ = cKDTree(points).query(points, k=4)
    s = np.sqrt(np.mean(d[:, 1:] ** 2, axis=1))
    med = np.median(s[s > 0]) if np.any(s > 0) else 0.01
    return np.clip(s, med * 0.05, med * 10)


def _random_points(data: TrainingData, n: int, rng: np.random.Generator):
    """Points in the cameras' view volume: a random pixel of a random training image, at a random
    depth between 0.2 and 1.5 x that camera's distance to the point the cameras look at; coloured by
    that pixel."""
    centre = look_at_centre(data.cameras)
    pts, cols = [], []
    cam_idx = rng.integers(0, len(data), n)
    for i in np.unique(cam_idx):
        m = int((cam_idx == i).sum())
        cam = data.cameras[i]
        img = data.images[i].numpy()
        dist = float(np.linalg.norm(cam.center.numpy() - centre))
        if not math.isfinite(dist) or dist <= 0:
            dist = 1.0
        u = rng.uniform(0, cam.width, m)
        v = rng.uniform(0, cam.height, m)
        z = rng.uniform(0.2, 1.5, m) * dist
        uv = torch.from_numpy(np.stack([u, v], 1))
        pts.append(cam.unproject(uv, torch.from_numpy(z)).numpy())
        cols.append(img[np.clip(v.astype(int), 0, cam.height - 1), np.clip(u.astype(int), 0, cam.width - 1)])
    return np.concatenate(pts), np.concatenate(cols)


def initial_model(data: TrainingData, config: TrainConfig) -> tuple[GaussianModel, str]:
    rng = np.random.default_rng(config.seed)
    if data.points is not None and len(data.points) > 0:
        pts = np.asarray(data.points, np.float64)
        cols = np.asarray(data.colors, np.float64) / 255.0
        cap = max(1, min(config.max_gaussians // 2, 2 * config.init_points))
        if len(pts) > cap:
            sel = rng.choice(len(pts), cap, replace=False)
            pts, cols = pts[sel], cols[sel]
        how = f"SfM points ({len(pts)})"
    else:
        pts, cols = _random_points(data, min(config.init_points, config.max_gaussians // 2), rng)
        how = f"random in the view volume ({len(pts)})"
    n = len(pts)
    k = num_sh_coeffs(config.sh_degree)
    sh = np.zeros((n, k, 3), np.float32)
    sh[:, 0] = (cols - 0.5) / SH_C0
    scales = _knn_scale(pts)
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    model = GaussianModel(
        means=f32(pts), quats=f32(quats), log_scales=f32(np.log(np.repeat(scales[:, None], 3, 1))),
        opacity_logits=torch.full((n,), math.log(0.1 / 0.9)), sh=f32(sh))
    return model, how


def render_train(params: dict, camera, sh_active: int, background: torch.Tensor):
    """Forward pass used in training: returns rgb and the projection (for the densification stats)."""
    k = num_sh_coeffs(sh_active)
    p = project(params["means"], params["quats"], params["log_scales"], params["opacity_logits"],
                params["sh"][:, :k], camera)
    if p.means2d.requires_grad:
        p.means2d.retain_grad()
    rgb, _, _ = composite(p.means2d, p.conics, p.colors, p.opacities, p.depths, p.radii,
                          camera.width, camera.height, background)
    return rgb, p


def train_model(data: TrainingData, config: TrainConfig | None = None, *, init: GaussianModel | None = None,
                callback=None) -> TrainResult:
    """Train a 3DGS model on `data` (cameras + images at the training resolution)."""
    from ..progress import progress_bar

    cfg = config or TrainConfig()
    if len(data) == 0:
        raise ValueError("no training images")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    t0, c0 = time.perf_counter(), time.process_time()
    extent = camera_extent(data.cameras)
    if init is None:
        init, how = initial_model(data, cfg)
        sh_start = 0
    else:  # a given model keeps the SH bands it has learned active from the first step
        sh_start = min(init.sh_degree, cfg.sh_degree)
        init, how = init.with_sh_degree(cfg.sh_degree), "given model"
    params = {k: v.detach().to(torch.float32).clone().requires_grad_(True) for k, v in init.tensors().items()}
    lrs = {"means": cfg.lr_means * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
           "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh}
    opt = Adam(params, lrs)
    dcfg = cfg.densify_config()
    strategy = DensifyStrategy(dcfg, extent)
    sh_every = cfg.sh_every or max(1, cfg.iterations // 6)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    # the SH rest coefficients learn at lr/20 (INRIA): scale their gradient instead of a second group
    sh_rest_scale = 1.0 / 20.0
    decay = math.log(cfg.lr_means_final / cfg.lr_means)
    losses = []
    order = []
    bar = progress_bar(cfg.iterations, "training", cfg.progress)
    running = None
    for step in range(1, cfg.iterations + 1):
        if not order:
            order = list(rng.permutation(len(data)))
        i = order.pop()
        cam, gt = data.cameras[i], data.images[i]
        sh_active = min(cfg.sh_degree, sh_start + (step - 1) // sh_every)
        opt.lrs["means"] = cfg.lr_means * extent * math.exp(decay * min(1.0, (step - 1) / max(1, cfg.iterations - 1)))
        rgb, p = render_train(params, cam, sh_active, bg)
        l1 = (rgb - gt).abs().mean()
        loss = (1 - cfg.lambda_dssim) * l1 + cfg.lambda_dssim * dssim_loss(rgb, gt)
        loss.backward()
        with torch.no_grad():
            if params["sh"].grad is not None:
                params["sh"].grad[:, 1:] *= sh_rest_scale
            if p.means2d.grad is not None and step <= dcfg.refine_stop:
                strategy.accumulate(params["means"].shape[0], p.index, p.means2d.grad, p.radii,
                                    cam.width, cam.height)
        opt.step(params)
        with torch.no_grad():
            params["quats"].data /= params["quats"].data.norm(dim=1, keepdim=True).clamp_min(1e-12)
        strategy.step(step, params, opt)
        lv = float(loss.detach())
        running = lv if running is None else 0.9 * running + 0.1 * lv
        if step % cfg.log_every == 0 or step == 1 or step == cfg.iterations:
            losses.append((step, lv))
        bar.update(1)
        if step % 10 == 0:
            bar.set_postfix(loss=f"{running:.4f}", n=params["means"].shape[0])
        if callback is not None:
            callback(step, lv, params)
    bar.close()
    sh_final = min(cfg.sh_degree, sh_start + (cfg.iterations - 1) // sh_every)
    model = GaussianModel(**{k: v.detach() for k, v in params.items()}).with_sh_degree(sh_final)
    result = TrainResult(model=model, cameras=list(data.cameras), losses=losses, densify_log=strategy.log,
                         seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0,
                         config={**asdict(cfg), "densify": asdict(dcfg), "init": how, "extent": extent})
    return result


@torch.no_grad()
def evaluate(model: GaussianModel, cameras, images, background=(0.0, 0.0, 0.0)) -> dict:
    """Mean PSNR / SSIM of `model` rendered at `cameras` against `images`."""
    from ..eval.metrics import psnr, ssim
    from ..rendering import render

    ps, ss = [], []
    for cam, img in zip(cameras, images):
        out = render(model, cam, backend="numba", background=background).rgb
        ps.append(psnr(out, img))
        ss.append(ssim(out, img))
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "n": len(ps)}
