"""Fine-tune a fused model on the images every input model was built from.

Each partial model saw only its own images: fusion keeps, per surface, the model that saw it
better, but leaves the seams between the two and what neither model's cameras contradict. A short
optimisation of the fused model on all the images, each dataset's cameras moved into the first
model's frame by its registration transform, removes most of that (benchmarks: BENCHMARKS.md).

Same loss and optimiser as training, without densification or opacity resets (the fused model
already has its Gaussians), the model's SH bands active from the start, and a means learning rate that
starts at a tenth of training's initial one and decays to training's final one.
"""

from __future__ import annotations

from ..geometry.sim3 import Sim3
from ..model import GaussianModel
from .data import TrainingData
from .strategy import DensifyConfig
from .trainer import TrainConfig, TrainResult, train_model

__all__ = ["finetune", "finetune_config", "combine_data"]


def finetune_config(iterations: int = 400, *, sh_degree: int = 3, n_gaussians: int | None = None, seed: int = 0,
                    progress: bool = False) -> TrainConfig:
    base = TrainConfig()
    return TrainConfig(iterations=iterations, sh_degree=sh_degree, seed=seed, progress=progress,
                       lr_means=base.lr_means * 0.1, lr_means_final=base.lr_means_final,
                       densify=DensifyConfig(refine_start=iterations + 1, refine_stop=0, reset_every=0,
                                             max_gaussians=n_gaussians or 1))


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


def finetune(model: GaussianModel, datasets, transforms=None, *, iterations: int = 400, seed: int = 0,
             progress: bool = False, callback=None) -> TrainResult:
    """Optimise `model` (fused, in the first model's frame) on every dataset's images.

    datasets: TrainingData per input model, with cameras in that model's own frame;
    transforms: Sim3 per dataset into the first model's frame (e.g. ``[Sim3.identity(), result.transform]``).
    The model's Gaussian count and SH degree are kept."""
    data = combine_data(datasets, transforms)
    if len(data) == 0:
        raise ValueError("no images to fine-tune on")
    cfg = finetune_config(iterations, sh_degree=model.sh_degree, n_gaussians=len(model), seed=seed,
                          progress=progress)
    result = train_model(data, cfg, init=model, callback=callback)
    result.config["finetune"] = True
    return result
