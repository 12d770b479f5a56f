"""Read and write 3D Gaussian Splatting models in the standard (INRIA) PLY layout.

Vertex properties, in the order photoreg writes them (float32):

    x y z  nx ny nz  f_dc_0..2  f_rest_0..(3*(K-1)-1)  opacity  scale_0..2  rot_0..3  [extras...]

K = (degree+1)^2 SH coefficients per colour channel; f_rest is channel-major (all red
coefficients of degree >= 1 first, then green, then blue).  Opacity is a logit, scales are
log standard deviations, rot is a w x y z quaternion.

The reader accepts ascii, binary_little_endian and binary_big_endian files, every PLY scalar
type for every property, comments/obj_info lines, and other elements before or after the vertex
element.  Properties the model does not interpret (nx ny nz included) are kept in
``model.extras`` with their original numeric type, in file order.  Every problem with a file is
reported as :class:`photoreg.errors.InputError`.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..model import GaussianModel, num_sh_coeffs
from .safe import atomic_write

__all__ = ["read_ply", "write_ply", "read_ply_vertices", "atomic_write"]

# PLY scalar type names (both the original and the sized aliases) -> numpy kind + size.
_PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
# numpy kind+size -> the PLY name photoreg writes.
_PLY_NAMES: dict[str, str] = {
    "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
    "i4": "int", "u4": "uint", "f4": "float", "f8": "double",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}

_MAX_HEADER_BYTES = 16 * 1024 * 1024
_SH_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest fields -> SH degree
_F_REST = re.compile(r"f_rest_(0|[1-9][0-9]*)")
_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
_STANDARD_NON_EXTRA = set(_REQUIRED)  # plus every f_rest_i
_QUAT_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# header
# --------------------------------------------------------------------------------------------
@dataclass
class _Property:
    name: str
    kind: str | None  # numpy kind+size for a scalar property, None for a list
    list_types: tuple[str, str] | None = None  # (count kind, item kind) for a list property


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property] = field(default_factory=list)

    def has_lists(self) -> bool:
        return any(p.kind is None for p in self.properties)

    def dtype(self, byteorder: str) -> np.dtype:
        return np.dtype([(p.name, byteorder + p.kind) for p in self.properties])


@dataclass
class _Header:
    format: str
    elements: list[_Element]
    length: int  # bytes, end_header line included


def _parse_header(f, path) -> _Header:
    first = f.readline(64)
    if first.rstrip(b"\r\n") != b"ply":
        raise InputError(path, "not a PLY file (it does not start with a 'ply' line)")
    length = len(first)
    fmt = None
    elements: list[_Element] = []
    lineno = 1
    while True:
        raw = f.readline(_MAX_HEADER_BYTES)
        lineno += 1
        length += len(raw)
        if not raw:
            raise InputError(path, "malformed PLY header: the file ends before 'end_header'")
        if length > _MAX_HEADER_BYTES:
            raise InputError(path, f"malformed PLY header: no 'end_header' in the first "
                                   f"{_MAX_HEADER_BYTES} bytes")
        line = raw.decode("latin-1").strip()
        words = line.split()
        if not words:
            continue
        key = words[0]

        def bad(why: str):
            shown = line if len(line) <= 80 else line[:77] + "..."
            return InputError(path, f"malformed PLY header line {lineno} ({shown!r}): {why}")

        if key in ("comment", "obj_info"):
            continue
        if key == "end_header":
            break
        if key == "format":
            if fmt is not None:
                raise bad("a second 'format' line")
            if len(words) != 3:
                raise bad("expected 'format <ascii|binary_little_endian|binary_big_endian> 1.0'")
            if words[1] not in _FORMATS:
                raise InputError(path, f"unknown PLY format {words[1]!r} (expected ascii, "
                                       f"binary_little_endian or binary_big_endian)")
            if words[2] not in ("1.0", "1"):
                raise InputError(path, f"unsupported PLY version {words[2]!r} (expected 1.0)")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3:
                raise bad("expected 'element <name> <count>'")
            try:
                count = int(words[2])
            except ValueError:
                raise bad(f"element count {words[2]!r} is not an integer") from None
            if count < 0:
                raise bad("negative element count")
            elements.append(_Element(words[1], count))
        elif key == "property":
            if not elements:
                raise bad("a property before any element")
            elem = elements[-1]
            if len(words) >= 2 and words[1] == "list":
                if len(words) != 5:
                    raise bad("expected 'property list <count type> <item type> <name>'")
                ct, it, name = words[2], words[3], words[4]
                for t in (ct, it):
                    if t not in _PLY_TYPES:
                        raise bad(f"unknown property type {t!r}")
                if _PLY_TYPES[ct][0] == "f":
                    raise bad(f"list count type {ct!r} is not an integer type")
                prop = _Property(name, None, (_PLY_TYPES[ct], _PLY_TYPES[it]))
            else:
                if len(words) != 3:
                    raise bad("expected 'property <type> <name>'")
                if words[1] not in _PLY_TYPES:
                    raise bad(f"unknown property type {words[1]!r}")
                prop = _Property(words[2], _PLY_TYPES[words[1]])
            if any(p.name == prop.name for p in elem.properties):
                raise InputError(path, f"duplicated property {prop.name!r} in element "
                                       f"{elem.name!r}")
            elem.properties.append(prop)
        else:
            raise bad(f"unknown keyword {key!r}")
    if fmt is None:
        raise InputError(path, "malformed PLY header: no 'format' line")
    return _Header(fmt, elements, length)


# --------------------------------------------------------------------------------------------
# body
# --------------------------------------------------------------------------------------------
class _Columns:
    """Access to the vertex table, whatever layout it was read into."""

    def __init__(self, names: list[str], *, matrix: np.ndarray | None = None,
                 table: np.ndarray | None = None, kinds: list[str] | None = None):
        self.names = names
        self.index = {n: i for i, n in enumerate(names)}
        self.matrix = matrix  # (N, P) homogeneous array (binary, one type) or float64 (ascii)
        self.table = table  # structured (N,) array (binary, mixed types)
        self.kinds = kinds  # declared kind of each column (used for ascii)

    def fill(self, out: np.ndarray, names: list[str]) -> np.ndarray:
        """Copy the named columns into `out` (N, ...) whose trailing axes flatten to len(names).

        `out` may be a strided view (e.g. a transposed slice of the SH array); values are cast
        to its type.  Consecutive columns of a homogeneous table are copied as one block.
        """
        n = out.shape[0]
        tail = out.shape[1:]
        with np.errstate(over="ignore", invalid="ignore"):
            if self.matrix is not None:
                idx = [self.index[nm] for nm in names]
                a = idx[0]
                if idx == list(range(a, a + len(idx))):
                    src = self.matrix[:, a:a + len(idx)]
                else:
                    src = self.matrix[:, idx]
                out[...] = src.reshape((n, *tail))
            else:
                for j, nm in enumerate(names):
                    out[(slice(None), *np.unravel_index(j, tail))] = self.table[nm]
        return out

    def float32(self, names: list[str]) -> np.ndarray:
        """(N, len(names)) fresh native float32 array."""
        return self.fill(np.empty((self.rows, len(names)), dtype=np.float32), names)

    @property
    def rows(self) -> int:
        return len(self.matrix) if self.matrix is not None else len(self.table)

    def native(self, name: str) -> np.ndarray:
        """One column as a fresh 1-D array with its declared type, native byte order."""
        i = self.index[name]
        if self.table is not None:
            col = self.table[name]
        else:
            col = self.matrix[:, i]
        kind = self.kinds[i]
        return np.array(col, dtype=np.dtype(kind).newbyteorder("="), copy=True)


def _file_size(f) -> int | None:
    try:
        return os.fstat(f.fileno()).st_size
    except (OSError, AttributeError, io.UnsupportedOperation):
        return None


def _read_exact_into(f, buf: memoryview) -> int:
    got = 0
    while got < len(buf):
        n = f.readinto(buf[got:])
        if not n:
            break
        got += n
    return got


_CHUNK_BYTES = 32 << 20  # binary vertex data is read (and written) in blocks of about this size


def _binary_vertices(f, path, header: _Header, vi: int) -> _Columns:
    """The whole vertex table in one array (for read_ply_vertices; read_ply reads in chunks)."""
    names, n, chunks = _binary_chunks(f, path, header, vi, rows_per_chunk=None)
    parts = list(chunks)
    return parts[0][1] if parts else None


def _binary_chunks(f, path, header: _Header, vi: int, rows_per_chunk: int | None = 0):
    """(names, count, iterator of (first row, _Columns)) over the binary vertex table.

    Sizes are checked against the file before anything is allocated; the iterator checks the
    data after the vertex table (header/body mismatch) once the last chunk is read.
    rows_per_chunk: None for one chunk, 0 for blocks of about _CHUNK_BYTES.
    """
    order = _FORMATS[header.format]
    size = _file_size(f)
    pos = header.length
    for elem in header.elements[:vi]:  # skip what precedes the vertex element
        if elem.count == 0:
            continue
        if elem.has_lists():
            lst = next(p.name for p in elem.properties if p.kind is None)
            raise InputError(path, f"cannot read a binary PLY whose element {elem.name!r} "
                                   f"(with list property {lst!r}) precedes the vertex element")
        nbytes = elem.count * elem.dtype(order).itemsize
        if size is not None and size - pos < nbytes:
            raise InputError(path, f"truncated PLY: element {elem.name!r} needs {nbytes} bytes, "
                                   f"found {max(size - pos, 0)}")
        pos += nbytes
    try:
        f.seek(pos)
    except OSError as e:
        raise InputError(path, f"cannot seek to the vertex data: {e.strerror or e}") from None

    vert = header.elements[vi]
    dt = vert.dtype(order)
    n = vert.count
    nbytes = n * dt.itemsize
    if size is not None and size - pos < nbytes:
        raise InputError(path, f"truncated PLY: vertex data needs {nbytes} bytes ({n} vertices x "
                               f"{dt.itemsize} bytes), found {max(size - pos, 0)}")
    names = [p.name for p in vert.properties]
    kinds = [p.kind for p in vert.properties]
    if rows_per_chunk is None:
        rows = max(n, 1)
    else:
        rows = rows_per_chunk or max(1, _CHUNK_BYTES // max(dt.itemsize, 1))

    def chunks():
        done = 0
        while done < n or (n == 0 and rows_per_chunk is None and done == 0):
            m = min(rows, n - done)
            if len(set(kinds)) == 1:  # the usual case: every property float32 -> one (m, P) matrix
                arr = np.empty((m, len(names)), dtype=order + kinds[0])
                target = dict(matrix=arr)
            else:
                arr = np.empty(m, dtype=dt)
                target = dict(table=arr)
            got = _read_exact_into(f, memoryview(arr.reshape(-1).view(np.uint8)))
            if got < m * dt.itemsize:
                raise InputError(path, f"truncated PLY: vertex data needs {nbytes} bytes ({n} vertices x "
                                       f"{dt.itemsize} bytes), found {done * dt.itemsize + got}")
            yield done, _Columns(names, kinds=kinds, **target)
            done += m
            if n == 0:
                break
        _check_binary_tail(path, f, header, vi, order, size, pos + nbytes)

    return names, n, chunks()


_MAX_TAIL_ROWS = 200_000


def _list_element_size(path, f, elem: _Element, order: str, available: int) -> int:
    """Bytes taken by a binary element with list properties (walked row by row)."""
    data = f.read(available)
    pos = 0
    for _ in range(elem.count):
        for p in elem.properties:
            if p.kind is not None:
                pos += np.dtype(p.kind).itemsize
                continue
            ct, it = np.dtype(order + p.list_types[0]), np.dtype(order + p.list_types[1])
            if pos + ct.itemsize > len(data):
                pos = len(data) + 1
                break
            n = int(np.frombuffer(data, ct, 1, pos)[0])
            if n < 0:
                raise InputError(path, f"element {elem.name!r}: negative list length {n}")
            pos += ct.itemsize + n * it.itemsize
        if pos > len(data):
            raise InputError(path, f"truncated PLY: element {elem.name!r} needs more than the "
                                   f"{available} bytes left after the vertex data")
    return pos


def _check_binary_tail(path, f, header: _Header, vi: int, order: str, size: int | None, end: int) -> None:
    """Header/body mismatch: the body must end where the declared elements end.

    Elements after the vertex element with list properties are walked row by row (not checked
    beyond _MAX_TAIL_ROWS rows). More data than declared means the header's counts or property
    types do not describe the body (e.g. an edited vertex count).
    """
    if size is None:
        return
    rest = header.elements[vi + 1:]
    expected = end
    for i, e in enumerate(rest):
        if e.has_lists() and e.count:
            if sum(x.count for x in rest[i:]) > _MAX_TAIL_ROWS:
                return  # too many rows to walk: not checked
            f.seek(expected)
            expected += _list_element_size(path, f, e, order, size - expected)
        else:
            expected += e.count * e.dtype(order).itemsize
    if size > expected:
        raise InputError(path, f"header/body mismatch: the declared elements end at byte {expected} but "
                               f"the file has {size} bytes ({size - expected} more; wrong vertex count "
                               f"or property types in the header?)")
    if size < expected:
        after = rest[0].name if rest else "vertex"
        raise InputError(path, f"truncated PLY: the elements after the vertex data ({after!r}...) need "
                               f"{expected - end} bytes, found {size - end}")


_LOADTXT_ERR = re.compile(r"at row (\d+), column (\d+)")


def _ascii_vertices(f, path, header: _Header, vi: int) -> _Columns:
    vert = header.elements[vi]
    names = [p.name for p in vert.properties]
    kinds = [p.kind for p in vert.properties]
    n = vert.count
    skip = sum(e.count for e in header.elements[:vi])
    text = f.read().decode("latin-1")
    if n == 0:
        _check_ascii_tail(path, header, vi, text, skip)
        return _Columns(names, matrix=np.zeros((0, len(names))), kinds=kinds)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, comments=None,
                              skiprows=skip, max_rows=n)
    except ValueError as e:
        msg = str(e).split(";")[0].strip().rstrip(".")
        m = _LOADTXT_ERR.search(msg)
        if m and msg.startswith("could not convert"):
            row, col = int(m.group(1)), int(m.group(2))
            token = msg.split("'")[1] if msg.count("'") >= 2 else "?"
            prop = names[col - 1] if 1 <= col <= len(names) else f"column {col}"
            msg = f"vertex {row}, property {prop!r}: {token!r} is not a number"
        raise InputError(path, f"bad ascii vertex data: {msg}") from None
    if data.shape[0] == n:
        _check_ascii_tail(path, header, vi, text, skip + n)
    del text
    if data.shape[0] < n:
        raise InputError(path, f"truncated PLY: expected {n} ascii vertex rows, found "
                               f"{data.shape[0]}")
    if data.shape[1] != len(names):
        raise InputError(path, f"bad ascii vertex data: rows have {data.shape[1]} values, the "
                               f"header declares {len(names)} vertex properties")
    for j, kind in enumerate(kinds):
        if kind[0] in "iu":
            col = data[:, j]
            info = np.iinfo(np.dtype(kind))
            ok = np.isfinite(col) & (col == np.round(col)) & (col >= info.min) & (col <= info.max)
            if not ok.all():
                row = int(np.flatnonzero(~ok)[0])
                raise InputError(path, f"bad ascii vertex data: vertex {row}, property "
                                       f"{names[j]!r}: {col[row]!r} is not a valid "
                                       f"{_PLY_NAMES[kind]}")
    return _Columns(names, matrix=data, kinds=kinds)


def _check_ascii_tail(path, header: _Header, vi: int, text: str, rows_used: int) -> None:
    """Header/body mismatch: non-empty lines beyond the rows the header declares."""
    declared = sum(e.count for e in header.elements[vi + 1:])
    n = header.elements[vi].count
    extra = sum(1 for ln in text.splitlines()[rows_used - n:] if ln.strip()) - n - declared
    if extra > 0:
        raise InputError(path, f"header/body mismatch: {extra} more ascii data rows than "
                               f"the header declares ({header.elements[vi].count} vertices"
                               + (f" + {declared} rows of later elements" if declared else "") + ")")
    if extra < 0:
        raise InputError(path, f"truncated PLY: {-extra} of the {declared} ascii rows declared after "
                               f"the vertex data are missing")


def _open_for_read(path):
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a PLY file") from None
    except OSError as e:
        raise InputError(path, f"cannot open: {e.strerror or e}") from None


def _vertex_header(f, path) -> tuple[_Header, int]:
    header = _parse_header(f, path)
    vis = [i for i, e in enumerate(header.elements) if e.name == "vertex"]
    if not vis:
        raise InputError(path, "the PLY file has no 'vertex' element")
    if len(vis) > 1:
        raise InputError(path, "the PLY file has more than one 'vertex' element")
    vi = vis[0]
    for p in header.elements[vi].properties:
        if p.kind is None:
            raise InputError(path, f"the vertex element has a list property {p.name!r} "
                                   f"(3DGS vertices have scalar properties only)")
    return header, vi


@contextlib.contextmanager
def _read_errors(path, what: str):
    try:
        yield
    except InputError:
        raise
    except MemoryError:
        raise InputError(path, f"not enough memory to {what}") from None
    except OSError as e:
        raise InputError(path, f"read error: {e.strerror or e}") from None


def _read_vertex_columns(path) -> tuple[_Columns, _Header]:
    with _open_for_read(path) as f, _read_errors(path, "read the vertex data"):
        header, vi = _vertex_header(f, path)
        if header.format == "ascii":
            cols = _ascii_vertices(f, path, header, vi)
        else:
            cols = _binary_vertices(f, path, header, vi)
    return cols, header


def read_ply_vertices(path) -> dict[str, np.ndarray]:
    """Every property of the vertex element of any PLY file, in file order, with its type.

    Useful for point clouds that are not Gaussian models (e.g. SfM points: x y z red green blue).
    """
    cols, _ = _read_vertex_columns(path)
    return {n: cols.native(n) for n in cols.names}


def read_ply(path) -> GaussianModel:
    """Read a 3DGS model from a PLY file (see the module docstring for the layout).

    Binary vertex data is read in blocks of about _CHUNK_BYTES straight into the model's arrays,
    so the peak memory is the model plus one block (not the file's table plus the model).
    """
    with _open_for_read(path) as f, _read_errors(path, "hold the model"):
        header, vi = _vertex_header(f, path)
        if header.format == "ascii":
            cols = _ascii_vertices(f, path, header, vi)
            names, n, chunks = cols.names, cols.rows, iter([(0, cols)])
            del cols
        else:
            names, n, chunks = _binary_chunks(f, path, header, vi)
        return _model_from_chunks(path, names, n, chunks, header.elements[vi])


def _model_from_chunks(path, names: list[str], n: int, chunks, vert: _Element) -> GaussianModel:
    present = set(names)
    missing = [r for r in _REQUIRED if r not in present]
    if missing:
        what = "property" if len(missing) == 1 else "properties"
        raise InputError(path, f"missing required vertex {what}: {', '.join(missing)}")
    rest = {int(m.group(1)): n for n in names if (m := _F_REST.fullmatch(n))}
    if len(rest) not in _SH_REST_COUNTS:
        raise InputError(path, f"{len(rest)} f_rest properties do not match an SH degree "
                               f"(expected 0, 9, 24 or 45)")
    gaps = [i for i in range(len(rest)) if i not in rest]
    if gaps:
        raise InputError(path, f"f_rest properties are not numbered f_rest_0..f_rest_"
                               f"{len(rest) - 1}: f_rest_{gaps[0]} is missing")
    degree = _SH_REST_COUNTS[len(rest)]
    k = num_sh_coeffs(degree)
    standard = _STANDARD_NON_EXTRA | set(rest.values())
    kinds = {p.name: p.kind for p in vert.properties}

    means = np.empty((n, 3), dtype=np.float32)
    sh = np.empty((n, k, 3), dtype=np.float32)
    opacity = np.empty(n, dtype=np.float32)
    log_scales = np.empty((n, 3), dtype=np.float32)
    quats = np.empty((n, 4), dtype=np.float32)
    extras = {nm: np.empty(n, dtype=np.dtype(kinds[nm]).newbyteorder("=")) for nm in names if nm not in standard}
    dc = [f"f_dc_{c}" for c in range(3)]
    f_rest = [f"f_rest_{i}" for i in range(3 * (k - 1))]
    for start, cols in chunks:
        sl = slice(start, start + cols.rows)
        cols.fill(means[sl], ["x", "y", "z"])
        cols.fill(sh[sl, 0, :], dc)
        if k > 1:  # f_rest is channel-major: f_rest[c * (k-1) + j - 1] -> sh[:, j, c]
            cols.fill(sh[sl, 1:, :].transpose(0, 2, 1), f_rest)
        cols.fill(opacity[sl].reshape(-1, 1), ["opacity"])
        cols.fill(log_scales[sl], ["scale_0", "scale_1", "scale_2"])
        _normalise_quats(cols.fill(quats[sl], ["rot_0", "rot_1", "rot_2", "rot_3"]))
        for nm, arr in extras.items():
            arr[sl] = cols.native(nm)
        del cols
    return GaussianModel(
        means=torch.from_numpy(means),
        quats=torch.from_numpy(quats),
        log_scales=torch.from_numpy(log_scales),
        opacity_logits=torch.from_numpy(opacity),
        sh=torch.from_numpy(sh),
        extras=extras,
    )


def _normalise_quats(q: np.ndarray) -> np.ndarray:
    """Normalise in place the rows whose norm is off 1 by more than 1e-6.

    Zero-norm and non-finite rows are left as they are (validation reports them).
    """
    if len(q) == 0:
        return q
    norm = np.sqrt(np.einsum("ij,ij->i", q, q, dtype=np.float64))
    fix = np.isfinite(norm) & (norm > 0) & (np.abs(norm - 1.0) > _QUAT_TOL)
    if fix.any():
        q[fix] = (q[fix].astype(np.float64) / norm[fix, None]).astype(np.float32)
    return q


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def _to_numpy32(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float32).contiguous().numpy()


def _extra_kind(path, name: str, arr: np.ndarray, n: int) -> tuple[str, np.ndarray]:
    """The PLY kind an extra is written with, and the array converted to it."""
    arr = np.asarray(arr)
    if arr.shape != (n,):
        raise InputError(path, f"extra property {name!r} has shape {arr.shape}; a PLY vertex "
                               f"property needs exactly one value per Gaussian ({n},)")
    if not name or any(ch.isspace() for ch in name) or not name.isprintable():
        raise InputError(path, f"extra property name {name!r} cannot be written to a PLY header")
    if arr.dtype == np.bool_:
        return "u1", arr.astype(np.uint8)
    if arr.dtype.kind == "f" and arr.dtype.itemsize == 2:
        return "f4", arr.astype(np.float32)
    if arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
        small = np.dtype(arr.dtype.kind + "4")
        info = np.iinfo(small)
        if len(arr) and (arr.min() < info.min or arr.max() > info.max):
            raise InputError(path, f"extra property {name!r} ({arr.dtype}) has values outside "
                                   f"the 32-bit range PLY can store")
        return small.str[1:], arr.astype(small)
    kind = arr.dtype.kind + str(arr.dtype.itemsize)
    if kind not in _PLY_NAMES:
        raise InputError(path, f"extra property {name!r} has type {arr.dtype}, which PLY "
                               f"cannot store")
    return kind, arr


def write_ply(model: GaussianModel, path) -> None:
    """Write `model` as a binary little-endian INRIA 3DGS PLY, atomically.

    Standard fields are float32 in INRIA order; nx ny nz come from model.extras when present
    (with their own type) and are zeros otherwise; other extras follow rot_3 with their type.
    """
    n = len(model)
    k = model.sh.shape[1]
    means = _to_numpy32(model.means)
    sh = _to_numpy32(model.sh)
    columns: list[tuple[str, str, np.ndarray]] = []  # (name, kind, (N,) or (N, m) values)
    zeros = None
    for name in ("nx", "ny", "nz"):
        if name in model.extras:
            kind, arr = _extra_kind(path, name, model.extras[name], n)
            columns.append((name, kind, arr))
        else:
            if zeros is None:
                zeros = np.zeros(n, dtype=np.float32)
            columns.append((name, "f4", zeros))
    layout = [(["x", "y", "z"], means)]
    layout.append((["nx", "ny", "nz"], None))
    layout.append(([f"f_dc_{c}" for c in range(3)], sh[:, 0, :]))
    rest = sh[:, 1:, :].transpose(0, 2, 1)  # channel-major (a view; flattened chunk by chunk)
    layout.append(([f"f_rest_{i}" for i in range(3 * (k - 1))], rest))
    layout.append((["opacity"], _to_numpy32(model.opacity_logits).reshape(n, 1)))
    layout.append(([f"scale_{i}" for i in range(3)], _to_numpy32(model.log_scales)))
    layout.append(([f"rot_{i}" for i in range(4)], _to_numpy32(model.quats)))
    standard = {nm for names, _ in layout for nm in names}

    fields: list[tuple[str, str]] = []
    blocks: list[tuple[list[str], str, np.ndarray]] = []
    for names, values in layout:
        if values is None:
            for name, kind, arr in columns:
                fields.append((name, kind))
                blocks.append(([name], kind, arr.reshape(n, 1)))
        else:
            fields += [(nm, "f4") for nm in names]
            blocks.append((names, "f4", values))
    for name, arr in model.extras.items():
        if name in ("nx", "ny", "nz"):
            continue
        if name in standard or name in _STANDARD_NON_EXTRA or _F_REST.fullmatch(name):
            raise InputError(path, f"extra property {name!r} clashes with a standard 3DGS field")
        kind, arr = _extra_kind(path, name, arr, n)
        fields.append((name, kind))
        blocks.append(([name], kind, arr.reshape(n, 1)))

    header = ["ply", "format binary_little_endian 1.0", "comment written by photoreg",
              f"element vertex {n}"]
    header += [f"property {_PLY_NAMES[kind]} {name}" for name, kind in fields]
    header.append("end_header")
    header_bytes = ("\n".join(header) + "\n").encode("ascii")

    kinds = {kind for _, kind in fields}
    row_dtype = np.dtype([(nm, "<" + kind) for nm, kind in fields])
    rows = max(1, _CHUNK_BYTES // row_dtype.itemsize)  # the body is assembled and written in chunks
    with atomic_write(path) as fh:
        fh.write(header_bytes)
        for start in range(0, n, rows):
            sl = slice(start, min(n, start + rows))
            m = sl.stop - sl.start
            if kinds == {"f4"}:  # one (m, P) float32 matrix, filled block by block
                body = np.empty((m, len(fields)), dtype="<f4")
                j = 0
                for names, _, values in blocks:
                    body[:, j:j + len(names)] = values[sl].reshape(m, len(names))
                    j += len(names)
            else:
                body = np.empty(m, dtype=row_dtype)
                for names, _, values in blocks:
                    part = values[sl].reshape(m, len(names))
                    for i, nm in enumerate(names):
                        body[nm] = part[:, i]
            fh.write(memoryview(body.reshape(-1).view(np.uint8)))
