"""Photometric refinement of many placed models over their overlaps (after the pose graph).

Block-coordinate (Gauss-Seidel) sweeps: each non-root model in turn is refined photometrically
(refine(), the same LM as for two models) against the union of all its placed neighbours at once,
with every other model held at its current pose, at viewpoints chosen where it overlaps each
neighbour. One sweep visits every model once, in breadth-first order from the root. This is not a
simultaneous optimisation of all poses in one LM problem: each block sees all of its own overlaps,
and repeated sweeps move towards the joint optimum.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry.rotation import rotation_angle
from ..model import GaussianModel
from ..rendering import render
from .refine import photometric_residual, refine
from .views import robust_bounds


def _alpha(model, cam, backend, near):
    with torch.no_grad():
        return render(model, cam, backend=backend, near=near).alpha.numpy() > 0.5


def _overlap_cameras(reference_parts, moving, candidates, n_views, backend, near, width=64):
    """Up to n_views cameras (frame 0) where `moving` and each reference part both render the most,
    taken round-robin over the parts so every overlap is represented."""
    per_part = []
    small = [c.resized(width) for c in candidates]
    moving_alpha = [_alpha(moving, c, backend, near) for c in small]
    for part in reference_parts:
        scores = []
        for k, c in enumerate(small):
            a = _alpha(part, c, backend, near)
            both, either = np.count_nonzero(a & moving_alpha[k]), np.count_nonzero(a | moving_alpha[k])
            scores.append(both / either if either else 0.0)
        order = [k for k in np.argsort(scores)[::-1] if scores[k] > 0.15]
        per_part.append(order)
    chosen: list[int] = []
    while len(chosen) < n_views and any(per_part):
        for order in per_part:
            while order and order[0] in chosen:
                order.pop(0)
            if order and len(chosen) < n_views:
                chosen.append(order.pop(0))
    return [candidates[k] for k in chosen]


def joint_refine(models: list[GaussianModel], poses: list, neighbours: dict, cameras: list, config, *,
                 sweeps: int = 1, root: int = 0, order: list | None = None, log=None) -> tuple[list, list]:
    """Refine poses[k] (model k -> root frame) of every placed non-root model against its placed
    neighbours. cameras[k]: model k's cameras in its own frame (as register() used them).
    Returns (new poses, per-step records)."""
    poses = list(poses)
    records = []
    visit = order if order is not None else [k for k in range(len(models)) if k != root and poses[k] is not None]
    for sweep in range(sweeps):
        for k in visit:
            nb = [m for m in neighbours.get(k, []) if poses[m] is not None]
            if poses[k] is None or not nb:
                continue
            parts = [poses[m].apply_to_model(models[m].detach()) for m in nb]
            reference = GaussianModel.concatenate(parts)
            moving = poses[k].apply_to_model(models[k].detach())
            center, extent, _ = robust_bounds(reference)
            near = 1e-3 * extent
            cands = [poses[k].apply_to_camera(c) for c in cameras[k]]
            for m in nb:
                cands += [poses[m].apply_to_camera(c) for c in cameras[m]]
            cams = _overlap_cameras(parts, moving, cands, config.refine_views, config.backend, near)
            if len(cams) < 2:
                records.append({"model": k, "sweep": sweep, "skipped": "no overlapping viewpoints"})
                continue
            pivot, _, _ = robust_bounds(moving)
            width = config.refine_widths[-1]
            _, before = photometric_residual(reference, models[k], poses[k], cams, width=width, backend=config.backend,
                                             near=near)
            res = refine(reference, models[k], poses[k], cams, pivot=pivot, extent=extent,
                         widths=config.refine_widths, max_iters=config.refine_iters, backend=config.backend,
                         near=near, depth_weight=config.depth_weight)
            D = res.transform @ poses[k].inverse()  # the change, in the root frame
            change = {"rotation_deg": math.degrees(float(rotation_angle(D.R))), "scale_rel": abs(float(D.scale) - 1.0)}
            _, after = photometric_residual(reference, models[k], res.transform, cams, width=width,
                                            backend=config.backend, near=near)
            rec = {"model": k, "sweep": sweep, "neighbours": nb, "views": len(cams), "loss_initial": before,
                   "loss_final": after, "overlap_fraction": res.overlap_fraction, "change": change}
            # keep the refined pose only when it lowered the photometric residual (same views, full
            # width) and moved plausibly little
            if after <= before and change["rotation_deg"] < 2.0 and change["scale_rel"] < 0.03:
                poses[k] = res.transform.detach()
                rec["accepted"] = True
            else:
                rec["accepted"] = False
            records.append(rec)
            if log is not None:
                log(f"joint refinement of model {k} against {nb}: residual {before:.5f} -> {after:.5f}"
                    f" ({'kept' if rec['accepted'] else 'rejected'})")
    return poses, records
