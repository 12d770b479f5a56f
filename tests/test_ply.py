import os
import warnings

import numpy as np
import pytest
import torch

from photoreg.errors import InputError
from photoreg.io import load_model, read_ply, read_ply_vertices, save_model, write_ply
from photoreg.model import GaussianModel

plyfile = pytest.importorskip("plyfile", reason="plyfile (test-only oracle) is not installed")


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def _unit_quats(rng, n):
    q = rng.standard_normal((n, 4))
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def _inria_fields(rng, n, degree, special=True):
    """Columns of a standard 3DGS vertex table, in INRIA order, float32."""
    k = (degree + 1) ** 2
    cols = {}
    for name in ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"):
        cols[name] = rng.standard_normal(n).astype(np.float32)
    for i in range(3 * (k - 1)):
        cols[f"f_rest_{i}"] = rng.standard_normal(n).astype(np.float32)
    cols["opacity"] = (rng.standard_normal(n) * 5).astype(np.float32)
    for i in range(3):
        cols[f"scale_{i}"] = (rng.standard_normal(n) - 4).astype(np.float32)
    q = _unit_quats(rng, n)
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i].copy()
    if special and n >= 3:  # real files carry these
        cols["opacity"][0] = np.inf
        cols["opacity"][1] = 400.0
        cols["x"][2] = np.nan
        cols["f_dc_1"][1] = -np.inf
    return cols


def _write_plyfile(path, cols, *, text=False, byte_order="<", dtypes=None):
    dtypes = dtypes or {}
    dt = [(name, dtypes.get(name, arr.dtype.str[1:])) for name, arr in cols.items()]
    arr = np.empty(len(next(iter(cols.values()))), dtype=dt)
    for name, values in cols.items():
        arr[name] = values
    el = plyfile.PlyElement.describe(arr, "vertex")
    plyfile.PlyData([el], text=text, byte_order=byte_order).write(str(path))


def _assert_model_matches_columns(model, cols, degree):
    k = (degree + 1) ** 2
    eq = np.testing.assert_array_equal
    assert model.sh_degree == degree
    eq(model.means.numpy(), np.stack([cols["x"], cols["y"], cols["z"]], 1))
    eq(model.opacity_logits.numpy(), cols["opacity"])
    eq(model.log_scales.numpy(), np.stack([cols[f"scale_{i}"] for i in range(3)], 1))
    eq(model.quats.numpy(), np.stack([cols[f"rot_{i}"] for i in range(4)], 1))
    for c in range(3):
        eq(model.sh[:, 0, c].numpy(), cols[f"f_dc_{c}"])
        for j in range(1, k):  # channel-major f_rest
            eq(model.sh[:, j, c].numpy(), cols[f"f_rest_{c * (k - 1) + j - 1}"])
    for t in model.tensors().values():
        assert t.dtype == torch.float32
    standard = {"x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
                "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"}
    extra_names = [n for n in cols if n not in standard and not n.startswith("f_rest_")]
    assert list(model.extras) == extra_names
    for name in extra_names:
        assert model.extras[name].dtype == cols[name].dtype.newbyteorder("=")
        eq(model.extras[name], cols[name])


def _random_model(rng, n, degree, extras=None):
    k = (degree + 1) ** 2
    f = lambda *s: torch.from_numpy(rng.standard_normal(s).astype(np.float32))  # noqa: E731
    return GaussianModel(f(n, 3), torch.from_numpy(_unit_quats(rng, n)), f(n, 3), f(n), f(n, k, 3),
                         extras=extras or {})


def _assert_models_identical(a, b, extra_names=None):
    for name, t in a.tensors().items():
        u = b.tensors()[name]
        assert u.dtype == torch.float32 and u.shape == t.shape, name
        # bit-identical, NaNs included
        assert np.array_equal(t.detach().numpy().view(np.uint32), u.numpy().view(np.uint32)), name
    for name in extra_names if extra_names is not None else a.extras:
        assert b.extras[name].dtype == a.extras[name].dtype, name
        assert a.extras[name].tobytes() == b.extras[name].tobytes(), name


# ------------------------------------------------------------------------------------------
# reading files from an independent writer
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt,degree", [(f, d) for f in ("little", "big") for d in range(4)]
                         + [("ascii", 0), ("ascii", 3)])
