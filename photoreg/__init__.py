"""photoreg: register and fuse 3D Gaussian Splatting models.

    import photoreg
    a, b = photoreg.load_model("a.ply"), photoreg.load_model("b.ply")
    result = photoreg.register(a, b)          # B -> A; result.transform, result.confidence, ...
    photoreg.save_model(result.fuse(a, b), "fused.ply")
"""

__version__ = "0.1.0"

import os as _os

# torch and the numba kernels share one OpenMP runtime; idle OpenMP threads spin by default, and
# on a small machine the spinning threads of one starve the other (torch ops measured up to 10x
# slower right after a numba kernel). Passive waiting removes that. Must precede torch's import.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .errors import InputError, ModelsLeftOut, PhotoregError, RegistrationFailed

# imported on first use (PEP 562): torch alone takes 1.4 s to import, which `photoreg --help` never needs;
# the multi-model registration pulls in scipy.spatial (pose graph) and the fine-tune the trainer, which
# `photoreg register` of two models never needs
_LAZY = {"Camera": "camera", "Sim3": "geometry.sim3", "umeyama": "geometry.sim3",
         "transform_model": "geometry.transform", "GaussianModel": "model", "RenderOutput": "rendering",
         "render": "rendering", "load_model": "io", "read_cameras": "io", "save_model": "io",
         "write_cameras_json": "io", "RegistrationConfig": "registration.config",
         "RegistrationResult": "registration.pipeline", "register": "registration.pipeline",
         "MultiConfig": "multi.config", "MultiRegistrationResult": "multi.graph", "register_many": "multi.graph",
         "FinetuneConfig": "training.finetune", "FinetuneResult": "training.finetune", "finetune": "training.finetune",
         "fuse": "fusion.fuse", "register_fleet": "multi.fleet", "add_to_map": "multi.fleet",
         "FleetConfig": "multi.fleet"}


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'photoreg' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def train(*args, **kwargs):
    """Train a 3DGS model from posed images: see :func:`photoreg.training.train`."""
    from .training import train as _train

    return _train(*args, **kwargs)


__all__ = [
    "Camera", "FinetuneConfig", "FleetConfig", "add_to_map", "FinetuneResult", "GaussianModel", "InputError", "ModelsLeftOut", "MultiConfig", "MultiRegistrationResult",
    "PhotoregError", "RegistrationConfig", "RegistrationFailed", "RegistrationResult", "RenderOutput", "Sim3",
    "finetune", "fuse", "load_model", "read_cameras", "register", "register_fleet", "register_many", "render", "save_model", "train", "transform_model",
    "umeyama", "write_cameras_json",
]
