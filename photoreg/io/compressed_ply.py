"""Read SuperSplat / PlayCanvas compressed PLY (``*.compressed.ply``), read only.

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
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..model import GaussianModel
from ._codec import SH_C0, alpha_to_logit, make_model

__all__ = ["read_compressed_ply", "is_compressed_ply", "read_model_ply", "CHUNK_SIZE"]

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
