"""Densification and pruning (a compact version of gsplat's DefaultStrategy / INRIA 3DGS's rules).

State per Gaussian: the accumulated norm of the screen-space gradient of its projected mean (in
NDC units, i.e. the pixel gradient times half the image size, as INRIA and gsplat), the number of
views it was visible in, and its largest screen radius. Every ``refine_every`` steps between
``refine_start`` and ``refine_stop``:

* Gaussians whose mean gradient exceeds ``grad_threshold`` are *cloned* (small ones: largest scale
  <= ``percent_dense`` x scene extent; the copy starts at the same place and the optimiser pulls
  the two apart) or *split* (large ones: two samples from the Gaussian replace it, scales / 1.6);
  when the budget ``max_gaussians`` would be exceeded, the highest gradients win;
* Gaussians with opacity below ``prune_opacity`` are removed, and (after the first opacity reset)
  ones larger than ``prune_scale`` x extent in world space;
* every ``reset_every`` steps (until ``refine_stop``) opacities are clamped to at most
  ``reset_opacity``, so that Gaussians the images do not need fade out and get pruned.

gsplat 1.5.3's own ``DefaultStrategy`` imports on CPU but drives torch optimisers over
``torch.nn.ParameterDict``s and reads gsplat rasterisation metadata ("means2d", "radii",
"gaussian_ids"); the trainer here keeps the model as plain tensors with its own Adam state, so this
class reimplements the same rules on that state (:class:`photoreg.training.trainer.Adam`).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import torch

from ..geometry.rotation import quat_to_matrix

__all__ = ["DensifyConfig", "DensifyStrategy"]


@dataclass
class DensifyConfig:
    grad_threshold: float = 0.0002
    percent_dense: float = 0.01
    prune_opacity: float = 0.005
    prune_scale: float = 0.1
    refine_start: int = 100
    refine_stop: int = 1500
    refine_every: int = 100
    reset_every: int = 3000
    reset_opacity: float = 0.01
    max_gaussians: int = 50_000
    split_samples: int = 2


class DensifyStrategy:
    def __init__(self, config: DensifyConfig, extent: float):
        self.cfg = config
        self.extent = float(extent)
        self.grad_acc = None
        self.count = None
        self.max_radii = None
        self.resets = 0
        self.log: list[dict] = []

    def _ensure(self, n: int, device):
        if self.grad_acc is None or self.grad_acc.shape[0] != n:
            self.grad_acc = torch.zeros(n, device=device)
            self.count = torch.zeros(n, device=device)
            self.max_radii = torch.zeros(n, device=device)

    @torch.no_grad()
    def accumulate(self, n: int, index: torch.Tensor, means2d_grad: torch.Tensor, radii: torch.Tensor,
                   width: int, height: int):
        """After backward: index (M,) of the projected Gaussians, their means2d gradient (M, 2) in pixels."""
        self._ensure(n, means2d_grad.device)
        vis = radii > 0
        g = means2d_grad[vis].to(torch.float32).clone()
        g[:, 0] *= 0.5 * width
        g[:, 1] *= 0.5 * height
        idx = index[vis]
        self.grad_acc.index_add_(0, idx, g.norm(dim=1))
        self.count.index_add_(0, idx, torch.ones_like(idx, dtype=torch.float32))
        r = radii[vis].to(torch.float32) / max(width, height)
        self.max_radii[idx] = torch.maximum(self.max_radii[idx], r)

    def _reset_state(self, n, device):
        self.grad_acc = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radii = torch.zeros(n, device=device)

    @torch.no_grad()
    def step(self, step: int, params: dict, optimizer) -> dict | None:
        """Called after the optimiser step of `step` (1-based). May replace params' tensors
        (through ``optimizer.select`` / ``optimizer.append``). Returns a log entry when it acted."""
        c = self.cfg
        entry = None
        if c.refine_start < step <= c.refine_stop and step % c.refine_every == 0:
            entry = self._refine(step, params, optimizer)
        if c.reset_every > 0 and step % c.reset_every == 0 and step <= c.refine_stop:
            logit = math.log(c.reset_opacity / (1 - c.reset_opacity))
            params["opacity_logits"].data.clamp_(max=logit)
            optimizer.zero_state("opacity_logits")
            self.resets += 1
            entry = {**(entry or {"step": step}), "opacity_reset": True}
        if entry is not None:
            self.log.append(entry)
        return entry

    def _refine(self, step, params, optimizer) -> dict:
        c = self.cfg
        means = params["means"]
        n = means.shape[0]
        device = means.device
        self._ensure(n, device)
        grads = self.grad_acc / self.count.clamp_min(1)
        scales = torch.exp(params["log_scales"]).max(dim=1).values
        op = torch.sigmoid(params["opacity_logits"].data)
        prune = op < c.prune_opacity  # transparent, and after a reset very large Gaussians
        if self.resets > 0:
            prune |= scales > c.prune_scale * self.extent
        high = (grads >= c.grad_threshold) & (self.count > 0) & ~prune
        small = scales <= c.percent_dense * self.extent
        room = max(0, c.max_gaussians - n)
        cand = torch.nonzero(high).squeeze(1)
        # a split adds split_samples - 1, a clone adds 1: limit the number of candidates to the room
        if cand.numel() > room:
            order = torch.argsort(grads[cand], descending=True)
            cand = cand[order[:room]]
        clone_idx = cand[small[cand]]
        split_idx = cand[~small[cand]]
        n_clone, n_split = int(clone_idx.numel()), int(split_idx.numel())

        new = {}
        if n_clone:
            for k, v in params.items():
                new.setdefault(k, []).append(v.data[clone_idx])
        if n_split:
            k_s = c.split_samples
            ls = params["log_scales"].data[split_idx]
            R = quat_to_matrix(params["quats"].data[split_idx])
            noise = torch.randn(n_split, k_s, 3, device=device) * torch.exp(ls)[:, None, :]
            pts = params["means"].data[split_idx][:, None, :] + torch.einsum("nij,nkj->nki", R, noise)
            for k, v in params.items():
                if k == "means":
                    val = pts.reshape(-1, 3)
                elif k == "log_scales":
                    val = (ls - math.log(0.8 * k_s)).repeat_interleave(k_s, 0)
                else:
                    val = v.data[split_idx].repeat_interleave(k_s, 0)
                new.setdefault(k, []).append(val)
        keep = torch.ones(n, dtype=torch.bool, device=device)
        if n_split:
            keep[split_idx] = False
        keep &= ~prune
        n_pruned = int((~keep).sum()) - n_split
        optimizer.select(params, keep)
        if new:
            optimizer.append(params, {k: torch.cat(v) for k, v in new.items()})
        self._reset_state(params["means"].shape[0], device)
        return {"step": step, "cloned": n_clone, "split": n_split, "pruned": n_pruned,
                "count": int(params["means"].shape[0])}
