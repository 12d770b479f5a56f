"""Read and write SuperSplat / PlayCanvas compressed PLY (``*.compressed.ply``).

Written from PlayCanvas's format (as splat-transform and SuperSplat write and read it); no code
copied. A binary little-endian PLY with the elements

    chunk   ceil(N / 256) rows, float32: min_x min_y min_z max_x max_y max_z
            min_scale_x .. max_scale_z (log-scales)  [min_r min_g min_b max_r max_g max_b]
    vertex  N rows, uint32: packed_position packed_rotation packed_scale packed_color
    sh      (optional) N rows, uint8 f_rest_0 .. f_rest_{9,24,44} (the INRIA channel-major order)

Gaussian i belongs to chunk i // 256. Positions and log-scales are 11-10-11-bit fractions of the
chunk's [min, max]; colour is 8-8-8-8 (r g b over the chunk's colour range, or [0, 1] without one,
then alpha); rotation is 2 bits for the index of the largest component of the w x y z quaternion, then
the other three as 10-bit values of [-1/sqrt 2, 1/sqrt 2]; SH value v is stored as the byte of
(v / 8 + 0.5) * 256 and decoded as ((b + 0.5) / 256 - 0.5) * 8 (0 and 255 map to the ends).
Precision (that of the file, which photoreg decodes exactly as PlayCanvas does): half a step of each
quantiser, e.g. positions within (max - min) / 4094 of the chunk on x and z and / 2046 on y.

Writing follows splat-transform's writer: the Gaussians are put in Morton (Z-curve) order of their
positions so that each chunk of 256 is compact (the order of the Gaussians in the file changes; the
model does not), chunk ranges are the min / max of the chunk's values (log-scales clamped to
[-20, 20]; colour 0.5 + SH_C0 f_dc), each value packed as floor(t * (2^bits - 1) + 0.5) of its
fraction t of the range, alpha = sigmoid(opacity) in 8 bits, the quaternion's largest component
made positive, and SH bytes trunc((v / 8 + 0.5) * 256) clamped to 0..255. Extra properties are
dropped; the normal-less layout has no room for them.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..model import GaussianModel
from ._codec import SH_C0, alpha_to_logit, make_model

__all__ = ["read_compressed_ply", "write_compressed_ply", "is_compressed_ply", "read_model_ply", "CHUNK_SIZE"]

CHUNK_SIZE = 256
_CHUNK_REQUIRED = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                   "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z"]
_CHUNK_COLOUR = ["min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]
_PACKED = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]
_SH_COUNTS = {9: 1, 24: 2, 45: 3}


def _header(path):
    from .ply import _open_for_read, _parse_header  # the INRIA reader's header parser

    with _open_for_read(path) as f:
        return _parse_header(f, path)


def _looks_compressed(header) -> bool:
    names = {e.name: e for e in header.elements}
    if "chunk" not in names or "vertex" not in names:
        return False
    return "packed_position" in {p.name for p in names["vertex"].properties}


def is_compressed_ply(path) -> bool:
    """True when the PLY's header has a 'chunk' element and packed vertex properties."""
    return _looks_compressed(_header(path))


def read_model_ply(path) -> GaussianModel:
    """Read a .ply model: compressed PLY when its header says so, the INRIA layout otherwise."""
    from .ply import read_ply

    if _looks_compressed(_header(path)):
        return read_compressed_ply(path)
    return read_ply(path)


def _unorm(v: np.ndarray, shift: int, bits: int) -> np.ndarray:
    return ((v >> np.uint32(shift)) & np.uint32((1 << bits) - 1)).astype(np.float64) / ((1 << bits) - 1)


def _lerp(lo, hi, t):
    return lo * (1.0 - t) + hi * t


