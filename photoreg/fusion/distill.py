"""Fusion by distillation: select's Gaussians, then optimised to reproduce every model at its own cameras.

A model trained on images reproduces them at its training cameras, so its render there stands in for
the image (as in select.py). select only keeps or drops Gaussians, and one static choice cannot be
right in every view: where model A saw a region close and model B from afar, B's copy is blurred and
A's copy looks wrong from B's viewpoints, so one of the two models' views loses (results/fusion.md:
up to 8 dB in a held-out view). Distillation starts from select's Gaussians and runs the fine-tune's
second phase (training/finetune.py: every Gaussian parameter, transforms fixed, L1 + D-SSIM, gentler
learning rates) with each model's own renders at its own cameras as the images: the fused model is
fitted to what every model saw where it saw it, and the conflicts are settled by moving the Gaussians
rather than by choosing a model. No images are needed; each model's cameras are.

It is a short training run (DISTILL_ITERATIONS steps at each camera's resolution capped at
DISTILL_WIDTH): 30-100 s on 2 CPU cores for fusion.md's pairs (2 x 10k to 2 x 15k Gaussians, 112-256 px), so
it is asked for (`--fuse distill`), not the default. There (true transforms) its mean held-out PSNR is above
select's on every row, by 0.1-2.5 dB, and every held-out view is within 0.5 dB of the better single model
on 8 of 9 rows (select: 7; the miss, fox low, -2.4 dB, where select's start protects the worse model).
"""

from __future__ import annotations

import torch

from ..model import GaussianModel

# chosen on fusion.md's tuning rows (snowmiku moderate / low, 3 seeds; fusion.md, ninth session): 500 steps at
# the fine-tune's learning rates times DISTILL_LR_SCALE. At the full rates the worst held-out view was 0.6-1.5 dB
# below the better single model (the optimisation moves that model's Gaussians away from its best views); at
# 0.3 of them 0.14-0.48 dB (the mean 0.1-0.3 dB lower); 250 steps at the full rates was worse on both
DISTILL_ITERATIONS = 500
DISTILL_LR_SCALE = 0.3
# a cost cap, not a measured choice: every camera of fusion.md's rows is 112-256 px wide, none was resized
DISTILL_WIDTH = 256


def distill_fuse(placed: list[GaussianModel], placed_cams: list[list], *, iterations: int = DISTILL_ITERATIONS,
                 lr_scale: float = DISTILL_LR_SCALE, width: int = DISTILL_WIDTH, seed: int = 0, backend: str = "auto",
                 progress: bool = False, info: dict | None = None) -> GaussianModel:
    """The fused model of `placed` (every model already in the first model's frame; placed_cams[i]
    model i's cameras in that frame): select's keep, then `iterations` steps on the models' own
    renders at lr_scale times the fine-tune's learning rates. `info` receives select's measurements
    and the optimisation's losses."""
    from ..rendering import render
    from ..training.data import TrainingData
    from ..training.finetune import FinetuneConfig, finetune
    from .select import select_keep

    if len(placed) < 2:
        return GaussianModel.concatenate(placed)
    cams = [[c.resized(min(width, c.width)) for c in cs] for cs in placed_cams]
    select_info = {} if info is not None else None
    keep = select_keep(placed, placed_cams, backend=backend, seed=seed, info=select_info)
    with torch.no_grad():
        datasets = [TrainingData(cs, [render(m, c, backend=backend).rgb.float() for c in cs])
                    for m, cs in zip(placed, cams)]
    base = FinetuneConfig()
    cfg = FinetuneConfig(refine_transforms=False, iterations=iterations, seed=seed, progress=progress,
                         **{k: getattr(base, k) * lr_scale for k in ("lr_means", "lr_quats", "lr_scales",
                                                                    "lr_opacity", "lr_sh")})
    result = finetune(placed, [None] * len(placed), datasets, config=cfg, keep=keep)
    if info is not None:
        info.update({"select": {k: v for k, v in select_info.items() if k not in ("keep", "logits")},
                     "kept": result.kept, "iterations": iterations, "losses": result.losses,
                     "seconds": result.seconds})
    return result.model
