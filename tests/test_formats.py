"""The .splat, .spz and compressed-PLY codecs: round trips within each format's stated precision,
hand-built files decoded against values worked out here from the format descriptions, and bad files
reported as exit status 2 naming the file."""

import gzip
import math
import struct

import numpy as np
import pytest
import torch

from photoreg.cli import main
from photoreg.errors import InputError
from photoreg.geometry.sim3 import Sim3
from photoreg.io import load_model, save_model
from photoreg.io.spz import rdf_rub_sh_signs, write_spz
from photoreg.model import GaussianModel

C0 = 0.28209479177387814
zstandard = pytest.importorskip("zstandard", reason="zstandard (.spz version 4) is not installed")


def _spz_payload(path):
    """(header fields magic, version, n, degree, fractional bits) and the attribute bytes in order,
    parsed here from Niantic's published layout: gzip (versions 1-3, 16-byte header inside) or NGSP
    version 4 (32-byte plain header, TOC of u64 pairs, one zstd frame per non-empty array)."""
    data = path.read_bytes()
    if data[:4] == b"NGSP":
        magic, version, n, degree, bits, flags, n_streams, toc = struct.unpack("<IIIBBBBI", data[:20])
        assert data[20:32] == bytes(12) and flags & 2 == 0
        off, body = toc + 16 * n_streams, b""
        for i in range(n_streams):
            csize, usize = struct.unpack("<QQ", data[toc + 16 * i: toc + 16 * i + 16])
            raw = zstandard.ZstdDecompressor().decompress(data[off:off + csize])
            assert len(raw) == usize
            body += raw
            off += csize
        assert off == len(data)
        return (magic, version, n, degree, bits), body
    raw = gzip.decompress(data)
    return struct.unpack("<IIIBB", raw[:14]), raw[16:]


def _model(n=3000, degree=3, seed=0, span=5.0):
    """Values inside every format's representable range (SH in [-1, 0.99], f_dc within the colour range)."""
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    k = (degree + 1) ** 2
    sh = rng.uniform(-0.95, 0.95, (n, k, 3))
    sh[:, 0] = rng.uniform(-1.7, 1.7, (n, 3))  # 0.5 + C0 * dc stays in [0.02, 0.98]
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return GaussianModel(f(rng.uniform(-span, span, (n, 3))), f(q), f(rng.uniform(-6, 1, (n, 3))),
                         f(rng.uniform(-6, 6, n)), f(sh))


def _rotation_error_deg(qa, qb):
    qa, qb = qa.double(), qb.double()
    qb = qb * torch.sign((qa * qb).sum(1, keepdim=True))  # q and -q are the same rotation
    half = torch.asin(((qa - qb).norm(dim=1) / 2).clamp(max=1.0))  # stable near 0, unlike acos
    return float((4 * half).max()) * 180 / math.pi


def _alpha_err(a, b):
    return float((torch.sigmoid(a.double()) - torch.sigmoid(b.double())).abs().max())


# ------------------------------------------------------------------------------------------
# round trips PLY -> format -> PLY
# ------------------------------------------------------------------------------------------
def test_splat_round_trip_within_stated_precision(tmp_path):
    m = _model()
    save_model(m, tmp_path / "m.ply")
    save_model(load_model(tmp_path / "m.ply"), tmp_path / "m.splat")
    assert (tmp_path / "m.splat").stat().st_size == 32 * len(m)
    save_model(load_model(tmp_path / "m.splat"), tmp_path / "back.ply")
    r = load_model(tmp_path / "back.ply")
    assert len(r) == len(m) and r.sh_degree == 0
    assert torch.equal(r.means, m.means)  # float32, exact
    assert float((r.log_scales - m.log_scales).abs().max()) < 1e-6
    colour = lambda x: 0.5 + C0 * x.double()  # noqa: E731
    assert float((colour(r.sh[:, 0]) - colour(m.sh[:, 0])).abs().max()) <= 0.5 / 255 + 1e-7
    assert _alpha_err(r.opacity_logits, m.opacity_logits) <= 0.5 / 255 + 1e-7
    # components within 1/128 -> |dq| <= sqrt(3 (0.5/128)^2 + (1/128)^2) -> angle <= 2 asin(|dq|)
    bound = 2 * math.degrees(math.asin(math.sqrt(3 * (0.5 / 128) ** 2 + (1 / 128) ** 2)))
    err = _rotation_error_deg(r.quats, m.quats)
    assert err <= bound and bound < 1.2
    assert err > 0.1  # the quantisation is real (a codec that dropped it would not be tested)