def test_plyfile_written_file_read_exactly(tmp_path, degree, fmt):
    rng = np.random.default_rng(degree)
    cols = _inria_fields(rng, 50, degree)
    cols["semantic"] = rng.integers(0, 255, 50).astype(np.uint8)  # a trainer extra
    path = tmp_path / "m.ply"
    _write_plyfile(path, cols, text=fmt == "ascii", byte_order=">" if fmt == "big" else "<")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = read_ply(path)
    _assert_model_matches_columns(model, cols, degree)


@pytest.mark.parametrize("fmt", ["little", "big", "ascii"])
def test_every_property_type(tmp_path, fmt):
    rng = np.random.default_rng(7)
    n = 20
    cols = _inria_fields(rng, n, 1, special=False)
    types = {"x": "f8", "y": "f8", "opacity": "i2", "scale_0": "u1", "f_dc_2": "i4",
             "f_rest_3": "u4", "nx": "f8"}
    for name, t in types.items():
        info = np.iinfo(t) if t[0] in "iu" else None
        if info is not None:
            cols[name] = rng.integers(info.min, info.max, n, endpoint=True).astype(t)
        else:
            cols[name] = rng.standard_normal(n).astype(t)
    cols["e_i1"] = rng.integers(-128, 127, n).astype(np.int8)
    cols["e_u2"] = rng.integers(0, 65535, n).astype(np.uint16)
    cols["e_f8"] = rng.standard_normal(n)
    path = tmp_path / "m.ply"
    _write_plyfile(path, cols, text=fmt == "ascii", byte_order=">" if fmt == "big" else "<")
    model = read_ply(path)
    np.testing.assert_array_equal(model.means[:, 0].numpy(), cols["x"].astype(np.float32))
    np.testing.assert_array_equal(model.opacity_logits.numpy(), cols["opacity"].astype(np.float32))
    np.testing.assert_array_equal(model.log_scales[:, 0].numpy(),
                                  cols["scale_0"].astype(np.float32))
    np.testing.assert_array_equal(model.sh[:, 0, 2].numpy(), cols["f_dc_2"].astype(np.float32))
    np.testing.assert_array_equal(model.sh[:, 1, 1].numpy(), cols["f_rest_3"].astype(np.float32))
    assert list(model.extras) == ["nx", "ny", "nz", "e_i1", "e_u2", "e_f8"]
    for name in model.extras:
        assert model.extras[name].dtype == cols[name].dtype
        np.testing.assert_array_equal(model.extras[name], cols[name])


def _header(props, fmt="binary_little_endian", n=2, pre="", post=""):
    lines = ["ply", f"format {fmt} 1.0", "comment made by hand", "obj_info nothing", pre,
             f"element vertex {n}"]
    lines += [f"property {t} {name}" for t, name in props] + [post, "end_header"]
    return ("\n".join(ln for ln in lines if ln) + "\n").encode()


_STD = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
        "rot_0", "rot_1", "rot_2", "rot_3"]


def test_type_aliases_and_other_elements(tmp_path):
    """Sized type names, an element before the vertex element and a list element after it."""
    props = [("float32", n) for n in _STD] + [("int8", "tag"), ("uint16", "group")]
    pre = "element camera 2\nproperty float64 a\nproperty uchar b"
    post = "element face 3\nproperty list uchar int vertex_indices"
    head = _header(props, pre=pre, post=post)
    rows = np.zeros(2, dtype=[(n, "<f4") for n in _STD] + [("tag", "i1"), ("group", "<u2")])
    rows["x"] = [1.5, -2.0]
    rows["rot_0"] = 1.0
    rows["tag"] = [-3, 4]
    rows["group"] = [60000, 1]
    camera = np.zeros(2, dtype=[("a", "<f8"), ("b", "u1")]).tobytes()
    face = b"\x03" + np.arange(3, dtype="<i4").tobytes()
    (tmp_path / "a.ply").write_bytes(head + camera + rows.tobytes() + face * 3 + b"junk")
    with pytest.raises(InputError, match="header/body mismatch.*4 more"):  # data the header does not declare
        read_ply(tmp_path / "a.ply")
    (tmp_path / "a.ply").write_bytes(head + camera + rows.tobytes() + face * 3)
    m = read_ply(tmp_path / "a.ply")
    assert m.means[:, 0].tolist() == [1.5, -2.0]
    assert m.sh_degree == 0
    assert m.extras["tag"].tolist() == [-3, 4] and m.extras["tag"].dtype == np.int8
    assert m.extras["group"].tolist() == [60000, 1]
    # ascii: a list element before the vertex element is skipped line by line
    ascii_head = _header(props, fmt="ascii", pre="element face 2\nproperty list uchar int idx")
    body = "3 0 1 2\n4 0 1 2 3\n" + "\n".join(" ".join(str(v) for v in r.tolist()) for r in rows)
    (tmp_path / "b.ply").write_bytes(ascii_head + body.encode() + b"\n")
    m = read_ply(tmp_path / "b.ply")
    assert m.means[:, 0].tolist() == [1.5, -2.0]
    assert m.extras["group"].tolist() == [60000, 1]


