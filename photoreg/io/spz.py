"""Niantic's ``.spz`` format (gzip container, versions 1-3 read, version 3 written).

Written from Niantic's published description and reference loader (MIT); no code copied. The gzip
stream holds a 16-byte little-endian header

    u32 magic 0x5053474e ("NGSP")  u32 version  u32 numPoints  u8 shDegree  u8 fractionalBits
    u8 flags (0x1 antialiased)     u8 reserved

followed by attribute arrays, each for all Gaussians in turn:

    positions  3 x 24-bit signed fixed point, value * 2^fractionalBits (version 1: 3 x float16)
    alphas     u8  sigmoid(opacity) * 255
    colours    3 x u8  f_dc * (0.15 * 255) + 127.5
    scales     3 x u8  (log-scale + 10) * 16
    rotations  version 3: u32 "smallest three" (2-bit index of the largest |component|, then the
               other three as sign + 9-bit magnitude over [0, 1/sqrt 2]); versions 1-2: 3 x u8 x y z
               as (q + 1) * 127.5 with w >= 0 derived
    sh         per Gaussian, per coefficient (degree 1 first), r g b: u8 round(x * 128) + 128

SPZ's axes are RUB (x right, y up, z back); the INRIA PLY / COLMAP frame photoreg works in is RDF, so
y and z are negated on the way in and out (positions, quaternion y z, and the SH coefficients that are
odd in y and z), as Niantic's library and splat-transform do. Version 4 (an NGSP zstd container) is
not read: it is reported as such (write version 3 with `splat-transform --spz-version 3`).

Precision of a round trip through what photoreg writes:
  positions within 2^-(fractionalBits+1): fractionalBits is 12 (1.2e-4) unless the largest |coordinate|
  needs fewer bits to fit 24 bits (then the largest that fits; the file records it);
  log-scales within 1/32 (clamped to [-10, 5.94]); alpha within 0.5/255;
  f_dc within 0.5/38.25 = 0.0131 (clamped to [-3.33, 3.33]);
  quaternion: components within 0.5 * (1/sqrt 2)/511 before renormalisation (rotation error < 0.37 degrees);
  SH degrees 1-3 within 0.5/128 = 0.0039 (clamped to [-1, 127/128]); photoreg writes all 8 bits
  (Niantic's encoder keeps 5 bits for degree 1 and 4 for degrees 2-3 to compress better; both decode
  the same way). Extra properties are dropped.
"""

from __future__ import annotations

import gzip
import math
import struct
import zlib

import numpy as np

from ..errors import InputError
from ..model import GaussianModel
from ._codec import alpha_to_logit, make_model, numpy32, read_bytes, sigmoid, to_u8, unit_quats
from .safe import atomic_write

__all__ = ["read_spz", "write_spz", "SPZ_MAGIC", "rdf_rub_sh_signs"]

SPZ_MAGIC = 0x5053474E
_HEADER = struct.Struct("<IIIBBBB")
_COLOR_SCALE = 0.15
_SQRT1_2 = 1.0 / math.sqrt(2.0)
_MAX_FRACTIONAL_BITS = 12  # Niantic's choice (~0.25 mm at metre scale)
_FIXED_MAX = (1 << 23) - 1

# Sign of each 3DGS real-SH basis function (degrees 1..3, coefficient order of the INRIA PLY) under
# (x, y, z) -> (x, -y, -z). Degree 1 is (y, z, x); degree 2 (xy, yz, 3z^2-1, xz, x^2-y^2);
# degree 3 (y(3x^2-y^2), xyz, y(5z^2-1), z(5z^2-3), x(5z^2-1), z(x^2-y^2), x(x^2-3y^2)).
_SH_SIGNS = np.array([-1, -1, 1,
                      -1, 1, 1, -1, 1,
                      -1, 1, -1, -1, 1, -1, 1], dtype=np.float32)


def rdf_rub_sh_signs(k_rest: int) -> np.ndarray:
    """Sign flips of the first `k_rest` higher-order SH coefficients between RDF and RUB axes."""
    return _SH_SIGNS[:k_rest]


