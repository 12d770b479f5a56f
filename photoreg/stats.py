"""Summary statistics of a Gaussian model (the `photoreg info` command)."""

from __future__ import annotations

import numpy as np
import torch

from .model import GaussianModel

__all__ = ["model_stats", "format_stats"]


def _np64(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float64).numpy()


def _summary(values: np.ndarray, keys) -> dict[str, float] | None:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return None
    funcs = {"min": np.min, "mean": np.mean, "median": np.median, "max": np.max}
    return {k: float(funcs[k](v)) for k in keys}


def model_stats(model: GaussianModel) -> dict:
    """Counts, ranges and health of a model, as plain Python numbers.

    Keys: count, sh_degree, bbox_min, bbox_max (finite centres only; None if none),
    opacity {min, mean, median, max} of sigmoid(logit), scale {min, median, max} of exp(log
    scale) over all three axes (both over finite values; None if none), opacity_saturated
    (opacity rounds to 0 or 1 in float32), non_finite {attribute: number of non-finite values},
    non_finite_total, non_finite_gaussians (Gaussians with any non-finite value),
    degenerate_quats (zero or non-finite quaternion), num_extras, extras (names).
    """
    n = len(model)
    means = _np64(model.means)
    finite_rows = np.isfinite(means).all(axis=1)
    bbox_min = bbox_max = None
    if finite_rows.any():
        bbox_min = means[finite_rows].min(axis=0).tolist()
        bbox_max = means[finite_rows].max(axis=0).tolist()
    del means

    logits = model.opacity_logits.detach().cpu()
    opac32 = torch.sigmoid(logits.to(torch.float32))
    saturated = int(((opac32 == 0) | (opac32 == 1)).sum())
    opacity = _summary(_np64(torch.sigmoid(logits.to(torch.float64))),
                       ("min", "mean", "median", "max"))
    with np.errstate(over="ignore"):  # a huge log-scale is reported as inf, not warned about
        scale = _summary(np.exp(_np64(model.log_scales)).reshape(-1), ("min", "median", "max"))

    non_finite = {name: int((~torch.isfinite(t.detach())).sum()) for name, t in
                  model.tensors().items()}
    q = model.quats.detach()
    qn = q.to(torch.float64).norm(dim=1) if n else q.new_zeros(0, dtype=torch.float64)
    degenerate = int(((qn < 1e-12) | ~torch.isfinite(qn)).sum())
    return {
        "count": n,
        "sh_degree": model.sh_degree,
        "bbox_min": bbox_min,
        "bbox_max": bbox_max,
        "opacity": opacity,
        "opacity_saturated": saturated,
        "scale": scale,
        "non_finite": non_finite,
        "non_finite_total": sum(non_finite.values()),
        "non_finite_gaussians": int(n - model.finite_mask().sum()) if n else 0,
        "degenerate_quats": degenerate,
        "num_extras": len(model.extras),
        "extras": list(model.extras),
    }


def _g(x: float) -> str:
    return f"{x:.4g}"


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def format_stats(stats: dict) -> str:
    """Human-readable, aligned text of :func:`model_stats`'s result."""
    rows: list[tuple[str, str]] = [
        ("Gaussians", f"{stats['count']:,}"),
        ("SH degree", str(stats["sh_degree"])),
    ]
    if stats["bbox_min"] is not None:
        lo, hi = stats["bbox_min"], stats["bbox_max"]
        rows.append(("Bounding box min", _vec(lo)))
        rows.append(("Bounding box max", _vec(hi)))
        rows.append(("Bounding box size", _vec([b - a for a, b in zip(lo, hi)])))
    else:
        rows.append(("Bounding box", "none (no finite centres)"))
    op = stats["opacity"]
    if op is not None:
        rows.append(("Opacity", "  ".join(f"{k} {_g(op[k])}" for k in ("min", "mean", "median",
                                                                          "max"))))
    else:
        rows.append(("Opacity", "none (no finite values)"))
    if stats.get("opacity_saturated"):
        rows.append(("Opacity saturated", f"{stats['opacity_saturated']:,} (exactly 0 or 1)"))
    sc = stats["scale"]
    if sc is not None:
        rows.append(("Scale", "  ".join(f"{k} {_g(sc[k])}" for k in ("min", "median", "max"))))
    else:
        rows.append(("Scale", "none (no finite values)"))
    total = stats["non_finite_total"]
    if total:
        parts = ", ".join(f"{k} {v:,}" for k, v in stats["non_finite"].items() if v)
        rows.append(("Non-finite values",
                     f"{total:,} ({parts}) in {stats['non_finite_gaussians']:,} Gaussians"))
    else:
        rows.append(("Non-finite values", "0"))
    if stats.get("degenerate_quats"):
        rows.append(("Degenerate rotations", f"{stats['degenerate_quats']:,} (zero or non-finite)"))
    names = stats.get("extras") or []
    shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
    rows.append(("Extra properties", f"{stats['num_extras']}" + (f" ({shown})" if names else "")))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
