"""Render-consistent fusion: for each region keep the Gaussians of the model that explains it.

Every model is placed in the first model's frame. A set of reference views is chosen per model
(its own cameras when given, else viewpoints chosen as for registration,
photoreg.registration.views.choose_viewpoints), and model i's own render from each of its views
is the target there: a model trained on images reproduces them at its training cameras, so there
its render stands in for the image. Each Gaussian of the stacked model gets a keep weight
sigmoid(w) that multiplies its opacity; the weights are fitted by Adam on the L1 distance
between the stacked render and the targets over all views (geometry and colours fixed, so each view's
projection is computed once), and a Gaussian is kept when its weight ends above 1/2. Gaussians of
one model that spoil another model's views (floaters in its free space, background painted over
its surface, a second copy of a surface in a slightly different colour) lose weight; Gaussians that
no view sees keep theirs (as concatenation keeps them).

Without cameras the targets are less trustworthy (an auto viewpoint also looks at the parts of a
model its images never showed), so each target pixel is taken from the model whose render is
sharper there (local gradient energy; a region a model saw is detailed, one it guessed is blurred
or empty), and only where that model clearly covers the pixel; elsewhere the pixel is left out.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..model import GaussianModel

SELECT_VIEWS = 64  # reference views per model
# reference views are rendered at most this wide, with this many passes over them, with cameras / without:
# with cameras, on fusion.md's tuning rows (demo, snowmiku), 96 px and 2 passes kept the mean held-out PSNR
# of 128 px and 4 within 0.11 dB and the worst view within 0.08 dB at a third of the time (64 px lost up
# to 0.19 dB in a view); without cameras (sparser targets) they lost 0.2-0.6 dB on the demo rows
SELECT_WIDTH = (96, 128)
SELECT_EPOCHS = (2, 4)
SELECT_LR = 0.5  # Adam step on the keep logits
SELECT_INIT = -2.0  # initial keep logit (weight 0.12): a Gaussian earns its place


class Adam:
    """torch.optim.Adam's update (defaults: betas 0.9 / 0.999, eps 1e-8, no weight decay), the same
    operations in the same order, for one tensor: constructing torch.optim.Adam first imports
    torch._dynamo and sympy, 2 s of a registration's run (tests/test_fusion.py compares the two)."""

    def __init__(self, param: torch.Tensor, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.param, self.lr, self.betas, self.eps, self.t = param, lr, betas, eps, 0
        self.m, self.v = torch.zeros_like(param), torch.zeros_like(param)

    @torch.no_grad()
    def step(self) -> None:
        g, (b1, b2) = self.param.grad, self.betas
        self.t += 1
        self.m.lerp_(g, 1 - b1)
        self.v.mul_(b2).addcmul_(g, g, value=1 - b2)
        denom = (self.v.sqrt() / math.sqrt(1 - b2 ** self.t)).add_(self.eps)
        self.param.addcdiv_(self.m, denom, value=-self.lr / (1 - b1 ** self.t))


def _reference_cameras(models, cameras, n, width, backend):
    from ..registration.views import choose_viewpoints

    out = []
    for i, m in enumerate(models):
        cams = cameras[i] if cameras is not None and cameras[i] else None
        if cams is None:
            h = max(1, round(width * 3 / 4))
            cams, _ = choose_viewpoints(m, n=n, width=width, height=h, backend=backend)
        else:
            step = max(1, math.ceil(len(cams) / n))
            cams = [c.resized(min(width, c.width)) for c in cams[::step]]
        out.append(cams)
    return out


def _sharpness(rgb: torch.Tensor) -> torch.Tensor:
    """Local gradient energy of an (H, W, 3) image, box-blurred over 5x5 pixels."""
    g = rgb.mean(-1)
    gx = torch.zeros_like(g)
    gy = torch.zeros_like(g)
    gx[:, 1:-1] = (g[:, 2:] - g[:, :-2]) / 2
    gy[1:-1] = (g[2:] - g[:-2]) / 2
    e = (gx ** 2 + gy ** 2)[None, None]
    return torch.nn.functional.avg_pool2d(e, 5, stride=1, padding=2, count_include_pad=False)[0, 0]


def _views(models, ref_cams, with_cameras, backend, near):
    """[(camera, target rgb (H, W, 3), pixel weight (H, W))] over every model's reference views."""
    from ..rendering import render

    views = []
    cross = np.zeros((len(models), len(models)))  # [i, j]: L1 of model j's render against model i's, at i's views
    for i, cams in enumerate(ref_cams):
        for cam in cams:
            with torch.no_grad():
                outs = [render(m, cam, backend=backend, near=near) for m in models]
            own = outs[i].alpha > 0.5
            for j, o in enumerate(outs):
                cross[i, j] += float((o.rgb - outs[i].rgb).abs().mean(-1)[own].mean()) / len(cams) if own.any() else 0.0
            if with_cameras:
                views.append((cam, outs[i].rgb.float(), torch.ones(cam.height, cam.width), i))
                continue
            sharp = torch.stack([_sharpness(o.rgb.float()) * (o.alpha > 0.9) for o in outs])  # (M, H, W)
            best = sharp.argmax(0)
            rgb = torch.stack([o.rgb.float() for o in outs])
            target = torch.gather(rgb, 0, best[None, ..., None].expand(1, *best.shape, 3))[0]
            top = sharp.max(0).values
            second = sharp.topk(2, dim=0).values[1] if len(outs) > 1 else torch.zeros_like(top)
            alpha_best = torch.gather(torch.stack([o.alpha.float() for o in outs]), 0, best[None])[0]
            weight = ((alpha_best > 0.9) & (top > 2.0 * second + 1e-6)).float()
            views.append((cam, target, weight, i))
    return views, cross


def _on_own_surface(model, cams, backend, near) -> torch.Tensor:
    """Gaussians of `model` that lie on its rendered surface (depth test of visibility.py's
    rule) in at least one of `cams`."""
    from ..rendering import render
    from .visibility import VISIBILITY_MARGIN, surface_votes

    surf = []
    with torch.no_grad():
        for cam in cams:
            r = render(model, cam, backend=backend, near=near)
            surf.append((cam, r.depth.double(), r.alpha.double()))
    mu = model.means.detach().double()
    size = torch.exp(model.log_scales.detach().double()).max(dim=1).values
    _, on_surface, _, _ = surface_votes(mu, size, surf, VISIBILITY_MARGIN)
    return on_surface >= 1


def select_keep(models: list[GaussianModel], cameras: list | None = None, *, n_views: int = SELECT_VIEWS,
                width: int | None = None, epochs: int | None = None, lr: float = SELECT_LR,
                init: float = SELECT_INIT, backend: str = "auto", seed: int = 0, protect: int | str | None = "auto",
                info: dict | None = None) -> list[torch.Tensor]:
    """Which Gaussians of each model (all already in one frame; cameras[i] model i's cameras in that
    frame, or None) to keep. See the module docstring. width, epochs: None for SELECT_WIDTH's and
    SELECT_EPOCHS' value with or without cameras."""
    from ..rendering.numba_backend import composite
    from ..rendering.projection import project

    with_cameras = cameras is not None and all(c for c in cameras)
    width = SELECT_WIDTH[0 if with_cameras else 1] if width is None else width
    epochs = SELECT_EPOCHS[0 if with_cameras else 1] if epochs is None else epochs
    stacked = GaussianModel.concatenate([m.detach() for m in models])
    sizes = [len(m) for m in models]
    extent = float((stacked.means.max(0).values - stacked.means.min(0).values).norm()) if len(stacked) else 1.0
    near = 1e-3 * extent if not with_cameras else 0.01
    ref_cams = _reference_cameras(models, cameras if with_cameras else None, n_views, width, backend)
    views, cross = _views(models, ref_cams, with_cameras, backend, near)
    if protect == "auto":  # the model that best predicts the other models' views is kept whole
        off = cross + np.diag(np.full(len(models), np.nan))
        protect = int(np.nanargmin(np.nanmean(off, axis=0)))
    base = torch.sigmoid(stacked.opacity_logits.detach().float())
    proj = []
    with torch.no_grad():
        for cam, target, weight, owner in views:
            p = project(stacked.means.float(), stacked.quats.float(), stacked.log_scales.float(),
                        stacked.opacity_logits.float(), stacked.sh.float(), cam, near=near)
            proj.append((p, cam, target, weight, owner))
    model_of = torch.cat([torch.full((n,), i) for i, n in enumerate(sizes)])
    w = torch.full((len(stacked),), float(init))
    fixed = torch.zeros(len(stacked), dtype=torch.bool)
    if protect is not None:
        # the protected model keeps every Gaussian that lies on its own surface in one of its own
        # views (weight fixed at 1); its others (behind that surface, or where its views never
        # looked) start kept and go where the other models' views contradict them
        start = sum(sizes[:protect])
        own = _on_own_surface(models[protect], ref_cams[protect], backend, near)
        fixed[start:start + sizes[protect]] = own
        w[start:start + sizes[protect]] = abs(float(init))
    w.requires_grad_(True)
    adam = Adam(w, lr)
    rng = np.random.default_rng(seed)
    losses = []
    for _ in range(epochs):
        total = 0.0
        for k in rng.permutation(len(proj)):
            p, cam, target, weight, owner = proj[k]
            ww = torch.where(fixed[p.index], torch.full_like(w[p.index], 30.0), w[p.index])
            op = base[p.index] * torch.sigmoid(ww)
            rgb, _, _ = composite(p.means2d, p.conics, p.colors, op, p.depths, p.radii, cam.width, cam.height, None)
            denom = float(weight.sum()) * 3 + 1e-9
            loss = ((rgb - target).abs() * weight[..., None]).sum() / denom
            w.grad = None
            loss.backward()
            # a model's views can only take weight away from the other models' Gaussians: a Gaussian
            # earns its place in its own model's views, where that model's render is the evidence
            w.grad[model_of != owner] = w.grad[model_of != owner].clamp_min(0.0)
            adam.step()
            total += float(loss.detach())
        losses.append(total / max(1, len(proj)))
    weight = torch.where(fixed, torch.ones_like(w), torch.sigmoid(w.detach()))
    keep = ((w.detach() > 0) | fixed).split(sizes)
    if info is not None:
        info["keep"] = list(keep)
        info["logits"] = torch.where(fixed, torch.full_like(w, 30.0), w.detach())
    if info is not None:
        info.update({"views": len(views), "with_cameras": with_cameras, "losses": losses, "protected": protect,
                     "cross_l1": cross.round(4).tolist(),
                     "kept": [int(k.sum()) for k in keep], "weights": list(weight.split(sizes))})
    return list(keep)