def test_quaternions_normalised_only_when_needed(tmp_path):
    rng = np.random.default_rng(3)
    cols = _inria_fields(rng, 6, 0, special=False)
    q = np.array([[2, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1], [np.nan, 0, 0, 0],
                  [1, 0, 0, 0], [0.6, 0.8, 0, 0]], dtype=np.float32)
    q[5] = q[5] * np.float32(1 + 5e-7)  # within tolerance: left as stored
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i].copy()
    _write_plyfile(tmp_path / "q.ply", cols)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_ply(tmp_path / "q.ply").quats.numpy()
    np.testing.assert_array_equal(got[0], [1, 0, 0, 0])
    np.testing.assert_array_equal(got[1], [0, 0, 0, 0])  # zero-norm: left for validation
    np.testing.assert_allclose(got[2], [0.5] * 4, rtol=0, atol=1e-7)
    assert np.isnan(got[3, 0])
    np.testing.assert_array_equal(got[4:], q[4:])


def test_sfm_point_cloud_vertices(tmp_path):
    pts = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    pts["x"] = [1, 2, 3]
    pts["red"] = [255, 0, 7]
    plyfile.PlyData([plyfile.PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "p.ply"))
    v = read_ply_vertices(tmp_path / "p.ply")
    assert list(v) == ["x", "y", "z", "red"]
    assert v["red"].dtype == np.uint8 and v["red"].tolist() == [255, 0, 7]
    with pytest.raises(InputError, match="missing required vertex properties: f_dc_0"):
        read_ply(tmp_path / "p.ply")


# ------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("degree", [0, 3])
def test_round_trip_bit_identical(tmp_path, degree):
    rng = np.random.default_rng(10 + degree)
    n = 64
    extras = {
        "nx": rng.standard_normal(n).astype(np.float32),
        "ny": rng.standard_normal(n).astype(np.float32),
        "nz": rng.standard_normal(n).astype(np.float32),
        "label": rng.integers(0, 255, n).astype(np.uint8),
        "weight": rng.standard_normal(n),  # float64
        "idx": rng.integers(-(2**31), 2**31 - 1, n).astype(np.int32),
    }
    m = _random_model(rng, n, degree, extras)
    m.opacity_logits[0] = float("nan")
    m.log_scales[1, 2] = float("-inf")
    m.sh[2, 0, 0] = float("inf")
    m.quats[3] = 0.0  # degenerate rotation survives untouched
    path = tmp_path / "rt.ply"
    write_ply(m, path)
    back = read_ply(path)
    _assert_models_identical(m, back)
    assert list(back.extras) == list(extras)
    # write the re-read model again: the bytes are the same
    write_ply(back, tmp_path / "rt2.ply")
    assert path.read_bytes() == (tmp_path / "rt2.ply").read_bytes()
    # the independent reader agrees on layout and values
    data = plyfile.PlyData.read(str(path))
    assert data.text is False and data.byte_order == "<"
    names = data["vertex"].data.dtype.names
    k = (degree + 1) ** 2
    expect = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
              + [f"f_rest_{i}" for i in range(3 * (k - 1))]
              + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
                 "label", "weight", "idx"])
    assert list(names) == expect
    v = data["vertex"].data
    if degree:
        np.testing.assert_array_equal(v["f_rest_15"], m.sh[:, 1, 1].numpy())  # green, degree 1
        np.testing.assert_array_equal(v["f_rest_44"], m.sh[:, 15, 2].numpy())
    assert v["weight"].dtype == np.float64 and v["label"].dtype == np.uint8


