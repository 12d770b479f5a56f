"""The antimatter15 ``.splat`` format (the web viewer's raw splat buffer).

32 bytes per Gaussian, little-endian, no header:

    offset  0: x y z            3 x float32
    offset 12: scale x y z      3 x float32, linear standard deviations (exp of the PLY log-scales)
    offset 24: r g b a          4 x uint8: colour 0.5 + SH_C0 * f_dc and alpha sigmoid(opacity), x 255
    offset 28: rot w x y z      4 x uint8: unit quaternion component q as round(q * 128 + 128)

Precision of a round trip (what photoreg writes, then reads):
  positions exact (float32); log-scales to float32 rounding (~1e-7 relative);
  colour 0.5 + SH_C0 * f_dc within 0.5/255 when it lies in [0, 1] (f_dc within 0.0070), clamped outside;
  alpha sigmoid(opacity) within 0.5/255 (decoded logits are finite: alpha clamped to [0.25, 254.75]/255);
  quaternion components within 1/128 before renormalisation (rotation error below 1.2 degrees);
  SH degrees 1-3 and extra properties are dropped (the format has none). Order is kept.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..model import GaussianModel
from ._codec import SH_C0, alpha_to_logit, make_model, numpy32, read_bytes, sigmoid, to_u8, unit_quats
from .safe import atomic_write

__all__ = ["read_splat", "write_splat", "SPLAT_DTYPE"]

SPLAT_DTYPE = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
assert SPLAT_DTYPE.itemsize == 32


def write_splat(model: GaussianModel, path) -> None:
    """Write `model` as a .splat file, atomically (degree-0 colour only; see the module docstring)."""
    n = len(model)
    if n == 0:
        raise InputError(path, "cannot write an empty model as .splat (the format cannot represent one)")
    body = np.empty(n, dtype=SPLAT_DTYPE)
    body["position"] = numpy32(model.means)
    with np.errstate(over="ignore"):
        body["scale"] = np.exp(numpy32(model.log_scales).astype(np.float64)).astype(np.float32)
    dc = numpy32(model.sh[:, 0, :]).astype(np.float64)
    body["rgba"][:, :3] = to_u8((0.5 + SH_C0 * dc) * 255.0)
    body["rgba"][:, 3] = to_u8(sigmoid(numpy32(model.opacity_logits)) * 255.0)
    body["rot"] = to_u8(unit_quats(numpy32(model.quats)) * 128.0 + 128.0)
    with atomic_write(path) as fh:
        fh.write(memoryview(body.view(np.uint8)))


def read_splat(path) -> GaussianModel:
    """Read a .splat file (see the module docstring for the layout and precision)."""
    data = read_bytes(path, ".splat")
    if len(data) == 0:
        raise InputError(path, "empty .splat file (no Gaussians)")
    if len(data) % SPLAT_DTYPE.itemsize:
        raise InputError(path, f"not a .splat file: its size ({len(data)} bytes) is not a multiple of "
                               f"32 bytes per Gaussian (truncated?)")
    rec = np.frombuffer(data, dtype=SPLAT_DTYPE)
    scale = rec["scale"].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_scales = np.log(scale)
    rgba = rec["rgba"].astype(np.float64) / 255.0
    dc = (rgba[:, :3] - 0.5) / SH_C0
    quats = (rec["rot"].astype(np.float64) - 128.0) / 128.0
    return make_model(rec["position"], quats, log_scales, alpha_to_logit(rgba[:, 3]), dc[:, None, :])
