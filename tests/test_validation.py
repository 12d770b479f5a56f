"""Specific messages for malformed inputs found by the fuzz test's operators, the in-place transform
against the functional one, and chunked PLY reading/writing against one-block results."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from photoreg import cli
from photoreg.errors import InputError
from photoreg.geometry.sim3 import Sim3
from photoreg.geometry.transform import transform_model
from photoreg.io import ply as ply_mod
from photoreg.io import read_cameras, read_ply, save_model
from photoreg.io.validate import check_model, clean_model
from photoreg.model import GaussianModel


def _model(n=50, degree=3, seed=0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    m = GaussianModel(torch.randn(n, 3, generator=g), q / q.norm(dim=1, keepdim=True),
                      torch.randn(n, 3, generator=g) * 0.2 - 3, torch.randn(n, generator=g),
                      torch.randn(n, (degree + 1) ** 2, 3, generator=g))
    nrm = np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)
    m.extras.update({"nx": nrm[:, 0].copy(), "ny": nrm[:, 1].copy(), "nz": nrm[:, 2].copy()})
    return m


def test_header_body_mismatch_and_truncation(tmp_path):
    p = tmp_path / "m.ply"
    save_model(_model(), p)
    data = p.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    (tmp_path / "extra.ply").write_bytes(data + b"\0" * 8)
    with pytest.raises(InputError, match="header/body mismatch.*8 more"):
        read_ply(tmp_path / "extra.ply")
    (tmp_path / "fewer.ply").write_bytes(head.replace(b"element vertex 50", b"element vertex 49") + b"end_header\n" + body)
    with pytest.raises(InputError, match="header/body mismatch"):
        read_ply(tmp_path / "fewer.ply")
    (tmp_path / "short.ply").write_bytes(data[:-1])
    with pytest.raises(InputError, match="truncated PLY"):
        read_ply(tmp_path / "short.ply")
    # a trailing face element whose list data is cut short
    face_head = head + b"\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
    face = b"\x03" + np.arange(3, dtype="<i4").tobytes()
    (tmp_path / "face.ply").write_bytes(face_head + body + face * 2)
    assert len(read_ply(tmp_path / "face.ply")) == 50
    (tmp_path / "face_cut.ply").write_bytes(face_head + body + face + face[:5])
    with pytest.raises(InputError, match="truncated PLY: element 'face'"):
        read_ply(tmp_path / "face_cut.ply")
    # ascii: rows beyond the declared count (including a count of 0)
    text = b"ply\nformat ascii 1.0\nelement vertex %d\n" + b"".join(
        b"property float %s\n" % n.encode() for n in ply_mod._REQUIRED) + b"end_header\n"
    row = b" ".join([b"0"] * 10 + [b"1", b"0", b"0", b"0"]) + b"\n"
    (tmp_path / "a.ply").write_bytes(text % 2 + row * 2)
    assert len(read_ply(tmp_path / "a.ply")) == 2
    for count in (0, 1):
        (tmp_path / "a.ply").write_bytes(text % count + row * 2)
        with pytest.raises(InputError, match="header/body mismatch"):
            read_ply(tmp_path / "a.ply")


def test_chunked_read_and_write_equal_one_block(tmp_path, monkeypatch):
    m = _model(n=1001, degree=2)
    m.extras["label"] = np.arange(1001, dtype=np.uint8)
    save_model(m, tmp_path / "one.ply")
    monkeypatch.setattr(ply_mod, "_CHUNK_BYTES", 1000)  # a few rows per chunk, a ragged last chunk
    save_model(m, tmp_path / "many.ply")
    assert (tmp_path / "many.ply").read_bytes() == (tmp_path / "one.ply").read_bytes()
    got = read_ply(tmp_path / "many.ply")
    for k, v in m.tensors().items():
        torch.testing.assert_close(got.tensors()[k], v, rtol=0, atol=1e-7)
    assert got.extras["label"].tolist() == m.extras["label"].tolist()


def test_inplace_transform_equals_functional(monkeypatch):
    import photoreg.geometry.transform as tr

    monkeypatch.setattr(tr, "_CHUNK", 7)  # several blocks
    T = Sim3.from_params(0.4, [0.3, -1.2, 2.0], [1.0, -2.0, 0.5])
    m = _model(n=40)
    expect = transform_model(m, T)
    work = m.clone()
    got = transform_model(work, T, inplace=True)
    assert got is work
    for k, v in expect.tensors().items():
        torch.testing.assert_close(got.tensors()[k], v, rtol=1e-6, atol=1e-6)
    for k in ("nx", "ny", "nz"):
        np.testing.assert_allclose(got.extras[k], expect.extras[k], rtol=1e-6, atol=1e-6)


def test_check_model_counts_each_problem_once():
    m = _model(n=30, degree=0)
    ls = m.log_scales.clone()
    ls[0] = float("nan")
    ls[1, 0] = 45.0
    ls[2] = -80.0
    q = m.quats.clone()
    q[3] = 0
    q[0] = 0  # also non-finite: counted there only
    op = m.opacity_logits.clone()
    op[4:7] = torch.tensor([400.0, -25.0, 19.0])
    m2 = m.replace(log_scales=ls, quats=q, opacity_logits=op)
    c = check_model(m2, "f.ply")
    assert (c.non_finite, c.huge_scale, c.zero_scale, c.zero_quat, c.saturated_opacity) == (1, 1, 1, 1, 2)
    kept, c2 = clean_model(m2, "f.ply")
    assert len(kept) == 26 and c2.dropped == 4
    assert check_model(kept).dropped == 0
    with pytest.raises(InputError, match="at least 27"):
        clean_model(m2, "f.ply", min_gaussians=27)
    same = m.replace(means=torch.zeros(30, 3))
    with pytest.raises(InputError, match="coincide"):
        clean_model(same, "f.ply", min_gaussians=10)


def _inria(**over):
    e = {"id": 0, "img_name": "v", "width": 200, "height": 100, "position": [0, 0, 0],
         "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "fx": 100.0, "fy": 100.0}
    e.update(over)
    return e


@pytest.mark.parametrize("over, pattern", [
    ({"cx": 250.0}, "principal point"),
    ({"cy": -1.0}, "principal point"),
    ({"fx": 0.5}, "field of view"),
    ({"fx": 100.0, "fy": 5000.0}, "pixel aspect"),
    ({"width": 100000}, "larger than"),
    ({"fx": 10**400}, "not finite"),
])
def test_impossible_intrinsics(tmp_path, over, pattern):
    p = tmp_path / "cameras.json"
    text = json.dumps([_inria(**{k: (1e999 if v == 10**400 else v) for k, v in over.items()})])
    p.write_text(text.replace("Infinity", "1" + "0" * 400))  # a JSON integer beyond the double range
    with pytest.raises(InputError, match=pattern):
        read_cameras(p)


def test_matrix_file_needs_numbers(tmp_path, capsys):
    m = tmp_path / "m.ply"
    save_model(_model(n=20), m)
    M = np.eye(4).tolist()
    for bad, pattern in ((dict(matrix=[[*r[:3], "1"] for r in M]), "not a number"),
                         (dict(matrix=[[1e308] * 4] * 3 + [[0, 0, 0, 1]]), "similarity"),
                         ("[" * 100000, "nested too deeply|invalid JSON")):
        f = tmp_path / "T.json"
        f.write_text(bad if isinstance(bad, str) else json.dumps(bad))
        rc = cli.main(["transform", str(m), str(tmp_path / "o.ply"), "--matrix", str(f)])
        err = capsys.readouterr().err
        assert rc == 2 and str(f) in err, err
        assert re.search(pattern, err), err
        assert not (tmp_path / "o.ply").exists()