def read_compressed_ply(path) -> GaussianModel:
    """Decode a SuperSplat / PlayCanvas compressed PLY (see the module docstring)."""
    header = _header(path)
    if header.format != "binary_little_endian":
        raise InputError(path, f"compressed PLY must be binary_little_endian, this one is {header.format}")
    elements = {e.name: e for e in header.elements}
    if "chunk" not in elements or "vertex" not in elements:
        raise InputError(path, "not a compressed PLY: it needs 'chunk' and 'vertex' elements")
    for e in header.elements:
        if e.has_lists():
            raise InputError(path, f"element {e.name!r} has a list property; compressed PLY has none")
    chunk, vertex = elements["chunk"], elements["vertex"]

    def require(elem, names, kind):
        props = {p.name: p.kind for p in elem.properties}
        for nm in names:
            if nm not in props:
                raise InputError(path, f"compressed PLY: element {elem.name!r} lacks property {nm!r}")
            if props[nm] != kind:
                raise InputError(path, f"compressed PLY: {elem.name}.{nm} must be "
                                       f"{'float' if kind == 'f4' else 'uint' if kind == 'u4' else 'uchar'}")

    require(chunk, _CHUNK_REQUIRED, "f4")
    chunk_names = {p.name for p in chunk.properties}
    colour = all(c in chunk_names for c in _CHUNK_COLOUR)
    if colour:
        require(chunk, _CHUNK_COLOUR, "f4")
    require(vertex, _PACKED, "u4")
    n = vertex.count
    if chunk.count != math.ceil(n / CHUNK_SIZE):
        raise InputError(path, f"compressed PLY: {n} Gaussians need {math.ceil(n / CHUNK_SIZE)} chunks "
                               f"of {CHUNK_SIZE}, the file has {chunk.count}")
    sh_elem = elements.get("sh")
    k_rest = 0
    if sh_elem is not None:
        rest_names = [p.name for p in sh_elem.properties]
        if len(rest_names) not in _SH_COUNTS:
            raise InputError(path, f"compressed PLY: the 'sh' element has {len(rest_names)} properties "
                                   f"(expected 9, 24 or 45)")
        require(sh_elem, [f"f_rest_{i}" for i in range(len(rest_names))], "u1")
        if sh_elem.count != n:
            raise InputError(path, f"compressed PLY: 'sh' has {sh_elem.count} rows for {n} Gaussians")
        k_rest = len(rest_names) // 3

    # read every element's table in file order
    tables = {}
    try:
        with open(path, "rb") as f:
            f.seek(header.length)
            for e in header.elements:
                dt = e.dtype("<")
                size = dt.itemsize * e.count
                buf = f.read(size)
                if len(buf) < size:
                    raise InputError(path, f"truncated compressed PLY: element {e.name!r} needs {size} "
                                           f"bytes, {len(buf)} remain")
                tables[e.name] = np.frombuffer(buf, dtype=dt, count=e.count)
    except OSError as ex:
        raise InputError(path, f"read error: {ex.strerror or ex}") from None

    c, v = tables["chunk"], tables["vertex"]
    ci = np.arange(n) // CHUNK_SIZE
    cget = lambda name: c[name].astype(np.float64)[ci]  # noqa: E731

    pos = v["packed_position"]
    means = np.stack([_lerp(cget(f"min_{a}"), cget(f"max_{a}"), _unorm(pos, s, b))
                      for a, s, b in (("x", 21, 11), ("y", 11, 10), ("z", 0, 11))], axis=1)
    sc = v["packed_scale"]
    log_scales = np.stack([_lerp(cget(f"min_scale_{a}"), cget(f"max_scale_{a}"), _unorm(sc, s, b))
                           for a, s, b in (("x", 21, 11), ("y", 11, 10), ("z", 0, 11))], axis=1)
    col = v["packed_color"]
    rgb = np.stack([_unorm(col, s, 8) for s in (24, 16, 8)], axis=1)
    if colour:
        rgb = np.stack([_lerp(cget(f"min_{a}"), cget(f"max_{a}"), rgb[:, j]) for j, a in enumerate("rgb")],
                       axis=1)
    opacity = alpha_to_logit(_unorm(col, 0, 8))
    rot = v["packed_rotation"]
    norm = 1.0 / (math.sqrt(2.0) * 0.5)
    abc = np.stack([(_unorm(rot, s, 10) - 0.5) * norm for s in (20, 10, 0)], axis=1)
    largest = (rot >> np.uint32(30)).astype(np.int64)
    m = np.sqrt(np.maximum(0.0, 1.0 - (abc * abc).sum(axis=1)))
    quats = np.empty((n, 4))
    for which in range(4):
        sel = largest == which
        others = [i for i in range(4) if i != which]
        quats[sel, which] = m[sel]
        quats[np.ix_(sel, others)] = abc[sel]
    sh = np.zeros((n, k_rest + 1, 3))
    sh[:, 0] = (rgb - 0.5) / SH_C0
    if k_rest:
        raw = np.stack([tables["sh"][f"f_rest_{i}"] for i in range(3 * k_rest)], axis=1).astype(np.float64)
        t = np.where(raw == 0, 0.0, np.where(raw == 255, 1.0, (raw + 0.5) / 256.0))
        vals = (t - 0.5) * 8.0  # channel-major: f_rest[c * k_rest + j] -> sh[:, 1 + j, c]
        sh[:, 1:, :] = vals.reshape(n, 3, k_rest).transpose(0, 2, 1)
    return make_model(means, quats, log_scales, opacity, sh)


