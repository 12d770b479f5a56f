"""Fuzz: mutated PLY models, camera files and transform JSON through `photoreg info`, `register`
and `transform`, in-process (``photoreg.cli.main``), seeded so every run feeds the same files.

Every mutant is judged by an oracle that does not use photoreg's readers: PLY files are parsed with
plyfile plus an exact size check (header + declared elements = file size) and the documented
keep/drop rules of ``photoreg.io.validate`` re-implemented here with numpy; camera files and
matrices are checked against the format rules written out below. Then:

* an invalid file must give exit status 2 and a one-line message naming that file, and leave no
  output (the output directory is not even created);
* a valid file must be accepted (info: exit 0; register: exit 0 or 3, the two statuses of a
  registration that ran; transform: exit 0 and a readable output);
* nothing may end in a traceback or an "internal error" (exit 1).

`register` runs its real command path (argument parsing, loading, validation, the SH-degree
note, cameras, writing registration.json) for every mutant. For the accepted mutants the
registration itself is, for all but every ``FULL_REGISTER_EVERY``-th, replaced by a stub that
checks what it is given (finite, non-degenerate Gaussians only: nothing bad is propagated) and
returns a failed result (exit 3): registering hundreds of valid tiny models fully would only
repeat the same numeric path at a cost of seconds each. The others run the real register() with
small renders (64 px, 6 views, one 32-px refinement level).
"""

from __future__ import annotations

import json
import math
import random
import shutil
from pathlib import Path

import numpy as np
import pytest

from photoreg import cli

plyfile = pytest.importorskip("plyfile", reason="plyfile (test-only oracle) is not installed")

SEED = 20240607
N_PLY_MUTANTS = 900
N_CAMERA_MUTANTS = 300
N_MATRIX_MUTANTS = 120
FULL_REGISTER_EVERY = 40

# the documented rules of photoreg.io.validate (re-implemented below, not imported)
HUGE_SCALE, ZERO_SCALE, MAX_LOG_SCALE, MIN_GAUSSIANS = 1e3, 1e-9, 40.0, 10

_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
          "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
          "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
_SAME_SIZE = {"f4": ["int", "uint", "int32", "float32"], "f8": ["double", "float64"],
              "u1": ["char", "uchar", "int8"], "i4": ["float", "uint", "int32"]}


# ------------------------------------------------------------------------------------------
# base files
# ------------------------------------------------------------------------------------------
def _gaussians(rng: np.random.Generator, n: int, degree: int, extras: dict[str, str]) -> np.ndarray:
    k = (degree + 1) ** 2
    names = ["x", "y", "z"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    dt = [(nm, "f4") for nm in names] + list(extras.items())
    arr = np.zeros(n, dtype=dt)
    for i, nm in enumerate("xyz"):
        arr[nm] = rng.normal(0, 1 + i, n)
    for nm in names:
        if nm.startswith("f_"):
            arr[nm] = rng.normal(0, 0.5, n)
    arr["opacity"] = rng.normal(0, 2, n)
    for i in range(3):
        arr[f"scale_{i}"] = rng.normal(-3, 0.4, n)
    for i in range(4):
        arr[f"rot_{i}"] = rng.normal(0, 1, n)
    for nm, kind in extras.items():
        arr[nm] = rng.integers(0, 100, n).astype(kind) if kind[0] in "iu" else rng.normal(0, 1, n)
    return arr


class Ply:
    """A PLY file as editable parts: format, header lines after 'format', body bytes."""

    def __init__(self, fmt: str, lines: list[str], body: bytes):
        self.fmt, self.lines, self.body = fmt, lines, body

    @classmethod
    def from_array(cls, arr: np.ndarray, fmt: str) -> "Ply":
        names = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "i2": "short"}
        lines = ["comment fuzz base", f"element vertex {len(arr)}"]
        lines += [f"property {names[arr.dtype[nm].str[1:]]} {nm}" for nm in arr.dtype.names]
        if fmt == "ascii":
            fmts = ["%d" if arr.dtype[nm].kind in "iu" else "%.9g" for nm in arr.dtype.names]
            body = "".join(" ".join(f % v for f, v in zip(fmts, row)) + "\n" for row in arr.tolist()).encode()
        else:
            order = "<" if fmt == "binary_little_endian" else ">"
            body = arr.astype(arr.dtype.newbyteorder(order)).tobytes()
        return cls(fmt, lines, body)

    def header(self) -> bytes:
        return ("ply\n" + f"format {self.fmt} 1.0\n" + "".join(ln + "\n" for ln in self.lines)
                + "end_header\n").encode("latin-1")

    def bytes(self) -> bytes:
        return self.header() + self.body


