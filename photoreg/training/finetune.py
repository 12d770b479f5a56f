"""Fine-tune registered models on the images they were built from, transforms included.

The stage after fusion, for when each model's images are at hand (dataset i: images and cameras in
model i's own frame). The models are fused as `fuse(mode="visibility")` fuses them (each keeps the
Gaussians its own cameras support; not select, `fuse`'s default for a small pair: started from select's
Gaussians the fine-tuned model was 0.05-0.19 dB lower on held-out views, results/fusion.md), then
optimised together against every image: each Gaussian
in its own model's frame, and each model's transform into the first model's frame, every camera
placed by its model's transform. Where one model's Gaussians appear in another model's images, a
transform error shows as a misaligned image; so the transforms get the photometric signal of real
images, and the Gaussians lose the seams between the models and the guesses that no other camera
contradicted.

Loss, optimiser and SH handling as in training (photoreg/training/trainer.py), without
densification or opacity resets; the model's SH bands are active from the first step. Learning
rates decay x0.1 over the run: means from a tenth of training's initial rate, transforms from
`lr_transform` per step (radians, log-scale, fraction of the cameras' extent), each transform
composed about the centre of the fused Gaussians so that a rotation does not drag a translation.

Two phases. Phase 1 (`transform_iterations` steps, when a transform may move) moves only the
transforms, the Gaussians frozen as registered, inside a trust region (`trust_rotation_deg`,
`trust_translation` of the cameras' extent, `trust_scale` in log-scale) around the starting
transforms. A few training images of every dataset (`holdout` of them) are held out of phase 1:
the transforms of the checkpoint (the start included) that predicts them best are kept, and a
moved one only when it predicts them better than the start by `accept_margin` (relative L1) on
the mean and on at least as many held-out images as it predicts worse; so the fine-tune never reports a transform that the
held-out images say is worse than where it began. When the kept transform lies on the trust
region's edge (the start was further off than one region), the region is re-centred on it and
phase 1 runs again, each round judged against the last one's transform, up to `trust_rounds`
rounds: a registration 4 deg / 5 % off is repaired in steps of at most one region. Phase 2 (`iterations` steps) then optimises
the Gaussians on every image with those transforms fixed.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..model import GaussianModel
from .data import TrainingData, camera_extent
from .trainer import Adam, dssim_loss, render_train

__all__ = ["FinetuneConfig", "FinetuneResult", "finetune", "combine_data"]


@dataclass
class FinetuneConfig:
    iterations: int = 500  # phase 2: the Gaussians
    refine_transforms: bool = True  # False: the transforms are kept as given, only the Gaussians move
    transform_iterations: int = 150  # phase 1: the transforms only
    trust_rotation_deg: float = 2.0  # phase 1 stays within this of the starting transform ...
    trust_translation: float = 0.02  # ... this fraction of the cameras' extent ...
    trust_scale: float = 0.02  # ... and this in log-scale
    trust_rounds: int = 4  # phase-1 rounds at most: a round whose accepted transform is on the region's edge re-centres it
    holdout: int = 2  # training images per dataset (of at least 4) held out of phase 1 to choose its transforms
    check_every: int = 25  # phase-1 checkpoints scored on the held-out images
    accept_margin: float = 0.002  # a moved transform must lower the held-out L1 by this fraction
    lr_transform: float = 1e-3
    lr_means: float = 1.6e-5  # x the cameras' extent
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3
    lambda_dssim: float = 0.2
    decay: float = 0.1  # every learning rate ends at this fraction of its start
    seed: int = 0
    progress: bool = False
    log_every: int = 50


@dataclass
class FinetuneResult:
    model: GaussianModel  # fused, in the first model's frame
    transforms: list  # Sim3 per model into the first model's frame, after the fine-tune
    initial_transforms: list
    kept: list  # Gaussians of each model in the fused model
    losses: list  # (step, loss)
    seconds: float
    cpu_seconds: float
    config: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from ..eval.metrics import transform_errors

        changes = []
        for T0, T in zip(self.initial_transforms, self.transforms):
            e = transform_errors(T, T0, self.model.means, _extent(self.model))
            changes.append({"rotation_deg": e["rotation_deg"], "translation_frac": e["translation_frac"],
                            "scale_rel": e["scale_rel"]})
        return {"iterations": self.config.get("iterations"), "refine_transforms": self.config.get("refine_transforms"),
                "kept_gaussians": self.kept, "transform_change": changes,
                "initial_matrices": [T.matrix().tolist() for T in self.initial_transforms],
                "transform_phase": self.config.get("phase1"),
                "loss_first": self.losses[0][1] if self.losses else None,
                "loss_last": self.losses[-1][1] if self.losses else None,
                "seconds": self.seconds}


def _extent(model: GaussianModel) -> float:
    m = model.means.detach().double()
    return float((m.max(0).values - m.min(0).values).norm()) if len(m) else 1.0


def combine_data(datasets, transforms=None) -> TrainingData:
    """One dataset in the first model's frame: dataset i's cameras moved by transforms[i]
    (model i -> model 0, as registration returns it; None: already in that frame)."""
    datasets = list(datasets)
    transforms = list(transforms) if transforms is not None else [None] * len(datasets)
    if len(transforms) != len(datasets):
        raise ValueError(f"{len(datasets)} datasets but {len(transforms)} transforms")
    cams, imgs, notes = [], [], []
    for k, (d, T) in enumerate(zip(datasets, transforms)):
        T = T if T is not None else Sim3.identity()
        cams += [T.apply_to_camera(c) for c in d.cameras]
        imgs += list(d.images)
        notes += [f"dataset {k}: {n}" for n in d.notes]
    return TrainingData(cams, imgs, None, None, notes)


def _params(model: GaussianModel) -> dict:
    return {k: v.detach().to(torch.float32).clone().requires_grad_(True) for k, v in model.tensors().items()}


def _holdout_split(datasets, n_hold: int):
    """[(i, j)] training views and held-out views: n_hold images of every dataset of at least 4, evenly
    spaced through it."""
    train, hold = [], []
    for i, d in enumerate(datasets):
        n = len(d)
        h = min(n_hold, n // 4) if n_hold > 0 else 0
        held = set(np.linspace(0, n - 1, h + 2)[1:-1].round().astype(int).tolist()) if h else set()
        for j in range(n):
            (hold if j in held else train).append((i, j))
    return train, hold


def _trust_limits(cfg) -> tuple:
    """(slice, limit) of each part of a transform increment: log-scale, rotation vector, translation / extent."""
    return ((slice(0, 1), cfg.trust_scale), (slice(1, 4), math.radians(cfg.trust_rotation_deg)),
            (slice(4, 7), cfg.trust_translation))


def _clamp_trust(d: torch.Tensor, cfg) -> None:
    """Project a transform increment into the trust region."""
    (_, lim_scale), *vector_parts = _trust_limits(cfg)
    with torch.no_grad():
        d[0].clamp_(-lim_scale, lim_scale)
        for sl, lim in vector_parts:
            n = float(d[sl].norm())
            if n > lim:
                d[sl] *= lim / n


def _at_boundary(d: torch.Tensor, cfg, frac: float = 0.9) -> bool:
    """Whether a transform increment lies on the trust region's edge (within `frac` of a limit)."""
    d = d.detach()
    return any(float(d[sl].norm()) >= frac * lim for sl, lim in _trust_limits(cfg))