@pytest.mark.parametrize("version", [4, 3])
def test_spz_round_trip_within_stated_precision(tmp_path, version):
    m = _model()
    save_model(m, tmp_path / "m.ply")
    write_spz(load_model(tmp_path / "m.ply"), tmp_path / "m.spz", version=version)
    save_model(load_model(tmp_path / "m.spz"), tmp_path / "back.ply")
    r = load_model(tmp_path / "back.ply")
    assert len(r) == len(m) and r.sh_degree == 3
    header, body = _spz_payload(tmp_path / "m.spz")
    assert header == (0x5053474E, version, len(m), 3, 12)
    assert len(body) == len(m) * (9 + 1 + 3 + 3 + 4 + 45)
    assert float((r.means - m.means).abs().max()) <= 2.0 ** -13 + 1e-6
    assert float((r.log_scales - m.log_scales).abs().max()) <= 1 / 32 + 1e-6
    assert _alpha_err(r.opacity_logits, m.opacity_logits) <= 0.5 / 255 + 1e-7
    assert float((r.sh[:, 0] - m.sh[:, 0]).abs().max()) <= 0.5 / (0.15 * 255) + 1e-6
    assert float((r.sh[:, 1:] - m.sh[:, 1:]).abs().max()) <= 0.5 / 128 + 1e-6
    e = 0.5 * (1 / math.sqrt(2)) / 511  # per stored component; the largest is derived
    bound = 2 * math.degrees(math.asin(math.sqrt(3 * e**2 + (3 * e * 2 / math.sqrt(2)) ** 2)))
    err = _rotation_error_deg(r.quats, m.quats)
    assert err <= bound < 0.37 and err > 0.01


def test_spz_uses_fewer_fractional_bits_for_large_scenes(tmp_path):
    m = _model(n=200, degree=0, span=3000.0)  # 3000 * 2^12 does not fit 24 bits, 3000 * 2^11 does
    save_model(m, tmp_path / "big.spz")
    bits = _spz_payload(tmp_path / "big.spz")[0][4]
    assert bits == 11 and (tmp_path / "big.spz").read_bytes()[13] == 11  # v4: the plain header's byte 13
    r = load_model(tmp_path / "big.spz")
    assert float((r.means.double() - m.means.double()).abs().max()) <= 2.0 ** -(bits + 1) + 1e-4


def test_spz_rdf_to_rub_matches_a_rotation_about_x(tmp_path):
    """The on-disk RUB frame is the PLY frame turned 180 degrees about x: decoding a file whose
    bytes were written without the flip must equal the model rotated by Sim3 (the SH oracle)."""
    m = _model(n=50)
    T = Sim3.from_params(0.0, [math.pi, 0.0, 0.0], [0.0, 0.0, 0.0])
    rotated = T.apply_to_model(m)
    signs = torch.tensor(rdf_rub_sh_signs(15))[None, :, None]
    assert float((rotated.sh[:, 1:] - m.sh[:, 1:] * signs).abs().max()) < 1e-5
    save_model(m, tmp_path / "m.spz")
    r = load_model(tmp_path / "m.spz")
    raw = _spz_payload(tmp_path / "m.spz")[1]
    p = np.frombuffer(raw, np.uint8, count=50 * 9, offset=0).reshape(50, 3, 3).astype(np.int32)
    fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
    fixed = np.where(fixed >= 1 << 23, fixed - (1 << 24), fixed) / 4096.0
    np.testing.assert_allclose(fixed, rotated.means.numpy(), atol=2.0 ** -13 + 1e-6)
    np.testing.assert_allclose(r.means.numpy(), m.means.numpy(), atol=2.0 ** -13 + 1e-6)