def _bases() -> dict[str, Ply]:
    rng = np.random.default_rng(SEED)
    return {
        "le_d1": Ply.from_array(_gaussians(rng, 120, 1, {"nx": "f4", "ny": "f4", "nz": "f4",
                                                         "confidence": "f4"}), "binary_little_endian"),
        "le_d3": Ply.from_array(_gaussians(rng, 60, 3, {}), "binary_little_endian"),
        "be_d0": Ply.from_array(_gaussians(rng, 80, 0, {"label": "u1", "weight": "f8"}), "binary_big_endian"),
        "ascii_d2": Ply.from_array(_gaussians(rng, 40, 2, {"segment": "i4"}), "ascii"),
    }


# ------------------------------------------------------------------------------------------
# PLY oracle
# ------------------------------------------------------------------------------------------
def _header_length(data: bytes) -> int | None:
    i = data.find(b"end_header")
    if i < 0:
        return None
    j = i + len(b"end_header")
    if data[j:j + 1] == b"\n":
        return j + 1
    if data[j:j + 2] == b"\r\n":
        return j + 2
    return None


def _element_bytes(e) -> int:
    lists = [p for p in e.properties if isinstance(p, plyfile.PlyListProperty)]
    if not lists:
        return e.count * e.data.dtype.itemsize
    total = 0
    for p in e.properties:
        if isinstance(p, plyfile.PlyListProperty):
            lengths = np.array([len(v) for v in e.data[p.name]], dtype=np.int64)
            total += e.count * np.dtype(p.len_dtype).itemsize + int(lengths.sum()) * np.dtype(p.val_dtype).itemsize
        else:
            total += e.count * np.dtype(p.val_dtype).itemsize
    return total


def ply_oracle(path: Path) -> tuple[bool, dict | None]:
    """(well-formed 3DGS PLY?, the vertex columns as float32 where it is)."""
    data = path.read_bytes()
    hl = _header_length(data)
    if hl is not None and b"\nobj_info" in data[:hl]:  # plyfile takes obj_info only before the elements
        path = path.with_suffix(".oracle.ply")
        path.write_bytes(data[:hl].replace(b"\nobj_info", b"\ncomment ") + data[hl:])
    try:
        ply = plyfile.PlyData.read(str(path))
    except Exception:
        return False, None
    finally:
        if path.suffix == ".ply" and path.name.endswith(".oracle.ply"):
            path.unlink()
    hl = _header_length(data)
    if hl is None:
        return False, None
    verts = [e for e in ply.elements if e.name == "vertex"]
    if len(verts) != 1:
        return False, None
    if ply.text:
        rows = [ln for ln in data[hl:].splitlines() if ln.strip()]
        if len(rows) != sum(e.count for e in ply.elements):
            return False, None
    elif hl + sum(_element_bytes(e) for e in ply.elements) != len(data):
        return False, None
    v = verts[0]
    names = [p.name for p in v.properties]
    if len(set(names)) != len(names) or any(isinstance(p, plyfile.PlyListProperty) for p in v.properties):
        return False, None
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
    if any(r not in names for r in required):
        return False, None
    rest = [nm for nm in names if nm.startswith("f_rest_")]
    if len(rest) not in (0, 9, 24, 45) or sorted(rest) != sorted(f"f_rest_{i}" for i in range(len(rest))):
        return False, None
    with np.errstate(all="ignore"):
        cols = {nm: np.asarray(v.data[nm]).astype(np.float32) for nm in required + rest}
    return True, cols


