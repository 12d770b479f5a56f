"""Helpers shared by the quantising model formats (.splat, .spz, compressed PLY)."""

from __future__ import annotations

import numpy as np
import torch

from ..errors import InputError
from ..model import GaussianModel

SH_C0 = 0.28209479177387814  # degree-0 real SH constant: colour = 0.5 + SH_C0 * f_dc

# Opacities decoded from an 8-bit alpha are clamped to [_A_EPS, 1 - _A_EPS] so that the levels 0
# and 255 give finite logits; the decoded alpha stays within 0.5/255 of the encoded one.
_A_EPS = 0.25 / 255.0


def read_bytes(path, what: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, f"is a directory, not a {what} file") from None
    except OSError as e:
        raise InputError(path, f"cannot open: {e.strerror or e}") from None


def numpy32(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float32).contiguous().numpy()


def to_u8(x: np.ndarray) -> np.ndarray:
    """Round to the nearest 8-bit level, clamping to 0..255 (NaN -> 0)."""
    with np.errstate(invalid="ignore"):
        return np.clip(np.rint(np.nan_to_num(x, nan=0.0)), 0, 255).astype(np.uint8)


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


def alpha_to_logit(alpha: np.ndarray) -> np.ndarray:
    a = np.clip(np.asarray(alpha, dtype=np.float64), _A_EPS, 1.0 - _A_EPS)
    return np.log(a / (1.0 - a)).astype(np.float32)


def unit_quats(q: np.ndarray) -> np.ndarray:
    """Rows normalised (float64); zero or non-finite rows become the identity (1, 0, 0, 0)."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    bad = ~(np.isfinite(norm[:, 0]) & (norm[:, 0] > 0))
    out = np.divide(q, norm, out=np.zeros_like(q), where=~bad[:, None])
    out[bad] = (1.0, 0.0, 0.0, 0.0)
    return out


def make_model(means, quats_wxyz, log_scales, opacity_logits, sh) -> GaussianModel:
    f = lambda a: torch.from_numpy(np.array(a, dtype=np.float32, order="C", copy=True))  # noqa: E731
    return GaussianModel(means=f(means), quats=f(unit_quats(quats_wxyz)), log_scales=f(log_scales),
                         opacity_logits=f(np.asarray(opacity_logits).reshape(-1)), sh=f(sh))