# ------------------------------------------------------------------------------------------
# hand-built files
# ------------------------------------------------------------------------------------------
def test_splat_hand_built_bytes(tmp_path):
    rec = struct.pack("<3f3f4B4B", 1.5, -2.0, 0.25, 0.1, 0.2, 0.4, 255, 0, 128, 191, 128, 255, 128, 128)
    (tmp_path / "one.splat").write_bytes(rec)
    m = load_model(tmp_path / "one.splat")
    np.testing.assert_allclose(m.means.numpy(), [[1.5, -2.0, 0.25]])
    np.testing.assert_allclose(m.log_scales.numpy(), np.log([[0.1, 0.2, 0.4]]), rtol=1e-6)
    np.testing.assert_allclose(m.sh[0, 0].numpy(), [(1 - 0.5) / C0, (0 - 0.5) / C0, (128 / 255 - 0.5) / C0],
                               rtol=1e-6)
    assert abs(float(torch.sigmoid(m.opacity_logits[0])) - 191 / 255) < 1e-6
    # (128, 255, 128, 128) -> (0, 127/128, 0, 0) -> unit (0, 1, 0, 0): 180 degrees about x
    np.testing.assert_allclose(m.quats.numpy(), [[0, 1, 0, 0]], atol=1e-7)
    # and writing it again gives the same bytes
    save_model(m, tmp_path / "again.splat")
    got = (tmp_path / "again.splat").read_bytes()
    assert got[:12] == rec[:12] and got[24:] == rec[24:]  # positions, colour, rotation: same bytes
    np.testing.assert_allclose(np.frombuffer(got[12:24], "<f4"), [0.1, 0.2, 0.4], rtol=2e-7)  # via log


def _spz_bytes(version, n, degree, bits, sections):
    return gzip.compress(struct.pack("<IIIBBBB", 0x5053474E, version, n, degree, bits, 0, 0) + b"".join(sections))


def test_spz_v3_hand_built(tmp_path):
    # one Gaussian at RUB (1.0, -0.5, 2.25) with 12 fractional bits -> PLY/RDF (1.0, 0.5, -2.25)
    pos = b"".join(int(round(v * 4096)).to_bytes(3, "little", signed=True) for v in (1.0, -0.5, 2.25))
    alpha = bytes([51])  # 0.2
    colour = bytes([128, 0, 255])  # f_dc = (c/255 - 0.5) / 0.15
    scale = bytes([160, 96, 0])  # log-scale = b/16 - 10 -> 0, -4, -10
    # RUB quaternion x y z w = (0.6, 0, 0, 0.8): largest is w (index 3); then x, y, z as sign+9 bits
    mag = int(511 * 0.6 / math.sqrt(0.5) + 0.5)
    comp = (((3 << 10 | mag) << 10 | 0) << 10) | 0
    rot = struct.pack("<I", comp)
    # degree 1: three coefficients (y, z, x functions), r g b each; 128 + 64 = 0.5, 128 - 32 = -0.25
    sh = bytes([192, 96, 128, 192, 96, 128, 192, 96, 128])
    (tmp_path / "v3.spz").write_bytes(_spz_bytes(3, 1, 1, 12, [pos, alpha, colour, scale, rot, sh]))
    m = load_model(tmp_path / "v3.spz")
    np.testing.assert_allclose(m.means.numpy(), [[1.0, 0.5, -2.25]])
    assert abs(float(torch.sigmoid(m.opacity_logits[0])) - 0.2) < 1e-6
    np.testing.assert_allclose(m.sh[0, 0].numpy(), [(128 / 255 - 0.5) / 0.15, -0.5 / 0.15, 0.5 / 0.15], rtol=1e-6)
    np.testing.assert_allclose(m.log_scales.numpy(), [[0.0, -4.0, -10.0]])
    # RUB -> RDF negates y, z of the quaternion: (w, x, y, z) = (0.8, 0.6, -0, -0), to the 9-bit step
    np.testing.assert_allclose(m.quats.numpy(), [[0.8, 0.6, 0, 0]], atol=1e-3)
    # SH degree 1 under y,z -> -y,-z: the y and z functions change sign, x does not
    np.testing.assert_allclose(m.sh[0, 1:].numpy(), [[-0.5, 0.25, 0], [-0.5, 0.25, 0], [0.5, -0.25, 0]])