def usable_for_register(cols: dict) -> bool:
    """The documented drop rules, then: at least MIN_GAUSSIANS left and a non-zero extent."""
    with np.errstate(all="ignore"):
        m = np.stack([cols[c] for c in "xyz"], 1).astype(np.float64)
        q = np.stack([cols[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
        ls = np.stack([cols[f"scale_{i}"] for i in range(3)], 1).astype(np.float64)
        finite = np.ones(len(m), bool)
        for c in cols.values():
            finite &= np.isfinite(c)
        if finite.sum() == 0:
            return False
        lo, hi = np.quantile(m[finite], [0.01, 0.99], axis=0)
        extent = float(np.linalg.norm(hi - lo))
        extent = extent if math.isfinite(extent) else 0.0
        big = ls.max(1)
        bad = ~finite | (np.abs(q).sum(1) == 0) | (big > MAX_LOG_SCALE) | (np.exp(big.astype(np.float32)) == 0)
        if extent > 0:
            bad |= (big > math.log(HUGE_SCALE * extent)) | (big < math.log(ZERO_SCALE * extent))
    return int((~bad).sum()) >= MIN_GAUSSIANS and extent > 0


# ------------------------------------------------------------------------------------------
# PLY mutations (each returns bytes; the oracle, not the operator, decides validity)
# ------------------------------------------------------------------------------------------
def _copy(p: Ply) -> Ply:
    return Ply(p.fmt, list(p.lines), p.body)


def _prop_indices(p: Ply) -> list[int]:
    return [i for i, ln in enumerate(p.lines) if ln.startswith("property ")]


def m_truncate(r, p):
    data = p.bytes()
    return data[: r.randrange(0, len(data))]


def m_append(r, p):
    return p.bytes() + bytes(r.randrange(256) for _ in range(r.randint(1, 64)))


def m_count(r, p):
    q = _copy(p)
    i = next(i for i, ln in enumerate(q.lines) if ln.startswith("element vertex"))
    n = int(q.lines[i].split()[2])
    q.lines[i] = f"element vertex {max(0, n + r.choice([-3, -1, 1, 2, 1000, 10**12, -n]))}"
    return q.bytes()


def m_drop_property(r, p):
    q = _copy(p)
    del q.lines[r.choice(_prop_indices(q))]
    return q.bytes()


def m_dup_property(r, p):
    q = _copy(p)
    i = r.choice(_prop_indices(q))
    q.lines.insert(i + r.choice([0, 1, 2]), q.lines[i])
    return q.bytes()


def m_rename_property(r, p):
    q = _copy(p)
    i = r.choice(_prop_indices(q))
    names = [q.lines[j].split()[-1] for j in _prop_indices(q)]
    new = r.choice(names + ["foo", "f_rest_99", "opacity_", "X", "scale_3", "rot_4", "f_rest_0"])
    q.lines[i] = " ".join(q.lines[i].split()[:-1] + [new])
    return q.bytes()


def m_retype_property(r, p):
    q = _copy(p)
    i = r.choice(_prop_indices(q))
    words = q.lines[i].split()
    kind = _TYPES.get(words[1], "f4")
    new = r.choice(_SAME_SIZE.get(kind, ["float"])) if r.random() < 0.6 else r.choice(list(_TYPES) + ["float16", "list"])
    q.lines[i] = f"property {new} {words[2]}"
    return q.bytes()


def m_format(r, p):
    q = _copy(p)
    q.fmt = r.choice(["binary_little_endian", "binary_big_endian", "ascii", "binary", "BINARY_LITTLE_ENDIAN"])
    return q.bytes()


def m_header_bytes(r, p):
    data = bytearray(p.bytes())
    hl = len(p.header())
    for _ in range(r.randint(1, 3)):
        pos = r.randrange(hl)
        data[pos] = r.choice([r.randrange(32, 127), r.randrange(256), ord(" "), ord("\n"), ord("0") + r.randrange(10)])
    return bytes(data)


def m_header_lines(r, p):
    q = _copy(p)
    op = r.randrange(6)
    if op == 0:
        q.lines.insert(r.randrange(len(q.lines) + 1), r.choice(["comment hello", "obj_info x", "bogus line",
                                                               "element face 0", "property float extra"]))
    elif op == 1 and q.lines:
        del q.lines[r.randrange(len(q.lines))]
    elif op == 2:
        return q.bytes().replace(b"end_header\n", b"end_headr\n", 1)
    elif op == 3:
        return q.bytes()[4:]  # no magic
    elif op == 4:
        q.lines.append("element face 1")
        q.lines.append("property list uchar int vertex_indices")
        return q.bytes() + (b"3 0 1 2\n" if q.fmt == "ascii" else bytes([3]) + np.arange(3, dtype="<i4").tobytes())
    else:
        q.lines.insert(0, "element camera 1")
        q.lines.insert(1, "property float fov")
        extra = b"1.5\n" if q.fmt == "ascii" else np.array([1.5], dtype=("<f4" if q.fmt != "binary_big_endian" else ">f4")).tobytes()
        return q.header() + extra + q.body
    return q.bytes()


def _binary_table(p: Ply) -> np.ndarray:
    order = "<" if p.fmt == "binary_little_endian" else ">"
    dt = np.dtype([(ln.split()[2], order + _TYPES[ln.split()[1]]) for ln in p.lines if ln.startswith("property ")])
    return np.frombuffer(p.body, dtype=dt).copy()


def m_body_bytes(r, p):
    if p.fmt == "ascii":
        text = bytearray(p.body)
        for _ in range(r.randint(1, 4)):
            text[r.randrange(len(text))] = r.choice(b"0123456789.-+eE xn\n")
        return p.header() + bytes(text)
    body = bytearray(p.body)
    for _ in range(r.randint(1, 12)):
        body[r.randrange(len(body))] = r.randrange(256)
    return p.header() + bytes(body)


_SPECIAL = [math.nan, math.inf, -math.inf, 0.0, 1e38, -1e38, 1e-45, 400.0, -400.0, 45.0, -100.0, 1e20]


def m_values(r, p):
    """Special values into random fields of random Gaussians (or of all of them)."""
    if p.fmt == "ascii":
        return m_body_bytes(r, p)
    arr = _binary_table(p)
    fields = [nm for nm in arr.dtype.names if arr.dtype[nm].kind == "f"]
    for _ in range(r.randint(1, 4)):
        nm = r.choice(fields)
        v = r.choice(_SPECIAL)
        if r.random() < 0.25:
            arr[nm] = v
        else:
            idx = [r.randrange(len(arr)) for _ in range(r.randint(1, len(arr)))]
            arr[nm][idx] = v
    if r.random() < 0.15:  # rotations all zero
        for i in range(4):
            arr[f"rot_{i}"][: r.randint(1, len(arr))] = 0
    if r.random() < 0.1:  # every centre the same
        for c in "xyz":
            arr[c] = 1.0
    return p.header() + arr.tobytes()


def m_sh_degree(r, p):
    """A different SH degree, consistently rewritten (a valid model)."""
    if p.fmt == "ascii":
        return p.bytes()
    arr = _binary_table(p)
    keep = (r.choice([0, 1, 2, 3]) + 1) ** 2 - 1
    names = [nm for nm in arr.dtype.names if not nm.startswith("f_rest_")]
    out = np.zeros(len(arr), dtype=[(nm, arr.dtype[nm]) for nm in names] +
                   [(f"f_rest_{i}", arr.dtype["x"]) for i in range(3 * keep)])
    for nm in names:
        out[nm] = arr[nm]
    q = _copy(p)
    q.lines = [ln for ln in q.lines if not ln.split()[-1].startswith("f_rest_")]
    q.lines += [f"property float f_rest_{i}" for i in range(3 * keep)]
    # the body is written in the new property order (f_rest last)
    return q.header() + out.tobytes()


def m_empty(r, p):
    q = _copy(p)
    q.lines = [("element vertex 0" if ln.startswith("element vertex") else ln) for ln in q.lines]
    q.body = b""
    return q.bytes()


PLY_MUTATIONS = [m_truncate, m_append, m_count, m_drop_property, m_dup_property, m_rename_property,
                 m_retype_property, m_format, m_header_bytes, m_header_lines, m_body_bytes, m_body_bytes,
                 m_values, m_values, m_values, m_sh_degree, m_empty]


# ------------------------------------------------------------------------------------------
# cameras and matrices
# ------------------------------------------------------------------------------------------
def _rot(r) -> list[list[float]]:
    q = np.array([r.gauss(0, 1) for _ in range(4)])
    w, x, y, z = q / np.linalg.norm(q)
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def _inria_base(r) -> list:
    return [{"id": i, "img_name": f"im{i}", "width": 64, "height": 48, "position": [r.gauss(0, 3) for _ in range(3)],
             "rotation": _rot(r), "fx": 60.0, "fy": 60.0} for i in range(4)]


def _transforms_base(r) -> dict:
    frames = []
    for i in range(3):
        M = np.eye(4)
        M[:3, :3] = _rot(r)
        M[:3, 3] = [r.gauss(0, 3) for _ in range(3)]
        frames.append({"file_path": f"im{i}", "transform_matrix": M.tolist()})
    return {"fl_x": 50.0, "fl_y": 50.0, "w": 64, "h": 48, "frames": frames}


def _num(v) -> bool:
    """A JSON number that is a finite double (an integer beyond the double range is not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _intrinsics_ok(fx, fy, cx, cy, w, h) -> bool:
    if not (fx > 0 and fy > 0 and 0 < w <= 65536 and 0 < h <= 65536):
        return False
    if not (0 <= cx <= w and 0 <= cy <= h):
        return False
    fov = max(math.degrees(2 * math.atan(0.5 * w / fx)), math.degrees(2 * math.atan(0.5 * h / fy)))
    return fov <= 170.0 and max(fx / fy, fy / fx) <= 10.0


def _rotation_ok(R) -> bool:
    R = np.asarray(R, dtype=np.float64)
    with np.errstate(all="ignore"):
        return bool(np.abs(R.T @ R - np.eye(3)).max() <= 1e-3 and np.linalg.det(R) > 0)


def _size_ok(v) -> bool:
    return _num(v) and float(v) == int(v) and v > 0


def _matrix_of(v, shape) -> np.ndarray | None:
    """v as a float array of `shape` when it is nested lists of finite numbers, else None."""
    def walk(x, dims):
        if not dims:
            return [float(x)] if _num(x) else None
        if not isinstance(x, list) or len(x) != dims[0]:
            return None
        out = []
        for item in x:
            sub = walk(item, dims[1:])
            if sub is None:
                return None
            out += sub
        return out
    flat = walk(v, list(shape))
    return None if flat is None else np.array(flat).reshape(shape)


def inria_ok(data) -> bool:
    if not isinstance(data, list) or not data:
        return False
    for e in data:
        if not isinstance(e, dict) or any(k not in e for k in ("width", "height", "position", "rotation", "fx", "fy")):
            return False
        if not (_size_ok(e["width"]) and _size_ok(e["height"]) and _num(e["fx"]) and _num(e["fy"])):
            return False
        w, h = int(e["width"]), int(e["height"])
        cx, cy = e.get("cx", w / 2), e.get("cy", h / 2)
        if not (_num(cx) and _num(cy)):
            return False
        pos, R = _matrix_of(e["position"], (3,)), _matrix_of(e["rotation"], (3, 3))
        if pos is None or R is None or not _rotation_ok(R):
            return False
        if not _intrinsics_ok(float(e["fx"]), float(e["fy"]), float(cx), float(cy), w, h):
            return False
    return True


def transforms_ok(data) -> bool:
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        return False
    for f in data["frames"]:
        if not isinstance(f, dict) or "transform_matrix" not in f:
            return False
        get = lambda k: f[k] if k in f else data.get(k)  # noqa: E731
        M = _matrix_of(f["transform_matrix"], (4, 4))
        if M is None or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-6 or not _rotation_ok(M[:3, :3]):
            return False
        w, h = get("w"), get("h")
        if w is None or h is None or not (_size_ok(w) and _size_ok(h)):
            return False  # no image files next to the mutant, so no size from the images
        fx, fy = get("fl_x"), get("fl_y")
        if fx is None and fy is None:
            return False  # the mutations never add camera_angle_x
        if (fx is not None and not _num(fx)) or (fy is not None and not _num(fy)):
            return False
        fx = fy if fx is None else fx
        fy = fx if fy is None else fy
        cx, cy = get("cx"), get("cy")
        cx, cy = (w / 2 if cx is None else cx), (h / 2 if cy is None else cy)
        if not (_num(cx) and _num(cy)) or not _intrinsics_ok(float(fx), float(fy), float(cx), float(cy), int(w), int(h)):
            return False
        if isinstance(get("camera_model"), str) and get("camera_model").upper() in {
                "OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE", "FISHEYE624"}:
            return False
    return True


def matrix_ok(data) -> bool:
    if not isinstance(data, dict) or "matrix" not in data:
        return False
    M = _matrix_of(data["matrix"], (4, 4))
    if M is None or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-4:
        return False
    with np.errstate(all="ignore"):
        det = np.linalg.det(M[:3, :3])
        if not det > 0 or not math.isfinite(det):
            return False
        R = M[:3, :3] / det ** (1 / 3)
        return bool(np.abs(R.T @ R - np.eye(3)).max() <= 1e-4)


_JSON_VALUES = [0, -1, 1e-9, 1e9, 1e300, 10**400, "12", None, True, [], [1, 2], {}, math.nan, math.inf, 0.5, 48, 64]


def _mutate_json_value(r, obj):
    """Replace, delete or insert one random value somewhere in obj (in place)."""
    containers = []

    def walk(x):
        if isinstance(x, dict):
            containers.append(x)
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            containers.append(x)
            for v in x:
                walk(v)
    walk(obj)
    c = r.choice(containers)
    if not c:
        return
    key = r.choice(list(c)) if isinstance(c, dict) else r.randrange(len(c))
    op = r.random()
    if op < 0.6:
        c[key] = r.choice(_JSON_VALUES)
    elif op < 0.8:
        del c[key]
    elif isinstance(c, dict):
        c[r.choice(["cx", "cy", "fl_x", "camera_model", "w", "extra"])] = r.choice(_JSON_VALUES + ["FISHEYE", "PINHOLE"])
    elif isinstance(c[key], (int, float)) and not isinstance(c[key], bool):
        c[key] = c[key] * r.choice([-1, 0, 1.01, 1.5, 2, 1e6])


def _benign(r, obj) -> None:
    """Edits a reader must accept: unknown keys, renamed images, moved cameras / translations."""
    entries = obj if isinstance(obj, list) else obj.get("frames", [obj])
    e = r.choice(entries)
    op = r.randrange(4)
    if op == 0:
        e[r.choice(["note", "time", "exposure"])] = r.choice([1, "x", None, [1, 2], {"a": 1}])
    elif op == 1 and "img_name" in e:
        e["img_name"] = r.choice(["", "a b", "\u00e9t\u00e9.png", "x" * 300])
    elif op == 2 and "position" in e:
        e["position"][r.randrange(3)] = r.uniform(-1e3, 1e3)
    else:
        M = e.get("transform_matrix", e.get("matrix"))
        if M is not None:
            M[r.randrange(3)][3] = r.uniform(-1e3, 1e3)


def json_mutant(r, base) -> bytes:
    """Benign edits, value edits on the object, or byte-level edits of its text."""
    obj = json.loads(json.dumps(base))
    if r.random() < 0.3:
        for _ in range(r.randint(1, 3)):
            _benign(r, obj)
        return json.dumps(obj).encode()
    if r.random() < 0.6:
        for _ in range(r.randint(1, 3)):
            _mutate_json_value(r, obj)
        return json.dumps(obj).encode()
    text = bytearray(json.dumps(obj).encode())
    op = r.randrange(3)
    if op == 0:
        return bytes(text[: r.randrange(len(text))])
    for _ in range(r.randint(1, 3)):
        text[r.randrange(len(text))] = r.choice([r.randrange(256), r.randrange(32, 127)] + list(b'0123456789-.e,[]{}"'))
    return bytes(text)


def json_valid(data: bytes, rule) -> bool:
    try:
        obj = json.loads(data.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return False
    return rule(obj)


# ------------------------------------------------------------------------------------------
# running the CLI
# ------------------------------------------------------------------------------------------
class Runner:
    def __init__(self, capsys):
        self.capsys = capsys
        self.failures: list[str] = []
        self.counts = {"valid": 0, "invalid": 0}

    def run(self, argv) -> tuple[int, str]:
        rc = cli.main([str(a) for a in argv])
        out = self.capsys.readouterr()
        return rc, out.err

    def expect(self, label: str, argv, valid: bool, ok_codes=(0,), names: Path | None = None, outdir: Path | None = None):
        rc, err = self.run(argv)
        self.counts["valid" if valid else "invalid"] += 1
        lines = [ln for ln in err.splitlines() if not ln.startswith("photoreg: warning:")]
        problem = None
        if "Traceback" in err or "internal error" in err or rc == 1:
            problem = "traceback / internal error"
        elif valid and rc not in ok_codes:
            problem = f"valid file rejected (exit {rc})"
        elif not valid:
            if rc != 2:
                problem = f"invalid file accepted (exit {rc})"
            elif len(lines) != 1 or str(names) not in lines[0]:
                problem = "error message is not one line naming the file"
            elif outdir is not None and outdir.exists():
                problem = "output directory created for a bad input"
        if problem:
            self.failures.append(f"{label}: {problem}: {err.strip()[-700:]!r}")
        return rc


@pytest.fixture
def stub_register(monkeypatch):
    """register() replaced by a checker of its inputs, except when `full` is set."""
    import torch

    from photoreg.registration import pipeline

    real = pipeline.register
    state = {"full": False, "calls": 0, "full_calls": 0, "bad_inputs": []}

    @__import__("dataclasses").dataclass
    class SmallConfig(pipeline.RegistrationConfig):
        match_width: int = 64
        n_views: int = 6
        refine_widths: tuple = (32,)
        refine_iters: int = 2
        refine_views: int = 4

    monkeypatch.setattr(pipeline, "RegistrationConfig", SmallConfig)

    def fake(a, b, cams_a=None, cams_b=None, config=None, **kw):
        state["calls"] += 1
        for m in (a, b):
            ok = (len(m) >= MIN_GAUSSIANS and bool(m.finite_mask().all())
                  and bool((m.quats.norm(dim=1) > 0.5).all()) and bool((m.log_scales < MAX_LOG_SCALE).all()))
            if not ok:
                state["bad_inputs"].append(repr(m))
        if state["full"]:
            state["full_calls"] += 1
            return real(a, b, cams_a, cams_b, config=config, **kw)
        return pipeline.RegistrationResult(None, False, 0.0, "stub: not registered", {}, {})

    monkeypatch.setattr(pipeline, "register", fake)
    return state


def test_fuzz_ply_cameras_matrices(tmp_path, capsys, stub_register, monkeypatch):
    parser = cli.build_parser()  # argparse set-up is most of an in-process call's cost: build it once
    monkeypatch.setattr(cli, "build_parser", lambda command=None: parser)
    r = random.Random(SEED)
    runner = Runner(capsys)
    bases = _bases()
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    base_files = {}
    for name, p in bases.items():
        base_files[name] = base_dir / f"{name}.ply"
        base_files[name].write_bytes(p.bytes())
        assert ply_oracle(base_files[name])[0], f"base {name} must be valid for the oracle"
    other = base_files["le_d3"]
    work = tmp_path / "w"
    work.mkdir()
    ply_valid = ply_invalid = reg_valid = 0
    degrees_seen = set()

    # ---- PLY mutants -> info and register
    for i in range(N_PLY_MUTANTS):
        base_name = r.choice(list(bases))
        mut = r.choice(PLY_MUTATIONS)
        data = mut(r, bases[base_name])
        path = work / f"m{i}.ply"
        path.write_bytes(data)
        label = f"ply #{i} ({base_name}, {mut.__name__})"
        ok, cols = ply_oracle(path)
        ply_valid += ok
        ply_invalid += not ok
        runner.expect(label + " info", ["info", path], ok, names=path)
        usable = ok and usable_for_register(cols)
        reg_valid += usable
        if usable:
            degrees_seen.add(len([c for c in cols if c.startswith("f_rest_")]))
        out = work / f"out{i}"
        stub_register["full"] = usable and reg_valid % FULL_REGISTER_EVERY == 1
        runner.expect(label + " register", ["register", path, other, "-o", out, "--quiet"], usable,
                      ok_codes=(0, 3), names=path, outdir=out)
        if usable:
            assert (out / "registration.json").is_file(), (label, runner.failures[-1:])
        path.unlink()
        shutil.rmtree(out, ignore_errors=True)

    # ---- camera mutants -> register --cameras-a
    cam_valid = cam_invalid = 0
    model_a = base_files["le_d1"]
    for i in range(N_CAMERA_MUTANTS):
        kind = r.choice(["inria", "transforms"])
        base = _inria_base(r) if kind == "inria" else _transforms_base(r)
        data = json_mutant(r, base)
        ok = json_valid(data, inria_ok if kind == "inria" else transforms_ok)
        cam_valid += ok
        cam_invalid += not ok
        path = work / f"c{i}.json"
        path.write_bytes(data)
        out = work / f"cout{i}"
        stub_register["full"] = False
        runner.expect(f"cameras #{i} ({kind})", ["register", model_a, other, "--cameras-a", path, "-o", out, "--quiet"],
                      ok, ok_codes=(3,), names=path, outdir=out)
        path.unlink()
        shutil.rmtree(out, ignore_errors=True)

    # ---- transform matrix mutants -> transform --matrix
    mat_valid = mat_invalid = 0
    for i in range(N_MATRIX_MUTANTS):
        s, R = math.exp(r.uniform(-2, 2)), np.array(_rot(r))
        M = np.eye(4)
        M[:3, :3] = s * R
        M[:3, 3] = [r.gauss(0, 2) for _ in range(3)]
        data = json_mutant(r, {"matrix": M.tolist()})
        ok = json_valid(data, matrix_ok)
        mat_valid += ok
        mat_invalid += not ok
        path = work / f"t{i}.json"
        path.write_bytes(data)
        out = work / f"t{i}.ply"
        runner.expect(f"matrix #{i}", ["transform", model_a, out, "--matrix", path], ok, names=path)
        if out.exists() != ok:
            runner.failures.append(f"matrix #{i}: output {'missing' if ok else 'written'}: {data[:300]!r}")
        path.unlink(missing_ok=True)
        out.unlink(missing_ok=True)

    report = (f"PLY mutants {N_PLY_MUTANTS} ({ply_valid} well-formed, {ply_invalid} malformed; {reg_valid} usable "
              f"for register, {stub_register['full_calls']} registered fully), camera files {N_CAMERA_MUTANTS} "
              f"({cam_valid} valid), matrices {N_MATRIX_MUTANTS} ({mat_valid} valid)")
    print(report)
    assert not runner.failures, f"{len(runner.failures)} failures; {report}\n" + "\n".join(runner.failures[:40])
    assert not stub_register["bad_inputs"], stub_register["bad_inputs"][:5]
    # the mutants must exercise both outcomes of every check, or the test proves little
    assert min(ply_valid, ply_invalid, cam_valid, cam_invalid, mat_valid, mat_invalid) >= 20, report
    assert ply_valid - reg_valid >= 20, report  # well-formed files that register must refuse
    assert stub_register["full_calls"] >= 5, report
    assert len(degrees_seen) >= 3, degrees_seen  # register saw differing SH degrees
    assert sorted(p.name for p in work.iterdir()) == [], "leftover files in the work directory"
