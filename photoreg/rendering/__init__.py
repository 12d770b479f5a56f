"""One entry point, `render()`, over interchangeable compositing backends.

Backends: "numba" (compiled CPU, explicit backward; the CPU default), "torch" (tile-binned, autograd),
"dense" (per-pixel reference, small images only) and "gsplat" (CUDA; chosen by "auto" when available).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch and the backends are imported on first render: `photoreg info --help` needs BACKENDS only
    import torch

    from ..camera import Camera
    from ..model import GaussianModel

BACKENDS = ("auto", "numba", "torch", "dense", "gsplat")


@dataclass
class RenderOutput:
    rgb: torch.Tensor  # (H, W, 3)
    depth: torch.Tensor  # (H, W) expected depth of what the pixel shows (0 where nothing)
    alpha: torch.Tensor  # (H, W) accumulated opacity

    @property
    def depth_accumulated(self) -> torch.Tensor:
        return self.depth * self.alpha


def _numba_composite():
    try:
        from .numba_backend import composite
    except ImportError:
        return None
    return composite


def resolve_backend(backend: str, device=None) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r} (choose from {', '.join(BACKENDS)})")
    if backend != "auto":
        return backend
    import torch

    from . import gsplat_backend

    if gsplat_backend.available() and (device is None or torch.device(device).type == "cuda"):
        return "gsplat"
    return "numba" if _numba_composite() is not None else "torch"


def render(model: GaussianModel, camera: Camera, *, width: int | None = None, height: int | None = None,
           backend: str = "auto", background=None, near: float = 0.01) -> RenderOutput:
    """Render `model` from `camera`; differentiable with respect to the model's tensors.

    width/height resize the camera (intrinsics scaled). `near` is in world units.
    """
    import torch

    from . import gsplat_backend
    from .projection import project
    from .torch_backend import composite_dense, composite_tiled

    if width is not None or height is not None:
        camera = camera.resized(width or round(camera.width * height / camera.height), height)
    backend = resolve_backend(backend, model.device)
    if backend == "gsplat":
        rgb, depth_acc, alpha = gsplat_backend.render_gsplat(model, camera, background=background, near=near)
    else:
        p = project(model.means, model.quats, model.log_scales, model.opacity_logits, model.sh, camera, near=near)
        if background is not None:  # lists/tuples/arrays too: the numba compositor needs a tensor
            background = torch.as_tensor(background, dtype=p.means2d.dtype, device=p.means2d.device)
        composite = {"torch": composite_tiled, "dense": composite_dense}.get(backend) or _numba_composite()
        if composite is None:
            raise RuntimeError("numba backend unavailable")
        rgb, depth_acc, alpha = composite(p.means2d, p.conics, p.colors, p.opacities, p.depths, p.radii,
                                          camera.width, camera.height, background)
    depth = torch.where(alpha > 1e-6, depth_acc / alpha.clamp_min(1e-6), torch.zeros_like(depth_acc))
    return RenderOutput(rgb, depth, alpha)


__all__ = ["render", "RenderOutput", "BACKENDS", "resolve_backend"]