def _fractional_bits(means: np.ndarray, path) -> int:
    if not np.isfinite(means).all():
        bad = int((~np.isfinite(means).all(axis=1)).sum())
        raise InputError(path, f"{bad} Gaussians have non-finite positions, which .spz cannot store "
                               f"('photoreg info' lists them)")
    biggest = float(np.abs(means).max()) if means.size else 0.0
    for bits in range(_MAX_FRACTIONAL_BITS, -1, -1):
        if round(biggest * (1 << bits)) <= _FIXED_MAX:
            return bits
    raise InputError(path, f"a coordinate of magnitude {biggest:g} does not fit .spz's 24-bit positions "
                           f"(at most {_FIXED_MAX})")


def _pack_smallest_three(q_xyzw: np.ndarray) -> np.ndarray:
    n = len(q_xyzw)
    largest = np.argmax(np.abs(q_xyzw), axis=1)
    negate = q_xyzw[np.arange(n), largest] < 0
    comp = largest.astype(np.uint32)
    for i in range(4):
        keep = largest != i
        neg = ((q_xyzw[:, i] < 0) ^ negate).astype(np.uint32)
        mag = np.minimum(np.floor(511.0 * np.abs(q_xyzw[:, i]) / _SQRT1_2 + 0.5), 511).astype(np.uint32)
        comp = np.where(keep, (comp << np.uint32(10)) | (neg << np.uint32(9)) | mag, comp)
    return comp.astype("<u4")


def _unpack_smallest_three(comp: np.ndarray) -> np.ndarray:
    comp = comp.astype(np.uint32)
    largest = (comp >> np.uint32(30)).astype(np.int64)
    q = np.zeros((len(comp), 4), dtype=np.float64)
    rest = comp.copy()
    for i in range(3, -1, -1):
        here = largest != i
        mag = (rest & np.uint32(511)).astype(np.float64)
        neg = ((rest >> np.uint32(9)) & np.uint32(1)).astype(bool)
        val = _SQRT1_2 * mag / 511.0
        q[:, i] = np.where(here, np.where(neg, -val, val), 0.0)
        rest = np.where(here, rest >> np.uint32(10), rest)
    w = np.sqrt(np.maximum(0.0, 1.0 - (q * q).sum(axis=1)))
    q[np.arange(len(comp)), largest] = w
    return q


def write_spz(model: GaussianModel, path) -> None:
    """Write `model` as an .spz file (version 3, gzip), atomically."""
    n = len(model)
    k = model.sh.shape[1]
    means = numpy32(model.means).astype(np.float64)
    bits = _fractional_bits(means, path)
    flip = np.array([1.0, -1.0, -1.0])
    fixed = np.rint(means * flip * (1 << bits)).astype(np.int32).reshape(-1)
    positions = np.stack([fixed & 0xFF, (fixed >> 8) & 0xFF, (fixed >> 16) & 0xFF], axis=1).astype(np.uint8)

    alphas = to_u8(sigmoid(numpy32(model.opacity_logits)) * 255.0)
    dc = numpy32(model.sh[:, 0, :]).astype(np.float64)
    colors = to_u8(dc * (_COLOR_SCALE * 255.0) + 0.5 * 255.0)
    scales = to_u8((numpy32(model.log_scales).astype(np.float64) + 10.0) * 16.0)
    wxyz = unit_quats(numpy32(model.quats))
    xyzw = np.concatenate([wxyz[:, 1:], wxyz[:, :1]], axis=1) * np.array([1.0, -1.0, -1.0, 1.0])
    rotations = _pack_smallest_three(xyzw)
    if k > 1:
        rest = numpy32(model.sh[:, 1:, :]).astype(np.float64) * rdf_rub_sh_signs(k - 1)[None, :, None]
        sh = to_u8(np.rint(rest * 128.0) + 128.0)
    else:
        sh = np.zeros((n, 0), dtype=np.uint8)
    header = _HEADER.pack(SPZ_MAGIC, 3, n, model.sh_degree, bits, 0, 0)
    payload = b"".join([header, positions.tobytes(), alphas.tobytes(), colors.tobytes(), scales.tobytes(),
                        rotations.tobytes(), sh.tobytes()])
    with atomic_write(path) as fh:
        fh.write(gzip.compress(payload, compresslevel=6, mtime=0))