def test_spz_v2_first_three_quaternion(tmp_path):
    pos = bytes(9)
    # x y z as (q + 1) * 127.5: (0.6, 0, 0) -> w = 0.8
    rot = bytes([int(round(1.6 * 127.5)), 128, 128])
    (tmp_path / "v2.spz").write_bytes(_spz_bytes(2, 1, 0, 12, [pos, bytes([255]), bytes(3), bytes(3), rot]))
    m = load_model(tmp_path / "v2.spz")
    assert torch.isfinite(m.opacity_logits).all()  # alpha 255 gives a finite logit
    np.testing.assert_allclose(m.quats.numpy(), [[0.8, 0.6, 0, 0]], atol=5e-3)


def _ngsp(n, degree, bits, arrays, records=b"", flags=0):
    """A version 4 file built here from the published layout (README "File layout (version 4)")."""
    streams = [a for a in arrays if a]
    packed = [zstandard.ZstdCompressor(level=3).compress(a) for a in streams]
    head = struct.pack("<IIIBBBBI", 0x5053474E, 4, n, degree, bits, flags | (2 if records else 0), len(streams),
                       32 + len(records)) + bytes(12)
    toc = b"".join(struct.pack("<QQ", len(c), len(a)) for c, a in zip(packed, streams))
    return head + records + toc + b"".join(packed)


def _one_gaussian_v3_arrays():
    pos = b"".join(int(round(v * 4096)).to_bytes(3, "little", signed=True) for v in (1.0, -0.5, 2.25))
    mag = int(511 * 0.6 / math.sqrt(0.5) + 0.5)
    rot = struct.pack("<I", ((3 << 10 | mag) << 10 | 0) << 10)  # x y z w = (0.6, 0, 0, 0.8)
    sh = bytes([192, 96, 128, 192, 96, 128, 192, 96, 128])
    return [pos, bytes([51]), bytes([128, 0, 255]), bytes([160, 96, 0]), rot, sh]


def _record(kind, payload):
    return struct.pack("<II", kind, len(payload)) + payload


def test_spz_v4_hand_built(tmp_path):
    """The v3 Gaussian above in a version 4 container decodes to the same values; an unknown extension
    record is skipped by its length."""
    arrays = _one_gaussian_v3_arrays()
    (tmp_path / "v3.spz").write_bytes(_spz_bytes(3, 1, 1, 12, arrays))
    (tmp_path / "v4.spz").write_bytes(_ngsp(1, 1, 12, arrays, records=_record(0xADBE0002, struct.pack("<3f", 0, 1, 2))))
    a, b = load_model(tmp_path / "v3.spz"), load_model(tmp_path / "v4.spz")
    np.testing.assert_allclose(b.means.numpy(), [[1.0, 0.5, -2.25]])
    np.testing.assert_allclose(b.quats.numpy(), [[0.8, 0.6, 0, 0]], atol=1e-3)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    # degree 0: no SH stream at all (5 streams)
    (tmp_path / "d0.spz").write_bytes(_ngsp(1, 0, 12, arrays[:5]))
    assert (tmp_path / "d0.spz").read_bytes()[15] == 5
    assert load_model(tmp_path / "d0.spz").sh_degree == 0


@pytest.mark.parametrize("code,signs", [(6, (1, 1, 1)), (4, (1, -1, -1)), (7, (-1, -1, 1)), (0, (1, 1, 1))])
def test_spz_v4_coordinate_system_extension(tmp_path, code, signs):
    """SPZ_ADOBE_coordinate_system: data stored in RDF (6) is photoreg's frame as is, RUB (4) is the
    default flip, LUF (7) negates x and y (quaternion: x sy sz, y sx sz, z sx sy; SH by parity)."""
    arrays = _one_gaussian_v3_arrays()
    (tmp_path / "c.spz").write_bytes(_ngsp(1, 1, 12, arrays, records=_record(0xADBE0003, struct.pack("<I", code))))
    m = load_model(tmp_path / "c.spz")
    s = np.array(signs, float)
    np.testing.assert_allclose(m.means.numpy(), [np.array([1.0, -0.5, 2.25]) * s])
    qx = 0.6 * s[1] * s[2]
    np.testing.assert_allclose(m.quats.numpy(), [[0.8, qx, 0, 0]], atol=1e-3)
    raw = np.array([[0.5, -0.25, 0]] * 3)  # degree-1 functions y, z, x (rows), r g b
    np.testing.assert_allclose(m.sh[0, 1:].numpy(), raw * np.array([s[1], s[2], s[0]])[:, None], atol=1e-7)


