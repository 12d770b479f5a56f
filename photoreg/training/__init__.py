"""A compact 3DGS trainer: posed images in, a Gaussian model (+ its cameras.json) out.

    import photoreg
    result = photoreg.train("data/fox", "fox.ply", iterations=2000, width=200, max_gaussians=30000)
    result.model, result.cameras, result.seconds

The cameras written beside the model (``cameras.json``) are the pinhole cameras of the
*training resolution* (undistorted images, intrinsics scaled to ``width``); ``Camera.resized``
gives any other resolution.
"""

from __future__ import annotations

from pathlib import Path

from .data import TrainingData, find_dataset_files, load_training_data
from .strategy import DensifyConfig, DensifyStrategy
from .trainer import TrainConfig, TrainResult, evaluate, initial_model, train_model

__all__ = ["train", "train_model", "TrainConfig", "TrainResult", "TrainingData", "load_training_data",
           "find_dataset_files", "DensifyConfig", "DensifyStrategy", "evaluate", "initial_model"]


def train(data=None, output=None, *, images=None, cameras=None, points=None, distortion=None,
          width: int | None = 200, iterations: int = 2000, max_gaussians: int = 30_000, seed: int = 0,
          sh_degree: int = 3, progress: bool = False, config: TrainConfig | None = None,
          cameras_output=None) -> TrainResult:
    """Load posed images (a data folder, or images= and cameras=), train, and (if `output` is given)
    write the model and, beside it, cameras.json (or `cameras_output`) for the training resolution."""
    td = load_training_data(images, cameras, data=data, points=points, distortion=distortion,
                            width=width, progress=progress)
    cfg = config or TrainConfig(iterations=iterations, max_gaussians=max_gaussians, seed=seed,
                                sh_degree=sh_degree, progress=progress)
    result = train_model(td, cfg)
    result.config["data_notes"] = td.notes
    if output is not None:
        from ..io import save_model, write_cameras_json

        save_model(result.model, output)
        cam_path = Path(cameras_output) if cameras_output else Path(output).with_name("cameras.json")
        write_cameras_json(result.cameras, cam_path)
        result.config["cameras_file"] = str(cam_path)
    return result
