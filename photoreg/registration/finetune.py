"""Fine-tune registered models on the images they were built from, transforms included.

The stage after fusion, for when each model's images are at hand (dataset i: images and cameras in
model i's own frame). The models are fused as `fuse(mode="visibility")` fuses them (each keeps the
Gaussians its own cameras support), then optimised together against every image: each Gaussian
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
from ..training.data import TrainingData, camera_extent
from ..training.trainer import Adam, dssim_loss, render_train

__all__ = ["FinetuneConfig", "FinetuneResult", "finetune", "combine_data"]


@dataclass
class FinetuneConfig:
    iterations: int = 500
    refine_transforms: bool = True  # False: the transforms are kept as given, only the Gaussians move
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


def finetune(models, transforms, datasets, *, config: FinetuneConfig | None = None,
             callback=None) -> FinetuneResult:
    """Fuse `models` (each in its own frame, transforms[i] into models[0]'s frame, transforms[0]
    the identity) and optimise the fused model and the transforms on every dataset's images
    (datasets[i]: model i's images, its cameras in model i's frame)."""
    from ..progress import progress_bar
    from .fuse import common_sh_degree, visibility_keep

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
    degree = common_sh_degree(models)
    models = [m.detach().with_sh_degree(degree) for m in models]
    # which Gaussians the fused model keeps: visibility fusion with the initial transforms
    keep = visibility_keep([transform_model(m, T) for m, T in zip(models, initial)],
                           [[T.apply_to_camera(c) for c in d.cameras] for d, T in zip(datasets, initial)])
    moving = list(range(1, len(models))) if cfg.refine_transforms else []
    # a part whose transform is fixed is placed once; a moving one is transformed at every step
    parts = [m.subset(k) if i in moving else transform_model(m.subset(k), initial[i])
             for i, (m, k) in enumerate(zip(models, keep))]
    params = [_params(p) for p in parts]
    placed_cams = [[initial[i].apply_to_camera(c) for c in d.cameras] for i, d in enumerate(datasets)]
    centre = torch.cat([initial[i].apply(p.means.double()) if i in moving else p.means.double()
                        for i, p in enumerate(parts)]).mean(0)
    extent = camera_extent([c for cams in placed_cams for c in cams])
    lr0 = {"means": cfg.lr_means * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
           "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh}
    opts = [Adam(p, lr0) for p in params]
    deltas = {str(i): torch.zeros(7, dtype=torch.float64, requires_grad=True) for i in moving}
    opt_t = Adam(deltas, {k: cfg.lr_transform for k in deltas})
    C = Sim3(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64), centre)

    def transform(i: int) -> Sim3:  # model i -> the first model's frame, as optimised so far
        d = deltas[str(i)]
        return C @ Sim3.from_params(d[0], d[1:4], d[4:] * extent) @ C.inverse() @ initial[i]

    def gaussians(i: int, T: Sim3 | None) -> dict:
        if T is None:
            return params[i]
        return transform_model(GaussianModel(**params[i]), T).tensors()

    views = [(i, j) for i, d in enumerate(datasets) for j in range(len(d))]
    bg = torch.zeros(3)
    losses, order = [], []
    bar = progress_bar(cfg.iterations, "fine-tuning", cfg.progress)
    for step in range(1, cfg.iterations + 1):
        if not order:
            order = list(rng.permutation(len(views)))
        i, j = views[order.pop()]
        Ts = {k: transform(k) for k in moving}
        rows = [gaussians(k, Ts.get(k)) for k in range(len(parts))]
        scene = {key: torch.cat([r[key].to(torch.float32) for r in rows]) for key in params[0]}
        cam = (Ts[i].apply_to_camera(datasets[i].cameras[j], differentiable=True) if i in moving
               else placed_cams[i][j])
        rgb, _ = render_train(scene, cam, degree, bg)
        gt = datasets[i].images[j]
        loss = (1 - cfg.lambda_dssim) * (rgb - gt).abs().mean() + cfg.lambda_dssim * dssim_loss(rgb, gt)
        loss.backward()
        f = math.exp(math.log(cfg.decay) * (step - 1) / max(1, cfg.iterations - 1))
        with torch.no_grad():
            for p, opt in zip(params, opts):
                if p["sh"].grad is not None:
                    p["sh"].grad[:, 1:] /= 20.0  # SH rest at lr/20, as in training
                opt.lrs["means"] = lr0["means"] * f
                opt.step(p)
                p["quats"].data /= p["quats"].data.norm(dim=1, keepdim=True).clamp_min(1e-12)
            for k in deltas:
                opt_t.lrs[k] = cfg.lr_transform * f
            opt_t.step(deltas)
        lv = float(loss.detach())
        if step % cfg.log_every == 0 or step == 1 or step == cfg.iterations:
            losses.append((step, lv))
        bar.update(1)
        if callback is not None:
            callback(step, lv)
    bar.close()
    with torch.no_grad():
        final = [transform(k).detach() if k in moving else initial[k] for k in range(len(parts))]
        model = GaussianModel.concatenate([GaussianModel(**{key: v.detach() for key, v in
                                                            gaussians(k, final[k] if k in moving else None).items()})
                                           for k in range(len(parts))])
    return FinetuneResult(model=model, transforms=final, initial_transforms=initial,
                          kept=[int(k.sum()) for k in keep], losses=losses, seconds=time.perf_counter() - t0,
                          cpu_seconds=time.process_time() - c0, config={**asdict(cfg), "extent": extent})