def test_spz_v4_refusals(tmp_path, capsys):
    arrays = _one_gaussian_v3_arrays()
    (tmp_path / "rot.spz").write_bytes(_ngsp(1, 1, 12, arrays, records=_record(0xADBE0003, struct.pack("<I", 13))))
    assert "rotated coordinate system LFD" in _exit2(capsys, tmp_path / "rot.spz", tmp_path / "o.ply")
    d4 = arrays[:5] + [bytes(72)]
    (tmp_path / "d4.spz").write_bytes(_ngsp(1, 4, 12, d4))
    assert "SH degree 4" in _exit2(capsys, tmp_path / "d4.spz", tmp_path / "o.ply")
    good = _ngsp(1, 1, 12, arrays)
    (tmp_path / "cut.spz").write_bytes(good[:-3])
    assert "truncated" in _exit2(capsys, tmp_path / "cut.spz", tmp_path / "o.ply")
    bad = bytearray(good)
    bad[15] = 4  # stream count that does not fit the degree
    (tmp_path / "n.spz").write_bytes(bytes(bad))
    assert "streams" in _exit2(capsys, tmp_path / "n.spz", tmp_path / "o.ply")
    bad = bytearray(good)
    bad[32 + 16 * 6] ^= 0xFF  # the first zstd frame's magic number
    (tmp_path / "z.spz").write_bytes(bytes(bad))
    _exit2(capsys, tmp_path / "z.spz", tmp_path / "o.ply")


def test_compressed_ply_write_within_the_files_precision(tmp_path):
    """photoreg's compressed PLY, parsed here with plyfile: each value within half a quantiser step of
    the chunk range the file records, every Gaussian present once (the file is in Morton order)."""
    plyfile = pytest.importorskip("plyfile", reason="plyfile (test-only oracle) is not installed")
    from scipy.spatial import cKDTree

    m = _model(n=1000)
    save_model(m, tmp_path / "m.compressed.ply")
    ply = plyfile.PlyData.read(str(tmp_path / "m.compressed.ply"))
    chunk, vert = ply["chunk"].data, ply["vertex"].data
    assert len(chunk) == 4 and len(vert) == 1000 and len(ply["sh"].data.dtype.names) == 45
    r = load_model(tmp_path / "m.compressed.ply")
    dist, idx = cKDTree(m.means.numpy()).query(r.means.numpy())
    assert sorted(idx) == list(range(1000))
    ci = np.arange(1000) // 256
    o = {k: getattr(m, k)[idx].double().numpy() for k in ("means", "log_scales", "sh", "quats", "opacity_logits")}
    for j, (a, bits) in enumerate((("x", 11), ("y", 10), ("z", 11))):
        span = (chunk[f"max_{a}"] - chunk[f"min_{a}"]).astype(float)[ci]
        assert (np.abs(r.means[:, j].double().numpy() - o["means"][:, j]) <= span / (2 * (2**bits - 1)) + 1e-5).all()
        span = (chunk[f"max_scale_{a}"] - chunk[f"min_scale_{a}"]).astype(float)[ci]
        assert (np.abs(r.log_scales[:, j].double().numpy() - o["log_scales"][:, j])
                <= span / (2 * (2**bits - 1)) + 1e-5).all()
    for j, c in enumerate("rgb"):
        span = (chunk[f"max_{c}"] - chunk[f"min_{c}"]).astype(float)[ci]
        err = np.abs(C0 * (r.sh[:, 0, j].double().numpy() - o["sh"][:, 0, j]))
        assert (err <= span / 510 + 1e-6).all()
    a_err = np.abs(1 / (1 + np.exp(-r.opacity_logits.double().numpy())) - 1 / (1 + np.exp(-o["opacity_logits"])))
    assert a_err.max() <= 0.5 / 255 + 1e-6
    assert np.abs(r.sh[:, 1:].double().numpy() - o["sh"][:, 1:]).max() <= 8 / 256 / 2 + 1e-6  # trunc, centre decode
    e = math.sqrt(2) / 1023 / 2
    bound = 2 * math.degrees(math.asin(math.sqrt(3 * e**2 + (3 * e) ** 2)))
    assert _rotation_error_deg(r.quats, torch.tensor(o["quats"])) <= bound