def test_write_without_normals_and_from_any_tensor(tmp_path):
    rng = np.random.default_rng(5)
    m = _random_model(rng, 10, 1, {"flag": np.arange(10) % 2 == 0})
    grad = m.replace(means=m.means.double().requires_grad_(True),
                     sh=m.sh.clone().requires_grad_(True))
    write_ply(grad, tmp_path / "g.ply")
    back = read_ply(tmp_path / "g.ply")
    _assert_models_identical(m, back, extra_names=[])
    assert list(back.extras) == ["nx", "ny", "nz", "flag"]
    assert not back.extras["nx"].any()
    assert back.extras["flag"].dtype == np.uint8 and back.extras["flag"].tolist() == [1, 0] * 5


def test_empty_model_round_trip(tmp_path):
    write_ply(GaussianModel.empty(2), tmp_path / "e.ply")
    back = read_ply(tmp_path / "e.ply")
    assert len(back) == 0 and back.sh_degree == 2


def test_write_is_atomic(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    path = tmp_path / "out.ply"
    write_ply(_random_model(rng, 5, 0), path)
    before = path.read_bytes()

    def boom(fd):
        raise OSError(28, "No space left on device")

    import photoreg.io.ply as ply

    monkeypatch.setattr(ply.os, "fsync", boom)
    with pytest.raises(InputError, match="No space left"):
        write_ply(_random_model(rng, 7, 0), path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]  # no temporary left
    with pytest.raises(InputError, match="shape"):
        write_ply(_random_model(rng, 5, 0, {"bad": np.zeros((5, 2))}), path)
    with pytest.raises(InputError, match="clashes with a standard 3DGS field"):
        write_ply(_random_model(rng, 5, 0, {"f_rest_0": np.zeros(5, np.float32)}), path)
    with pytest.raises(InputError, match="does not exist"):
        write_ply(_random_model(rng, 5, 0), tmp_path / "nowhere" / "x.ply")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


def test_written_file_mode_follows_umask(tmp_path):
    write_ply(GaussianModel.empty(0), tmp_path / "m.ply")
    mask = os.umask(0o022)
    os.umask(mask)
    assert (tmp_path / "m.ply").stat().st_mode & 0o777 == 0o666 & ~mask


def test_load_save_dispatch(tmp_path):
    rng = np.random.default_rng(2)
    m = _random_model(rng, 4, 0)
    save_model(m, tmp_path / "a.PLY")
    _assert_models_identical(m, load_model(tmp_path / "a.PLY"))
    with pytest.raises(InputError, match=r"unsupported model format '\.xyz' \(supported: \.ply, .*\.spz"):
        load_model(tmp_path / "a.xyz")
    with pytest.raises(InputError, match="unsupported model format"):
        save_model(m, tmp_path / "a.obj")


def test_large_model_round_trips_exactly(tmp_path):
    """200k Gaussians with degree-3 SH through the vectorised writer and reader, every tensor bit-exact
    (a timing belongs in a benchmark, not here)."""
    rng = np.random.default_rng(0)
    m = _random_model(rng, 200_000, 3)
    write_ply(m, tmp_path / "big.ply")
    _assert_models_identical(m, read_ply(tmp_path / "big.ply"))


# ------------------------------------------------------------------------------------------
# bad files
# ------------------------------------------------------------------------------------------
def _good_bytes(tmp_path, n=4, **kw):
    rng = np.random.default_rng(0)
    cols = _inria_fields(rng, n, 1, special=False)
    _write_plyfile(tmp_path / "good.ply", cols, **kw)
    return (tmp_path / "good.ply").read_bytes()


def _expect_error(tmp_path, data: bytes, pattern: str):
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_ply(path)
    msg = str(info.value)
    assert str(path) in msg
    assert info.value.path == str(path)
    import re

    assert re.search(pattern, info.value.problem), info.value.problem
    assert "\n" not in msg
    return info.value.problem


def test_truncated(tmp_path):
    good = _good_bytes(tmp_path)
    problem = _expect_error(tmp_path, good[:-10], r"truncated.*needs \d+ bytes.*found \d+")
    row = (len(good) - good.index(b"end_header\n") - 11) // 4
    assert f"needs {4 * row} bytes" in problem and f"found {4 * row - 10}" in problem
    ascii_good = _good_bytes(tmp_path, text=True)
    _expect_error(tmp_path, ascii_good[: ascii_good.rindex(b"\n", 0, -1) + 1],
                  r"truncated.*expected 4 ascii vertex rows, found 3")
    _expect_error(tmp_path, good[: good.index(b"end_header")], "ends before 'end_header'")
    _expect_error(tmp_path, b"", "not a PLY file")


def test_wrong_magic(tmp_path):
    _expect_error(tmp_path, b"PK\x03\x04 not a ply", "not a PLY file")
    _expect_error(tmp_path, b"\xff\xd8\xff\xe0" * 100, "not a PLY file")


def test_bad_header_lines(tmp_path):
    good = _good_bytes(tmp_path)
    _expect_error(tmp_path, good.replace(b"element vertex 4", b"element vertex four"),
                  r"line \d+ .*element count 'four' is not an integer")
    _expect_error(tmp_path, good.replace(b"property float x", b"property float x extra_word"),
                  "expected 'property <type> <name>'")
    _expect_error(tmp_path, good.replace(b"property float y", b"property half y"),
                  "unknown property type 'half'")
    _expect_error(tmp_path, good.replace(b"end_header", b"hello world\nend_header"),
                  "unknown keyword 'hello'")
    _expect_error(tmp_path, good.replace(b"binary_little_endian", b"binary_middle_endian"),
                  "unknown PLY format 'binary_middle_endian'")
    _expect_error(tmp_path, good.replace(b"format binary_little_endian 1.0\n", b""),
                  "no 'format' line")
    _expect_error(tmp_path, good.replace(b"element vertex", b"element points"),
                  "no 'vertex' element")


def test_missing_field(tmp_path):
    good = _good_bytes(tmp_path)
    _expect_error(tmp_path, good.replace(b"property float opacity", b"property float opacitx"),
                  "missing required vertex property: opacity")
    _expect_error(tmp_path, good.replace(b"property float f_rest_8", b"property float other"),
                  "8 f_rest properties do not match an SH degree")
    _expect_error(tmp_path, good.replace(b"property float f_rest_8", b"property float f_rest_9"),
                  "f_rest_8 is missing")


def test_duplicated_property(tmp_path):
    good = _good_bytes(tmp_path)
    _expect_error(tmp_path, good.replace(b"property float scale_1", b"property float scale_0"),
                  "duplicated property 'scale_0'")


def test_list_property_in_vertex(tmp_path):
    good = _good_bytes(tmp_path)
    _expect_error(tmp_path, good.replace(b"property float nz", b"property list uchar float nz"),
                  "list property 'nz'")


def test_binary_list_element_before_vertex(tmp_path):
    good = _good_bytes(tmp_path)
    bad = good.replace(b"element vertex", b"element face 1\nproperty list uchar int idx\n"
                                          b"element vertex")
    _expect_error(tmp_path, bad, "element 'face' .*precedes the vertex element")


def test_ascii_garbage(tmp_path):
    good = _good_bytes(tmp_path, text=True)
    head, body = good.split(b"end_header\n")
    rows = body.split(b"\n")
    first = rows[2].split(b" ")
    first[3] = b"1.0abc"  # vertex 2, property nx
    rows[2] = b" ".join(first)
    _expect_error(tmp_path, head + b"end_header\n" + b"\n".join(rows),
                  r"bad ascii vertex data: vertex 2, property 'nx': '1.0abc' is not a number")
    rows = body.split(b"\n")
    rows[1] = rows[1] + b" 7"
    _expect_error(tmp_path, head + b"end_header\n" + b"\n".join(rows), "bad ascii vertex data")
    rows = body.split(b"\n")
    rows[1] = b" ".join(rows[1].split(b" ")[:-1])
    _expect_error(tmp_path, head + b"end_header\n" + b"\n".join(rows), "bad ascii vertex data")
    _expect_error(tmp_path, head + b"end_header\n" + b"\xff\xfe\x00\x01" * 40,
                  "bad ascii vertex data")
    # an integer property holding a fraction
    int_head = head.replace(b"property float opacity", b"property uchar opacity")
    _expect_error(tmp_path, int_head + b"end_header\n" + body,
                  r"property 'opacity': .* is not a valid uchar")


def test_unreadable_paths(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_ply(tmp_path / "missing.ply")
    with pytest.raises(InputError, match="is a directory"):
        read_ply(tmp_path)


def test_huge_count_fails_fast(tmp_path):
    good = _good_bytes(tmp_path)
    _expect_error(tmp_path, good.replace(b"element vertex 4", b"element vertex 400000000000"),
                  "truncated PLY: vertex data needs")
