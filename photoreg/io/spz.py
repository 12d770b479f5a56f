"""Niantic's ``.spz`` format: versions 1-4 read, version 4 written (the default of Niantic's library
and of PlayCanvas splat-transform), version 3 on request.

Written from Niantic's published description (README "File Format", extensions/spz-v4.ksy) and
reference loader (MIT); no code copied. The attribute arrays, each for all Gaussians in turn, are

    positions  3 x 24-bit signed fixed point, value * 2^fractionalBits (version 1: 3 x float16)
    alphas     u8  sigmoid(opacity) * 255
    colours    3 x u8  f_dc * (0.15 * 255) + 127.5
    scales     3 x u8  (log-scale + 10) * 16
    rotations  versions 3-4: u32 "smallest three" (2-bit index of the largest |component|, then the
               other three as sign + 9-bit magnitude over [0, 1/sqrt 2]); versions 1-2: 3 x u8 x y z
               as (q + 1) * 127.5 with w >= 0 derived
    sh         per Gaussian, per coefficient (degree 1 first), r g b: u8 round(x * 128) + 128

Versions 1-3 are one gzip stream: a 16-byte little-endian header

    u32 magic 0x5053474e ("NGSP")  u32 version  u32 numPoints  u8 shDegree  u8 fractionalBits
    u8 flags (0x1 antialiased)     u8 reserved

then the arrays. Version 4 starts with a plain (uncompressed) 32-byte header

    u32 magic  u32 version (4)  u32 numPoints  u8 shDegree  u8 fractionalBits
    u8 flags (0x1 antialiased, 0x2 extension records follow)  u8 numStreams  u32 tocByteOffset
    u8 reserved[12]

then extension records (u32 type, u32 byteLength, payload) up to tocByteOffset, a table of contents
of numStreams x (u64 compressedSize, u64 uncompressedSize), and the arrays above, each its own zstd
frame, in that order (an empty array, the SH at degree 0, has no stream). Of the extensions only
SPZ_ADOBE_coordinate_system (0xadbe0003, u32 axes code) changes how the data reads: the axis-flip
systems are converted here; the rotated ones (a 90-degree turn, SH rotated) are refused. Others are
skipped. SH degree 4 (version 4 allows it) is refused: photoreg models hold degrees 0-3.

SPZ's axes are RUB (x right, y up, z back); the INRIA PLY / COLMAP frame photoreg works in is RDF, so
y and z are negated on the way in and out (positions, quaternion y z, and the SH coefficients that are
odd in y and z), as Niantic's library and splat-transform do.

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

__all__ = ["read_spz", "write_spz", "SPZ_MAGIC", "SPZ_WRITE_VERSION", "rdf_rub_sh_signs"]

SPZ_MAGIC = 0x5053474E
SPZ_WRITE_VERSION = 4  # what write_spz writes by default: splat-transform 2.x's and Niantic's default
_HEADER = struct.Struct("<IIIBBBB")
_HEADER_V4 = struct.Struct("<IIIBBBBI12s")  # 32 bytes
_EXT_COORDINATE_SYSTEM = 0xADBE0003
# SPZ_ADOBE_coordinate_system codes (Niantic/Adobe's CoordinateSystem enum): the axis-flip family,
# each as the sign of x, y, z relative to RDF (photoreg's frame). 0 UNSPECIFIED stores data as given.
_COORDINATE_SYSTEMS = {0: "UNSPECIFIED", 1: "LDB", 2: "RDB", 3: "LUB", 4: "RUB", 5: "LDF", 6: "RDF", 7: "LUF",
                       8: "RUF", 9: "LBD", 10: "RBD", 11: "LBU", 12: "RBU", 13: "LFD", 14: "RFD", 15: "LFU",
                       16: "RFU"}
_ZSTD_LEVEL = 12  # Niantic's library's level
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


# Which of x, y, z each 3DGS real-SH basis function (degrees 1..3) is odd in.
_SH_ODD = [(0, 1, 0), (0, 0, 1), (1, 0, 0),
           (1, 1, 0), (0, 1, 1), (0, 0, 0), (1, 0, 1), (0, 0, 0),
           (0, 1, 0), (1, 1, 1), (0, 1, 0), (0, 0, 1), (1, 0, 0), (0, 0, 1), (1, 0, 0)]


def _axis_signs(name: str) -> np.ndarray:
    """Signs taking coordinates in the axis-flip system `name` (e.g. "RUB") to RDF."""
    return np.array([1.0 if name[0] == "R" else -1.0, 1.0 if name[1] == "D" else -1.0,
                     1.0 if name[2] == "F" else -1.0])


def _flip_signs(s: np.ndarray, k_rest: int):
    """(quaternion xyz signs, SH signs) of the axis flip diag(s): R -> F R F, q -> (w, x sy sz, y sx sz, z sx sy)."""
    q = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]])
    sh = np.array([np.prod([s[a] for a in range(3) if odd[a]]) for odd in _SH_ODD[:k_rest]], dtype=np.float64)
    return q, sh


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


def write_spz(model: GaussianModel, path, version: int = SPZ_WRITE_VERSION) -> None:
    """Write `model` as an .spz file, atomically: version 4 (zstd streams, the default) or 3 (gzip)."""
    if version not in (3, 4):
        raise ValueError(f"photoreg writes .spz versions 3 and 4, not {version}")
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
    arrays = [positions.tobytes(), alphas.tobytes(), colors.tobytes(), scales.tobytes(), rotations.tobytes(),
              sh.tobytes()]
    if version == 3:
        header = _HEADER.pack(SPZ_MAGIC, 3, n, model.sh_degree, bits, 0, 0)
        blob = gzip.compress(b"".join([header, *arrays]), compresslevel=6, mtime=0)
    else:
        zstd = _zstd(path)
        streams = [a for a in arrays if a]  # empty arrays (SH at degree 0) have no stream
        cctx = zstd.ZstdCompressor(level=_ZSTD_LEVEL, write_content_size=True)
        packed = [cctx.compress(a) for a in streams]
        header = _HEADER_V4.pack(SPZ_MAGIC, 4, n, model.sh_degree, bits, 0, len(streams), _HEADER_V4.size, bytes(12))
        toc = b"".join(struct.pack("<QQ", len(c), len(a)) for c, a in zip(packed, streams))
        blob = b"".join([header, toc, *packed])
    with atomic_write(path) as fh:
        fh.write(blob)


def _zstd(path):
    try:
        import zstandard
    except ImportError:
        raise InputError(path, ".spz version 4 needs the zstandard package (pip install zstandard)") from None
    return zstandard


def _inflate(path, data: bytes, limit: int) -> bytes:
    """Gunzip at most `limit` bytes (guards against a header that claims too much)."""
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    try:
        out = d.decompress(data, limit)
    except zlib.error as e:
        raise InputError(path, f"corrupt .spz file: the gzip stream does not decompress ({e})") from None
    return out


def read_spz(path) -> GaussianModel:
    """Read an .spz file, versions 1-4 (see the module docstring for the layout and precision)."""
    data = read_bytes(path, ".spz")
    signs = np.array([1.0, -1.0, -1.0])  # RUB -> RDF
    if data[:4] == b"NGSP":
        version, n, degree, bits, arrays, signs = _read_ngsp(path, data)
    elif data[:2] == b"\x1f\x8b":
        version, n, degree, bits, arrays = _read_gzip(path, data)
    else:
        raise InputError(path, "not an .spz file (it is neither gzip-compressed nor an NGSP container)")
    return _decode(version, n, degree, bits, arrays, signs)


def _sizes(path, version: int, n: int, degree: int):
    if degree > 3:
        raise InputError(path, f"SH degree {degree} in the .spz header: photoreg reads degrees 0-3"
                         + (" (drop degree 4 with splat-transform's --filter-bands 3)" if degree == 4 else ""))
    k_rest = (degree + 1) ** 2 - 1
    pos_bytes = 6 if version == 1 else 9
    rot_bytes = 4 if version >= 3 else 3
    return [("positions", n * pos_bytes), ("alphas", n), ("colours", n * 3), ("scales", n * 3),
            ("rotations", n * rot_bytes), ("sh", n * k_rest * 3)]


def _read_gzip(path, data: bytes):
    head = _inflate(path, data, _HEADER.size)
    if len(head) < _HEADER.size:
        raise InputError(path, "truncated .spz file: the header is incomplete")
    magic, version, n, degree, bits, flags, _reserved = _HEADER.unpack(head)
    if magic != SPZ_MAGIC:
        raise InputError(path, f"not an .spz file: bad magic 0x{magic:08x} (expected 0x{SPZ_MAGIC:08x})")
    if version not in (1, 2, 3):
        raise InputError(path, f"unsupported SPZ version {version} in a gzip .spz (versions 1-3 are gzip, "
                               "4 an NGSP container)")
    sizes = _sizes(path, version, n, degree)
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
    return version, n, degree, bits, arrays


def _read_ngsp(path, data: bytes):
    if len(data) < _HEADER_V4.size:
        raise InputError(path, "truncated .spz file: the 32-byte version 4 header is incomplete")
    magic, version, n, degree, bits, flags, n_streams, toc_at, _reserved = _HEADER_V4.unpack_from(data)
    if version != 4:
        raise InputError(path, f"unsupported SPZ version {version} in an NGSP container (photoreg reads 1-4)")
    if not _HEADER_V4.size <= toc_at <= len(data):
        raise InputError(path, f"corrupt .spz file: table of contents at byte {toc_at} (file has {len(data)})")
    if bits > 23:
        raise InputError(path, f"corrupt .spz file: {bits} fractional bits for 24-bit positions")
    signs = np.array([1.0, -1.0, -1.0])
    if flags & 0x2:
        signs = _extensions(path, data[_HEADER_V4.size:toc_at], signs)
    sizes = [(name, size) for name, size in _sizes(path, version, n, degree) if size]
    if n_streams != len(sizes):
        raise InputError(path, f"corrupt .spz file: {n_streams} streams for {n} Gaussians of SH degree {degree} "
                               f"(expected {len(sizes)})")
    toc_end = toc_at + 16 * n_streams
    if toc_end > len(data):
        raise InputError(path, "truncated .spz file: the table of contents is incomplete")
    zstd = _zstd(path)
    dctx = zstd.ZstdDecompressor()
    arrays = {name: np.zeros(0, np.uint8) for name, _ in _sizes(path, version, n, degree)}
    off = toc_end
    for i, (name, size) in enumerate(sizes):
        csize, usize = struct.unpack_from("<QQ", data, toc_at + 16 * i)
        if usize != size:
            raise InputError(path, f"corrupt .spz file: the {name} stream holds {usize} bytes, {n} Gaussians "
                                   f"need {size}")
        if off + csize > len(data):
            raise InputError(path, f"truncated .spz file: the {name} stream ends past the end of the file")
        try:
            raw = dctx.decompress(data[off:off + csize], max_output_size=size)
        except zstd.ZstdError as e:
            raise InputError(path, f"corrupt .spz file: the {name} stream does not decompress ({e})") from None
        if len(raw) != size:
            raise InputError(path, f"corrupt .spz file: the {name} stream decompresses to {len(raw)} bytes, "
                                   f"expected {size}")
        arrays[name] = np.frombuffer(raw, dtype=np.uint8)
        off += csize
    return version, n, degree, bits, arrays, signs


def _extensions(path, zone: bytes, signs):
    """Walk the version 4 extension records; returns the axis signs to RDF (coordinate-system extension)."""
    off = 0
    while off + 8 <= len(zone):
        kind, length = struct.unpack_from("<II", zone, off)
        if off + 8 + length > len(zone):
            raise InputError(path, f"corrupt .spz file: extension record 0x{kind:08x} runs past the header zone")
        if kind == _EXT_COORDINATE_SYSTEM and length >= 4:
            code = struct.unpack_from("<I", zone, off + 8)[0]
            name = _COORDINATE_SYSTEMS.get(code)
            if name is None:
                raise InputError(path, f"unknown coordinate system code {code} in the .spz coordinate-system extension")
            if name == "UNSPECIFIED":
                signs = np.ones(3)  # stored without conversion: taken as photoreg's own frame
            elif code <= 8:
                signs = _axis_signs(name)
            else:
                raise InputError(path, f"the .spz stores its data in the rotated coordinate system {name} "
                                       "(SPZ_ADOBE_coordinate_system), which photoreg does not convert; re-save it "
                                       "in RUB (e.g. with splat-transform)")
        off += 8 + length
    return signs


def _decode(version, n, degree, bits, arrays, signs) -> GaussianModel:
    k_rest = (degree + 1) ** 2 - 1
    qs, shs = _flip_signs(signs, k_rest)
    if version == 1:
        means = np.frombuffer(arrays["positions"].tobytes(), dtype="<f2").reshape(n, 3).astype(np.float64)
    else:
        p = arrays["positions"].reshape(n, 3, 3).astype(np.int32)
        fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
        fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
        means = fixed.astype(np.float64) / float(1 << bits)
    means = means * signs
    opacity = alpha_to_logit(arrays["alphas"].astype(np.float64) / 255.0)
    dc = (arrays["colours"].reshape(n, 3).astype(np.float64) / 255.0 - 0.5) / _COLOR_SCALE
    log_scales = arrays["scales"].reshape(n, 3).astype(np.float64) / 16.0 - 10.0
    if version >= 3:
        xyzw = _unpack_smallest_three(np.frombuffer(arrays["rotations"].tobytes(), dtype="<u4"))
    else:
        xyz = arrays["rotations"].reshape(n, 3).astype(np.float64) / 127.5 - 1.0
        w = np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(axis=1)))
        xyzw = np.concatenate([xyz, w[:, None]], axis=1)
    xyzw = xyzw * np.array([*qs, 1.0])
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    sh = np.zeros((n, k_rest + 1, 3))
    sh[:, 0] = dc
    if k_rest:
        rest = (arrays["sh"].reshape(n, k_rest, 3).astype(np.float64) - 128.0) / 128.0
        sh[:, 1:] = rest * shs[None, :, None]
    return make_model(means, wxyz, log_scales, opacity, sh)


def _sections(sizes, available: int):
    for name, size in sizes:
        if available < size:
            yield name, size
            return
        available -= size