def test_compressed_ply_hand_built(tmp_path):
    header = "\n".join([
        "ply", "format binary_little_endian 1.0",
        "element chunk 1",
        *[f"property float {n}" for n in ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                                          "min_scale_x", "min_scale_y", "min_scale_z",
                                          "max_scale_x", "max_scale_y", "max_scale_z"]],
        "element vertex 2",
        *[f"property uint {n}" for n in ["packed_position", "packed_rotation", "packed_scale", "packed_color"]],
        "element sh 2", *[f"property uchar f_rest_{i}" for i in range(9)],
        "end_header"]) + "\n"
    chunk = struct.pack("<12f", 0, 0, 0, 2, 4, 8, -5, -5, -5, -1, -1, -1)
    # vertex 0: position fractions (2047, 0, 1023) -> (2, 0, 8 * 1023/2047); all-max scale; colour
    # (255, 0, 51, 204); rotation: largest w (index 0), others (x, y, z) at the middle code 511/1023
    p0 = (2047 << 21) | (0 << 11) | 1023
    s0 = (2047 << 21) | (1023 << 11) | 2047
    c0 = (255 << 24) | (0 << 16) | (51 << 8) | 204
    r0 = (0 << 30) | (511 << 20) | (511 << 10) | 511
    # vertex 1: everything at zero; rotation index 3 (z largest), a = b = c = 0 -> -0.5 * sqrt 2 each
    v = struct.pack("<8I", p0, r0, s0, c0, 0, (3 << 30), 0, 0)
    sh = bytes([0, 255, 128, 64, 0, 0, 0, 0, 0]) + bytes(9)
    (tmp_path / "c.compressed.ply").write_bytes(header.encode() + chunk + v + sh)
    m = load_model(tmp_path / "c.compressed.ply")
    np.testing.assert_allclose(m.means.numpy(), [[2, 0, 8 * 1023 / 2047], [0, 0, 0]], rtol=1e-6)
    np.testing.assert_allclose(m.log_scales.numpy(), [[-1, -1, -1], [-5, -5, -5]])
    np.testing.assert_allclose(m.sh[0, 0].numpy(), [0.5 / C0, -0.5 / C0, (0.2 - 0.5) / C0], rtol=1e-5)
    assert abs(float(torch.sigmoid(m.opacity_logits[0])) - 0.8) < 1e-6
    d = (511 / 1023 - 0.5) * math.sqrt(2)
    w = math.sqrt(1 - 3 * d * d)
    np.testing.assert_allclose(m.quats[0].numpy(), [w, d, d, d], atol=1e-6)
    # vertex 1: components -1/sqrt 2 each on w x y -> norm 1.22 > 1, largest derived as 0; renormalised
    np.testing.assert_allclose(m.quats[1].numpy(), np.array([-1, -1, -1, 0]) / math.sqrt(3), atol=1e-6)
    # SH bytes 0 -> -4, 255 -> +4, b -> ((b + 0.5)/256 - 0.5) * 8; channel-major f_rest
    expect_r = [-4.0, 4.0, ((128.5 / 256) - 0.5) * 8]
    np.testing.assert_allclose(m.sh[0, 1:, 0].numpy(), expect_r, rtol=1e-6)
    np.testing.assert_allclose(m.sh[0, 1:, 1].numpy(), [((64.5 / 256) - 0.5) * 8, -4, -4], rtol=1e-6)
    # a compressed PLY named plain .ply is recognised by its header too
    (tmp_path / "plain_name.ply").write_bytes((tmp_path / "c.compressed.ply").read_bytes())
    assert torch.equal(load_model(tmp_path / "plain_name.ply").means, m.means)