def _inflate(path, data: bytes, limit: int) -> bytes:
    """Gunzip at most `limit` bytes (guards against a header that claims too much)."""
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    try:
        out = d.decompress(data, limit)
    except zlib.error as e:
        raise InputError(path, f"corrupt .spz file: the gzip stream does not decompress ({e})") from None
    return out


def read_spz(path) -> GaussianModel:
    """Read an .spz file, versions 1-3 (see the module docstring for the layout and precision)."""
    data = read_bytes(path, ".spz")
    if data[:4] == b"NGSP":
        version = struct.unpack("<I", data[4:8])[0] if len(data) >= 8 else None
        raise InputError(path, f"SPZ version {version} (the NGSP zstd container) is not supported; "
                               f"photoreg reads versions 1-3 (splat-transform --spz-version 3 writes one)")
    if data[:2] != b"\x1f\x8b":
        raise InputError(path, "not an .spz file (it is neither gzip-compressed nor an NGSP container)")
    head = _inflate(path, data, _HEADER.size)
    if len(head) < _HEADER.size:
        raise InputError(path, "truncated .spz file: the header is incomplete")
    magic, version, n, degree, bits, flags, _reserved = _HEADER.unpack(head)
    if magic != SPZ_MAGIC:
        raise InputError(path, f"not an .spz file: bad magic 0x{magic:08x} (expected 0x{SPZ_MAGIC:08x})")
    if version not in (1, 2, 3):
        raise InputError(path, f"unsupported SPZ version {version} (photoreg reads versions 1-3)")
    if degree > 3:
        raise InputError(path, f"invalid SH degree {degree} in the .spz header (0-3)")
    k_rest = (degree + 1) ** 2 - 1
    pos_bytes = 6 if version == 1 else 9
    rot_bytes = 4 if version >= 3 else 3
    sizes = [("positions", n * pos_bytes), ("alphas", n), ("colours", n * 3), ("scales", n * 3),
             ("rotations", n * rot_bytes), ("sh", n * k_rest * 3)]
    need = _HEADER.size + sum(s for _, s in sizes)
    body = _inflate(path, data, need)
    if len(body) < need:
        missing = next(name for name, _ in _sections(sizes, len(body) - _HEADER.size))
        raise InputError(path, f"truncated .spz file: {n} Gaussians need {need} decompressed bytes, the "
                               f"stream has {len(body)} (ends in the {missing})")
    arrays = {}
    off = _HEADER.size
    for name, size in sizes:
        arrays[name] = np.frombuffer(body, dtype=np.uint8, count=size, offset=off)
        off += size

    flip = np.array([1.0, -1.0, -1.0])
    if version == 1:
        means = np.frombuffer(arrays["positions"].tobytes(), dtype="<f2").reshape(n, 3).astype(np.float64)
    else:
        p = arrays["positions"].reshape(n, 3, 3).astype(np.int32)
        fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
        fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
        means = fixed.astype(np.float64) / float(1 << bits)
    means = means * flip
    opacity = alpha_to_logit(arrays["alphas"].astype(np.float64) / 255.0)
    dc = (arrays["colours"].reshape(n, 3).astype(np.float64) / 255.0 - 0.5) / _COLOR_SCALE
    log_scales = arrays["scales"].reshape(n, 3).astype(np.float64) / 16.0 - 10.0
    if version >= 3:
        xyzw = _unpack_smallest_three(np.frombuffer(arrays["rotations"].tobytes(), dtype="<u4"))
    else:
        xyz = arrays["rotations"].reshape(n, 3).astype(np.float64) / 127.5 - 1.0
        w = np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(axis=1)))
        xyzw = np.concatenate([xyz, w[:, None]], axis=1)
    xyzw = xyzw * np.array([1.0, -1.0, -1.0, 1.0])
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    sh = np.zeros((n, k_rest + 1, 3))
    sh[:, 0] = dc
    if k_rest:
        rest = (arrays["sh"].reshape(n, k_rest, 3).astype(np.float64) - 128.0) / 128.0
        sh[:, 1:] = rest * rdf_rub_sh_signs(k_rest)[None, :, None]
    return make_model(means, wxyz, log_scales, opacity, sh)


def _sections(sizes, available: int):
    for name, size in sizes:
        if available < size:
            yield name, size
            return
        available -= size
