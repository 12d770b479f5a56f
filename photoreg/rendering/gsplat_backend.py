"""gsplat's CUDA rasterizer behind photoreg's render() interface (used when CUDA is available)."""

from __future__ import annotations

import torch


def available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def render_gsplat(model, camera, *, background, near):
    from gsplat import rasterization

    dev = torch.device("cuda")
    viewmat = camera.world_to_camera.to(dev, torch.float32)[None]
    K = camera.K.to(dev, torch.float32)[None]
    bg = None
    if background is not None:  # gsplat blends the background into every channel: none for depth
        bg = torch.as_tensor(background, dtype=torch.float32, device=dev).reshape(3)
        bg = torch.cat([bg, bg.new_zeros(1)])[None]
    colors, alphas, _ = rasterization(
        means=model.means.to(dev), quats=model.quats.to(dev), scales=torch.exp(model.log_scales.to(dev)),
        opacities=torch.sigmoid(model.opacity_logits.to(dev)), colors=model.sh.to(dev),
        viewmats=viewmat, Ks=K, width=camera.width, height=camera.height, sh_degree=model.sh_degree,
        near_plane=near, render_mode="RGB+D", backgrounds=bg, packed=False,
    )
    rgb, depth_acc = colors[0, ..., :3], colors[0, ..., 3]
    # "RGB+D" depth is the accumulated sum of T * alpha * z, the same quantity the CPU compositors return
    return rgb, depth_acc, alphas[0, ..., 0]