# ------------------------------------------------------------------------------------------
# bad files -> exit 2 naming the file
# ------------------------------------------------------------------------------------------
def _exit2(capsys, path, out):
    rc = main(["convert", str(path), str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(path) in err and "Traceback" not in err
    assert not out.exists()
    return err


def test_bad_files_exit_2(tmp_path, capsys):
    m = _model(n=300)
    save_model(m, tmp_path / "m.splat")
    save_model(m, tmp_path / "m.spz")
    data = (tmp_path / "m.splat").read_bytes()
    (tmp_path / "t.splat").write_bytes(data[:-5])
    assert "multiple of 32" in _exit2(capsys, tmp_path / "t.splat", tmp_path / "o.ply")
    (tmp_path / "e.splat").write_bytes(b"")
    assert "empty" in _exit2(capsys, tmp_path / "e.splat", tmp_path / "o.ply")
    spz = (tmp_path / "m.spz").read_bytes()
    (tmp_path / "t.spz").write_bytes(spz[: len(spz) // 2])
    assert "truncated" in _exit2(capsys, tmp_path / "t.spz", tmp_path / "o.ply")
    (tmp_path / "g.spz").write_bytes(spz[:20] + bytes(64))
    assert "spz" in _exit2(capsys, tmp_path / "g.spz", tmp_path / "o.ply")
    (tmp_path / "magic.spz").write_bytes(gzip.compress(b"XXXX" + bytes(60)))
    assert "magic" in _exit2(capsys, tmp_path / "magic.spz", tmp_path / "o.ply")
    (tmp_path / "v4.spz").write_bytes(b"NGSP" + struct.pack("<IIBBBBI", 4, 1, 0, 12, 0, 5, 32) + bytes(12))
    assert "table of contents" in _exit2(capsys, tmp_path / "v4.spz", tmp_path / "o.ply")
    (tmp_path / "v5.spz").write_bytes(b"NGSP" + struct.pack("<IIBBBBI", 5, 1, 0, 12, 0, 5, 32) + bytes(12))
    assert "version 5" in _exit2(capsys, tmp_path / "v5.spz", tmp_path / "o.ply")
    (tmp_path / "v9.spz").write_bytes(_spz_bytes(9, 1, 0, 12, [bytes(20)]))
    assert "version 9" in _exit2(capsys, tmp_path / "v9.spz", tmp_path / "o.ply")
    (tmp_path / "text.spz").write_bytes(b"hello world")
    _exit2(capsys, tmp_path / "text.spz", tmp_path / "o.ply")
    cply = tmp_path / "c.compressed.ply"
    test_compressed_ply_hand_built(tmp_path)
    (tmp_path / "tc.compressed.ply").write_bytes(cply.read_bytes()[:-10])
    assert "truncated" in _exit2(capsys, tmp_path / "tc.compressed.ply", tmp_path / "o.ply")
    _exit2(capsys, tmp_path / "missing.spz", tmp_path / "o.ply")


def test_convert_cli(tmp_path, capsys):
    import json

    m = _model(n=500)
    save_model(m, tmp_path / "a.ply")
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "a.spz"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gaussians"] == 500 and doc["format"] == ".spz" and doc["sh_degree_out"] == 3
    assert doc["bytes"] == (tmp_path / "a.spz").stat().st_size
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "a.spz")]) == 2  # exists
    assert "--overwrite" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "a.spz"), "--overwrite"]) == 0
    assert main(["convert", str(tmp_path / "a.spz"), str(tmp_path / "b.splat")]) == 0
    assert "SH degree 3 -> 0" in capsys.readouterr().out
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "x.compressed.ply")]) == 0
    assert len(load_model(tmp_path / "x.compressed.ply")) == 500
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "v3.spz"), "--spz-version", "3"]) == 0
    assert (tmp_path / "v3.spz").read_bytes()[:2] == b"\x1f\x8b" and (tmp_path / "a.spz").read_bytes()[:4] == b"NGSP"
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "v3.ply"), "--spz-version", "3"]) == 2
    assert main(["convert", str(tmp_path / "a.ply"), str(tmp_path / "x.obj")]) == 2
    # other commands take the formats through load_model/save_model
    assert main(["transform", str(tmp_path / "a.spz"), str(tmp_path / "t.splat"), "--translate", "1,0,0"]) == 0
    assert len(load_model(tmp_path / "t.splat")) == 500
    with pytest.raises(InputError):
        save_model(GaussianModel.empty(), tmp_path / "empty.splat")
