"""Output safety of `photoreg register` (transform and render are covered in test_cli.py): no
overwrite without --overwrite, never into an input, nothing half-written or left over when the
write is interrupted (Ctrl-C) or the disk is full, no stale fused.ply beside a failed result,
and no output directory at all for a bad input. Also: non-finite and degenerate Gaussians are
dropped with a count, and differing SH degrees are fused at the common degree, saying so.

register() itself is replaced by a stub returning a chosen result (these tests are about the
files the command writes, not the estimate); the fused model it writes is checked against a
transform computed here.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from photoreg import cli
from photoreg.geometry.sim3 import Sim3
from photoreg.io import load_model, save_model
from photoreg.model import GaussianModel

plyfile = pytest.importorskip("plyfile", reason="plyfile (test-only oracle) is not installed")


def _model(n=60, degree=1, seed=0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    q = torch.randn(n, 4, generator=g)
    return GaussianModel(torch.randn(n, 3, generator=g), q / q.norm(dim=1, keepdim=True),
                         torch.randn(n, 3, generator=g) * 0.2 - 3, torch.randn(n, generator=g),
                         torch.randn(n, k, 3, generator=g) * 0.3)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _listing(d: Path) -> dict[str, str]:
    return {p.name: _sha(p) for p in sorted(d.iterdir())} if d.exists() else {}


TRUTH = Sim3(torch.tensor(2.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
             torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


@pytest.fixture
def stub(monkeypatch):
    """register() -> a result with TRUTH; state['success'] chooses success or failure. Patched (and
    restored) also where modules bound the name at import: a first import of photoreg.multi while
    the stub is on would keep the fake for every later test of the session."""
    from photoreg.multi import fleet, graph
    from photoreg.registration import pipeline

    state = {"success": True, "seen": []}

    def fake(a, b, cams_a=None, cams_b=None, config=None, **kw):
        state["seen"].append((a, b))
        ok = state["success"]
        return pipeline.RegistrationResult(TRUTH, ok, 0.9 if ok else 0.1, "ok" if ok else "stub failure",
                                           {"coarse": {"n_inliers": 50}}, {"total": 0.0})

    for module in (pipeline, graph, fleet):
        monkeypatch.setattr(module, "register", fake)
    return state


@pytest.fixture
def pair(tmp_path):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(_model(seed=1), a)
    save_model(_model(seed=2), b)
    return a, b


def _run(capsys, *argv):
    rc = cli.main([str(x) for x in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _errors(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("photoreg:") and not ln.startswith("photoreg: warning")]


def test_register_writes_fused_model_and_json(pair, tmp_path, capsys, stub):
    a, b = pair
    out = tmp_path / "out"
    rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet")
    assert rc == 0, err
    assert sorted(os.listdir(out)) == ["fused.ply", "registration.json"]
    doc = json.loads((out / "registration.json").read_text())
    assert doc["success"] is True and doc["models"][1]["scale"] == pytest.approx(2.0)
    v = plyfile.PlyData.read(str(out / "fused.ply"))["vertex"].data
    xa = np.stack([plyfile.PlyData.read(str(a))["vertex"].data[c] for c in "xyz"], 1)
    xb = np.stack([plyfile.PlyData.read(str(b))["vertex"].data[c] for c in "xyz"], 1)
    expect = np.concatenate([xa, 2.0 * xb + [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.stack([v[c] for c in "xyz"], 1), expect, rtol=1e-6, atol=1e-6)


def test_register_refuses_existing_outputs_without_overwrite(pair, tmp_path, capsys, stub):
    a, b = pair
    out = tmp_path / "out"
    out.mkdir()
    for name in ("fused.ply", "registration.json"):  # either one alone is refused
        for p in out.iterdir():
            p.unlink()
        (out / name).write_bytes(b"precious " + name.encode())
        before = _listing(out)
        rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet")
        assert rc == 2
        (line,) = _errors(err)
        assert name in line and "--overwrite" in line
        assert _listing(out) == before
    rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet", "--overwrite")
    assert rc == 0, err
    assert json.loads((out / "registration.json").read_text())["success"] is True
    assert len(load_model(out / "fused.ply")) == 120


def test_register_never_writes_into_an_input(tmp_path, capsys, stub):
    out = tmp_path / "out"
    out.mkdir()
    a, b = out / "fused.ply", tmp_path / "b.ply"  # an input where the output would go
    save_model(_model(seed=1), a)
    save_model(_model(seed=2), b)
    before = _listing(out)
    for flags in ([], ["--overwrite"]):
        rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet", *flags)
        assert rc == 2, err
        (line,) = _errors(err)
        assert "fused.ply" in line
        assert _listing(out) == before
    rc, _, err = _run(capsys, "register", tmp_path / "b.ply", a, "-o", b, "--quiet", "--overwrite")
    assert rc == 2 and "b.ply" in _errors(err)[0]  # an input file as the output directory


def _break_ply_writer(monkeypatch, exc, keep=300):
    """write_ply writes `keep` bytes through the real atomic writer, then raises `exc`."""
    import photoreg.io.ply as ply_mod

    real = ply_mod.atomic_write

    @contextlib.contextmanager
    def failing(path, mode="wb"):
        with real(path, mode) as fh:
            class Partial:
                def write(self, data):
                    fh.write(bytes(memoryview(data).cast("B")[:keep]))
                    fh.flush()
                    raise exc
            yield Partial()

    monkeypatch.setattr(ply_mod, "atomic_write", failing)


@pytest.mark.parametrize("exc, code", [(KeyboardInterrupt(), 130),
                                       (OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)), 2)])
@pytest.mark.parametrize("previous", [False, True])
def test_interrupted_register_leaves_previous_state(pair, tmp_path, capsys, stub, monkeypatch, exc, code, previous):
    a, b = pair
    out = tmp_path / "out"
    if previous:
        out.mkdir()
        (out / "fused.ply").write_bytes(b"old fused")
        (out / "registration.json").write_text("{\"old\": true}")
    before = _listing(out)
    _break_ply_writer(monkeypatch, exc)
    rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet", *(["--overwrite"] if previous else []))
    assert rc == code, err
    (line,) = _errors(err)
    assert ("interrupted" in line) if code == 130 else ("fused.ply" in line and "cannot write" in line)
    assert ".part" not in line
    # neither registration.json nor fused.ply was replaced, and no temporary file is left
    assert _listing(out) == before
    if not previous:
        assert not out.exists() or os.listdir(out) == []


def test_failed_rerun_removes_stale_fused_model(pair, tmp_path, capsys, stub):
    a, b = pair
    out = tmp_path / "out"
    rc, _, _ = _run(capsys, "register", a, b, "-o", out, "--quiet")
    assert rc == 0 and (out / "fused.ply").exists()
    stub["success"] = False
    rc, _, err = _run(capsys, "register", a, b, "-o", out, "--quiet", "--overwrite")
    assert rc == 3, err
    assert sorted(os.listdir(out)) == ["registration.json"]  # the old fused.ply no longer stands beside it
    assert json.loads((out / "registration.json").read_text())["success"] is False


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nend_header\n", b"garbage"])
def test_bad_input_creates_no_output_directory(pair, tmp_path, capsys, stub, content):
    a, _ = pair
    bad = tmp_path / "bad.ply"
    bad.write_bytes(content)
    out = tmp_path / "nested" / "out"
    rc, _, err = _run(capsys, "register", a, bad, "-o", out, "--quiet")
    assert rc == 2
    (line,) = _errors(err)
    assert str(bad) in line
    assert not (tmp_path / "nested").exists()
    assert not stub["seen"]


def test_non_finite_and_degenerate_gaussians_dropped_with_counts(tmp_path, capsys, stub):
    m = _model(n=60, seed=3)
    means, quats, ls, op, sh = (t.clone() for t in m.tensors().values())
    means[0, 0] = float("nan")
    sh[1, 2, 1] = float("inf")
    op[2] = float("-inf")
    quats[3] = 0.0
    ls[4, 1] = 60.0  # beyond MAX_LOG_SCALE
    ls[5] = -60.0  # all three axes: zero size
    op[6:9] = 400.0  # saturated: kept
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(GaussianModel(means, quats, ls, op, sh), a)
    save_model(_model(seed=4), b)
    rc, _, err = _run(capsys, "register", a, b, "-o", tmp_path / "out", "--quiet")
    assert rc == 0, err
    warn = [ln for ln in err.splitlines() if "warning" in ln and str(a) in ln]
    assert any("dropped 6 of 60 Gaussians" in ln and "3 with NaN/infinite values" in ln
               and "1 with zero-norm rotations" in ln and "1 with huge scales" in ln and "1 with zero scales" in ln
               for ln in warn), err
    assert any("3 opacity logits are saturated" in ln for ln in warn), err
    got_a, _ = stub["seen"][0]
    assert len(got_a) == 54 and bool(got_a.finite_mask().all())
    assert int((got_a.opacity_logits == 400).sum()) == 3
    # the kept Gaussians are exactly rows 6.. of the file, unchanged
    np.testing.assert_array_equal(got_a.means.numpy(), means[6:].numpy())
    doc = json.loads((tmp_path / "out" / "registration.json").read_text())
    assert doc["models"][0]["input_check"]["dropped"] == 6
    fused = load_model(tmp_path / "out" / "fused.ply")
    assert len(fused) == 54 + 60 and bool(fused.finite_mask().all())
    # transform drops them too, and says so
    rc, _, err = _run(capsys, "transform", a, tmp_path / "t.ply", "--scale", 2)
    assert rc == 0 and "dropped 6 of 60" in err
    assert len(load_model(tmp_path / "t.ply")) == 54
    # info reports without dropping
    rc, out, _ = _run(capsys, "info", a)
    assert rc == 0 and "Would be dropped  6 " in out and re.search(r"^Gaussians\s+60$", out, re.M)


def test_differing_sh_degrees_fused_at_common_degree(tmp_path, capsys, stub):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(_model(degree=3, seed=5), a)
    save_model(_model(degree=1, seed=6), b)
    rc, _, err = _run(capsys, "register", a, b, "-o", tmp_path / "out", "--quiet")
    assert rc == 0, err
    (note,) = [ln for ln in err.splitlines() if "SH degrees differ" in ln]
    assert f"{a} degree 3" in note and f"{b} degree 1" in note and "SH degree 1" in note
    doc = json.loads((tmp_path / "out" / "registration.json").read_text())
    assert any("SH degrees differ" in n for n in doc["notes"])
    names = plyfile.PlyData.read(str(tmp_path / "out" / "fused.ply"))["vertex"].data.dtype.names
    assert len([n for n in names if n.startswith("f_rest_")]) == 9  # degree 1


@pytest.mark.parametrize("n", [0, 5])
def test_empty_or_tiny_model_is_bad_input_for_register(tmp_path, capsys, stub, n):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(_model(n=n) if n else GaussianModel.empty(1), a)
    save_model(_model(seed=2), b)
    rc, _, err = _run(capsys, "register", a, b, "-o", tmp_path / "out", "--quiet")
    assert rc == 2
    (line,) = _errors(err)
    assert str(a) in line and ("no Gaussians" in line if n == 0 else "at least 10" in line)
    rc, out, err = _run(capsys, "info", a)  # a well-formed file: info describes it
    assert rc == 0, err


def test_register_fuses_by_select_when_both_cameras_are_given(pair, tmp_path, capsys, stub):
    from photoreg.camera import Camera
    from photoreg.io import write_cameras_json
    from photoreg.fusion.fuse import fuse

    a, b = pair
    cams = [Camera.look_at((x, 0.0, 4.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=64, height=64) for x in (-1, 0, 1)]
    ca, cb = tmp_path / "ca.json", tmp_path / "cb.json"
    write_cameras_json(cams, ca)
    write_cameras_json(cams[1:], cb)
    out = tmp_path / "out"
    rc, _, err = _run(capsys, "register", a, b, "--cameras-a", ca, "--cameras-b", cb, "-o", out, "--quiet")
    assert rc == 0, err
    doc = json.loads((out / "registration.json").read_text())
    fused = load_model(out / "fused.ply")
    assert doc["fusion"] == {"mode": "select", "gaussians": [60, 60], "fused_gaussians": len(fused),
                             "with_cameras": True}
    from photoreg.io import read_cameras

    expect = fuse([load_model(a), load_model(b)], [Sim3.identity(), TRUTH], mode="select",
                  cameras=[read_cameras(ca), read_cameras(cb)])
    torch.testing.assert_close(fused.means, expect.means, atol=1e-5, rtol=1e-5)
    # --fuse concat keeps every Gaussian; visibility without cameras is refused before any work
    rc, _, err = _run(capsys, "register", a, b, "--cameras-a", ca, "--cameras-b", cb, "-o", out, "--quiet",
                      "--overwrite", "--fuse", "concat")
    assert rc == 0 and len(load_model(out / "fused.ply")) == 120
    before = _listing(out)
    n_calls = len(stub["seen"])
    for mode in ("visibility", "distill"):
        rc, _, err = _run(capsys, "register", a, b, "--cameras-a", ca, "-o", out, "--quiet", "--overwrite",
                          "--fuse", mode)
        assert rc == 2 and len(stub["seen"]) == n_calls and _listing(out) == before
        (line,) = _errors(err)
        assert "--cameras-b" in line and f"--fuse {mode}" in line