# --- writing --------------------------------------------------------------------------------------
def _morton_order(means: np.ndarray) -> np.ndarray:
    """Indices sorting the points along a 3D Z-curve (10 bits per axis over their bounding box)."""
    if len(means) == 0:
        return np.zeros(0, np.int64)
    lo, hi = means.min(0), means.max(0)
    q = np.floor((means - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0 + 0.5).astype(np.uint64)
    q = np.clip(q, 0, 1023)

    def spread(v):
        v = v & np.uint64(0x3FF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
        return v

    code = (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])
    return np.argsort(code, kind="stable")


def _pack_unorm(t: np.ndarray, bits: int) -> np.ndarray:
    top = (1 << bits) - 1
    return np.clip(np.floor(t * top + 0.5), 0, top).astype(np.uint32)


def _chunk_fraction(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """PlayCanvas's normalise: 0 at or below min, 1 at or above max, 0 for a range under 1e-5."""
    span = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(span < 1e-5, 0.0, (v - lo) / np.where(span == 0, 1.0, span))
    return np.where(v <= lo, 0.0, np.where(v >= hi, 1.0, t))


def write_compressed_ply(model: GaussianModel, path) -> None:
    """Write `model` as a PlayCanvas / SuperSplat compressed PLY, atomically (see the module docstring)."""
    from ._codec import numpy32, sigmoid, unit_quats
    from .safe import atomic_write

    n = len(model)
    if n == 0:
        raise InputError(path, "a compressed PLY needs at least one Gaussian")
    means = numpy32(model.means).astype(np.float64)
    if not np.isfinite(means).all():
        bad = int((~np.isfinite(means).all(axis=1)).sum())
        raise InputError(path, f"{bad} Gaussians have non-finite positions, which compressed PLY cannot store "
                               "('photoreg info' lists them)")
    order = _morton_order(means)
    means = means[order]
    f32 = lambda t: np.nan_to_num(numpy32(t).astype(np.float64)[order], nan=0.0)  # noqa: E731
    log_scales = f32(model.log_scales)
    rgb = 0.5 + SH_C0 * f32(model.sh[:, 0, :])
    alpha = sigmoid(f32(model.opacity_logits))
    quats = unit_quats(numpy32(model.quats)[order])
    k_rest = model.sh.shape[1] - 1

    n_chunks = math.ceil(n / CHUNK_SIZE)
    pad = n_chunks * CHUNK_SIZE - n  # the last chunk's range as if filled with its last Gaussian

    def ranges(v):
        full = np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]).reshape(n_chunks, CHUNK_SIZE, -1)
        return full.min(1), full.max(1)

    p_lo, p_hi = ranges(means)
    s_lo, s_hi = ranges(log_scales)
    s_lo, s_hi = np.clip(s_lo, -20, 20), np.clip(s_hi, -20, 20)
    c_lo, c_hi = ranges(rgb)
    ci = np.arange(n) // CHUNK_SIZE

    def pack111011(v, lo, hi):
        t = _chunk_fraction(v, lo[ci], hi[ci])
        return (_pack_unorm(t[:, 0], 11) << np.uint32(21)) | (_pack_unorm(t[:, 1], 10) << np.uint32(11)) \
            | _pack_unorm(t[:, 2], 11)

    position = pack111011(means, p_lo, p_hi)
    scale = pack111011(log_scales, s_lo, s_hi)
    tc = _chunk_fraction(rgb, c_lo[ci], c_hi[ci])
    color = (_pack_unorm(tc[:, 0], 8) << np.uint32(24)) | (_pack_unorm(tc[:, 1], 8) << np.uint32(16)) \
        | (_pack_unorm(tc[:, 2], 8) << np.uint32(8)) | _pack_unorm(alpha, 8)
    largest = np.argmax(np.abs(quats), axis=1)
    quats = quats * np.where(quats[np.arange(n), largest] < 0, -1.0, 1.0)[:, None]
    rotation = largest.astype(np.uint32)
    half = math.sqrt(2.0) * 0.5
    for i in range(4):
        keep = largest != i
        rotation = np.where(keep, (rotation << np.uint32(10)) | _pack_unorm(quats[:, i] * half + 0.5, 10), rotation)

    chunk = np.concatenate([p_lo, p_hi, s_lo, s_hi, c_lo, c_hi], axis=1).astype("<f4")
    vertex = np.stack([position, rotation, scale, color], axis=1).astype("<u4")
    lines = ["ply", "format binary_little_endian 1.0", "comment written by photoreg",
             f"element chunk {n_chunks}", *[f"property float {p}" for p in _CHUNK_REQUIRED[:6]],
             *[f"property float {p}" for p in _CHUNK_REQUIRED[6:]], *[f"property float {p}" for p in _CHUNK_COLOUR],
             f"element vertex {n}", *[f"property uint {p}" for p in _PACKED]]
    body = [chunk.tobytes(), vertex.tobytes()]
    if k_rest:
        rest = np.nan_to_num(numpy32(model.sh[:, 1:, :]).astype(np.float64)[order], nan=0.0)
        rest = rest.transpose(0, 2, 1).reshape(n, 3 * k_rest)  # INRIA channel-major f_rest order
        sh = np.clip(np.trunc((rest / 8.0 + 0.5) * 256.0), 0, 255).astype(np.uint8)
        lines += [f"element sh {n}", *[f"property uchar f_rest_{i}" for i in range(3 * k_rest)]]
        body.append(sh.tobytes())
    header = ("\n".join(lines) + "\nend_header\n").encode("ascii")
    with atomic_write(path) as fh:
        fh.write(header)
        for b in body:
            fh.write(b)