def finetune(models, transforms, datasets, *, config: FinetuneConfig | None = None,
             callback=None, keep: list | None = None) -> FinetuneResult:
    """Fuse `models` (each in its own frame, transforms[i] into models[0]'s frame, transforms[0]
    the identity) and optimise the fused model and the transforms on every dataset's images
    (datasets[i]: model i's images, its cameras in model i's frame): phase 1 the transforms, phase 2
    the Gaussians (module docstring). keep: which Gaussians of each model to start from (boolean
    masks); None for visibility fusion's."""
    from ..progress import progress_bar
    from ..rendering.numba_backend import composite as _composite  # noqa: F401  (numba compiled once)
    from ..fusion.visibility import visibility_keep

    cfg = config or FinetuneConfig()
    models, datasets = list(models), list(datasets)
    initial = [T.detach() if T is not None else Sim3.identity() for T in transforms]
    if not (len(models) == len(initial) == len(datasets)):
        raise ValueError(f"{len(models)} models, {len(initial)} transforms and {len(datasets)} datasets: "
                         "one of each per model")
    if any(len(d) == 0 for d in datasets):
        raise ValueError("every model needs at least one image")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    t0, c0 = time.perf_counter(), time.process_time()
    degree = min(m.sh_degree for m in models)  # as fuse() truncates SH
    models = [m.detach().with_sh_degree(degree) for m in models]
    # which Gaussians the fused model keeps: visibility fusion with the initial transforms
    if keep is None:
        keep = visibility_keep([transform_model(m, T) for m, T in zip(models, initial)],
                               [[T.apply_to_camera(c) for c in d.cameras] for d, T in zip(datasets, initial)])
    elif len(keep) != len(models) or any(len(k) != len(m) for k, m in zip(keep, models)):
        raise ValueError("keep: one boolean mask per model, one entry per Gaussian")
    moving = list(range(1, len(models))) if cfg.refine_transforms else []
    parts = [m.subset(k) for m, k in zip(models, keep)]
    placed_cams = [[initial[i].apply_to_camera(c) for c in d.cameras] for i, d in enumerate(datasets)]
    centre = torch.cat([initial[i].apply(p.means.double()) for i, p in enumerate(parts)]).mean(0)
    extent = camera_extent([c for cams in placed_cams for c in cams])
    C = Sim3(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64), centre)
    deltas = {str(i): torch.zeros(7, dtype=torch.float64, requires_grad=True) for i in moving}
    start = list(initial)  # the trust region's centre: the initial transforms, re-centred by phase 1's rounds

    def transform(i: int) -> Sim3:  # model i -> the first model's frame, as optimised so far
        if str(i) not in deltas:
            return start[i]
        d = deltas[str(i)]
        return C @ Sim3.from_params(d[0], d[1:4], d[4:] * extent) @ C.inverse() @ start[i]

    bg = torch.zeros(3)
    losses, step_count = [], 0

    def loss_of(rgb, gt):
        return (1 - cfg.lambda_dssim) * (rgb - gt).abs().mean() + cfg.lambda_dssim * dssim_loss(rgb, gt)

    bar = progress_bar((cfg.transform_iterations if moving else 0) + cfg.iterations, "fine-tuning", cfg.progress)
    phase1 = None
    if moving and cfg.transform_iterations > 0:
        frozen = [{k: v.to(torch.float32) for k, v in p.tensors().items()} for p in parts]
        train_views, hold_views = _holdout_split(datasets, cfg.holdout)
        score_views = hold_views or train_views  # no dataset large enough to hold images out: score on all

        def scene_at(Ts):
            rows = [transform_model(GaussianModel(**frozen[k]), Ts[k]).tensors() if k in Ts else frozen[k]
                    for k in range(len(parts))]
            return {key: torch.cat([r[key].to(torch.float32) for r in rows]) for key in frozen[0]}

        def camera(i, j, Ts, differentiable=False):
            return (Ts[i].apply_to_camera(datasets[i].cameras[j], differentiable=differentiable) if i in Ts
                    else placed_cams[i][j])

        def score() -> list:
            with torch.no_grad():
                Ts = {k: transform(k).detach() for k in moving}
                scene = scene_at(Ts)
                return [float((render_train(scene, camera(i, j, Ts), degree, bg)[0] - datasets[i].images[j])
                              .abs().mean()) for i, j in score_views]

        def run_round() -> dict:
            """cfg.transform_iterations steps from start; the deltas end at the held-out choice (zero: keep start)."""
            nonlocal step_count
            opt_t = Adam(deltas, {k: cfg.lr_transform for k in deltas})
            checks = [(0, score(), {k: v.detach().clone() for k, v in deltas.items()})]
            order = []
            for step in range(1, cfg.transform_iterations + 1):
                if not order:
                    order = list(rng.permutation(len(train_views)))
                i, j = train_views[order.pop()]
                Ts = {k: transform(k) for k in moving}
                rgb, _ = render_train(scene_at(Ts), camera(i, j, Ts, True), degree, bg)
                loss = loss_of(rgb, datasets[i].images[j])
                loss.backward()
                f = math.exp(math.log(cfg.decay) * (step - 1) / max(1, cfg.transform_iterations - 1))
                with torch.no_grad():
                    for k in deltas:
                        opt_t.lrs[k] = cfg.lr_transform * f
                    opt_t.step(deltas)
                    for d in deltas.values():
                        _clamp_trust(d, cfg)
                lv = float(loss.detach())
                step_count += 1
                if step % cfg.log_every == 0 or step == 1:
                    losses.append((step_count, lv))
                bar.update(1)
                if callback is not None:
                    callback(step_count, lv)
                if step % cfg.check_every == 0 or step == cfg.transform_iterations:
                    checks.append((step, score(), {k: v.detach().clone() for k, v in deltas.items()}))
            base = np.array(checks[0][1])
            best = 0
            for c, (st, sc, _) in enumerate(checks[1:], 1):
                sc = np.array(sc)
                # better on the mean, and on at least as many held-out images as it makes worse
                # (an image that sees one model only does not change with that model's transform)
                better = sc.mean() < base.mean() * (1 - cfg.accept_margin) and (sc < base).sum() >= (sc > base).sum()
                if better and sc.mean() < np.mean(checks[best][1]):
                    best = c
            with torch.no_grad():
                for k, v in checks[best][2].items():
                    deltas[k].copy_(v)
            return {"checkpoints": [(st, float(np.mean(sc))) for st, sc, _ in checks], "chosen_step": checks[best][0],
                    "at_boundary": best > 0 and any(_at_boundary(d, cfg) for d in deltas.values())}

        rounds = []
        while True:
            rounds.append(run_round())
            # the held-out images preferred a transform on the trust region's edge: the start was further off
            # than one region; re-centre on the accepted transform and go on (each round must beat the last)
            if not rounds[-1]["at_boundary"] or len(rounds) >= cfg.trust_rounds:
                break
            with torch.no_grad():
                for k in moving:
                    start[k] = transform(k).detach()
                    deltas[str(k)].zero_()
            bar.total = (bar.total or 0) + cfg.transform_iterations
        phase1 = {"held_out_images": len(hold_views), "checkpoints": rounds[0]["checkpoints"],
                  "chosen_step": rounds[-1]["chosen_step"], "rounds": rounds}
    # phase 2: the Gaussians, with the transforms fixed, in the first model's frame
    final = [transform(k).detach() for k in range(len(parts))]
    final[0] = initial[0] if 0 not in moving else final[0]
    params = [_params(transform_model(p, final[k])) for k, p in enumerate(parts)]
    cams2 = [[final[i].apply_to_camera(c) for c in d.cameras] for i, d in enumerate(datasets)]
    lr0 = {"means": cfg.lr_means * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
           "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh}
    opts = [Adam(p, lr0) for p in params]
    views = [(i, j) for i, d in enumerate(datasets) for j in range(len(d))]
    order = []
    for step in range(1, cfg.iterations + 1):
        if not order:
            order = list(rng.permutation(len(views)))
        i, j = views[order.pop()]
        scene = {key: torch.cat([p[key] for p in params]) for key in params[0]}
        rgb, _ = render_train(scene, cams2[i][j], degree, bg)
        loss = loss_of(rgb, datasets[i].images[j])
        loss.backward()
        f = math.exp(math.log(cfg.decay) * (step - 1) / max(1, cfg.iterations - 1))
        with torch.no_grad():
            for p, opt in zip(params, opts):
                if p["sh"].grad is not None:
                    p["sh"].grad[:, 1:] /= 20.0  # SH rest at lr/20, as in training
                opt.lrs["means"] = lr0["means"] * f
                opt.step(p)
                p["quats"].data /= p["quats"].data.norm(dim=1, keepdim=True).clamp_min(1e-12)
        lv = float(loss.detach())
        step_count += 1
        if step % cfg.log_every == 0 or step == 1 or step == cfg.iterations:
            losses.append((step_count, lv))
        bar.update(1)
        if callback is not None:
            callback(step_count, lv)
    bar.close()
    with torch.no_grad():
        model = GaussianModel.concatenate([GaussianModel(**{key: v.detach() for key, v in p.items()}) for p in params])
    return FinetuneResult(model=model, transforms=final, initial_transforms=initial,
                          kept=[int(k.sum()) for k in keep], losses=losses, seconds=time.perf_counter() - t0,
                          cpu_seconds=time.process_time() - c0,
                          config={**asdict(cfg), "extent": extent, "phase1": phase1})
