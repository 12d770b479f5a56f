"""`photoreg align` and photoreg.geometry.sim3.fit_sim3_points: a known Sim(3) recovered from noisy
model-to-target point pairs, residuals consistent with the noise, outliers found by RANSAC, degenerate
input refused (exit 2).

Oracles: the Sim(3) that made the targets (scipy's Rotation for R), the least-squares residual
expectation E[sum |r|^2] = sigma^2 (3N - 7) for isotropic Gaussian noise of std sigma per coordinate
(3N observations, 7 parameters), and the written model / matrix read back by plyfile-free photoreg readers
and `photoreg transform --matrix`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from photoreg.cli import main
from photoreg.geometry.sim3 import fit_sim3_points
from photoreg.io import load_model, save_model
from photoreg.model import GaussianModel

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation

S_TRUE, ROTVEC, T_TRUE = 2.5, (0.4, -1.1, 0.7), np.array([10.0, -3.0, 4.0])
R_TRUE = Rotation.from_rotvec(ROTVEC).as_matrix()


def _target(src):
    return S_TRUE * src @ R_TRUE.T + T_TRUE


def _pairs(n=20, sigma=0.01, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-5, 5, (n, 3))
    dst = _target(src) + rng.normal(0, sigma, (n, 3))
    return src, dst


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_known_sim3_with_residuals_consistent_with_the_noise(seed):
    n, sigma = 20, 0.01
    src, dst = _pairs(n, sigma, seed)
    fit = fit_sim3_points(src, dst, ransac=False)
    T = fit.transform
    # residual rms: sqrt(E[sum r^2] / N) = sigma sqrt((3N - 7) / N); sum r^2 / sigma^2 is chi-square with
    # 53 degrees of freedom, whose 0.1 % / 99.9 % quantiles are 0.50 x / 1.65 x its mean
    expect = sigma * math.sqrt((3 * n - 7) / n)
    assert math.sqrt(0.50) * expect < fit.rms < math.sqrt(1.65) * expect
    assert len(fit.residuals) == n and fit.inliers.all()
    # the transform: its error at the points is that of 7 parameters fitted to 3N noisy values,
    # ~ sigma sqrt(7 / 3N) per coordinate; 4 sigma bounds every point here
    moved = T.apply(torch.from_numpy(src)).numpy()
    assert np.abs(moved - _target(src)).max() < 4 * sigma
    assert abs(float(T.scale) - S_TRUE) < 1e-3
    assert np.degrees(Rotation.from_matrix(T.R.numpy() @ R_TRUE.T).magnitude()) < 0.05
    # noise-free pairs: exact
    exact = fit_sim3_points(src, _target(src), ransac=False)
    assert exact.residuals.max() < 1e-9 and abs(float(exact.transform.scale) - S_TRUE) < 1e-12


def test_ransac_flags_gross_outliers():
    src, dst = _pairs(12, 0.01, seed=3)
    dst[[2, 7]] += [[3.0, 0, 0], [0, -5.0, 1.0]]  # two pairs matched to the wrong targets
    fit = fit_sim3_points(src, dst)  # >= 5 pairs: RANSAC by default
    assert fit.method == "ransac"
    assert list(np.flatnonzero(~fit.inliers)) == [2, 7]
    assert fit.residuals[[2, 7]].min() > 2.5 and np.delete(fit.residuals, [2, 7]).max() < 0.05
    moved = fit.transform.apply(torch.from_numpy(src)).numpy()
    assert np.abs(moved - _target(src)).max() < 0.04
    # without RANSAC the outliers pull the fit
    assert fit_sim3_points(src, dst, ransac=False).rms > 1.0


def test_weights_and_distance_mode():
    src, dst = _pairs(6, 0.0)
    dst[5] += [1.0, 1.0, 1.0]
    w = np.array([1, 1, 1, 1, 1, 0.0])  # the bad pair weighted out
    fit = fit_sim3_points(src, dst, w, ransac=False)
    assert np.delete(fit.residuals, 5).max() < 1e-9 and fit.residuals[5] > 1.0
    two = np.array([[0.0, 0, 0], [3.0, 4.0, 0]])
    d = fit_sim3_points(two, distance=10.0)
    assert d.method == "distance" and float(d.transform.scale) == pytest.approx(2.0)
    assert torch.equal(d.transform.R, torch.eye(3, dtype=torch.float64)) and float(d.transform.t.abs().max()) == 0


@pytest.mark.parametrize("src,dst,kw,match", [
    ([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], [[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], {}, "collinear"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], {}, "target points are collinear"),
    ([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]], {}, "at least three"),
    ([[0, 0, 0], [0, 0, 0]], None, {"distance": 1.0}, "coincide"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], None, {"distance": 1.0}, "exactly two"),
])
def test_degenerate_input_is_refused(src, dst, kw, match):
    with pytest.raises(ValueError, match=match):
        fit_sim3_points(np.array(src, float), None if dst is None else np.array(dst, float), **kw)


def _model(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return GaussianModel(torch.randn(n, 3, generator=g), q / q.norm(dim=1, keepdim=True),
                         torch.full((n, 3), -3.0), torch.zeros(n), 0.3 * torch.randn(n, 4, 3, generator=g))


def test_cli_align_writes_model_matrix_and_residuals(tmp_path, capsys):
    m = _model()
    save_model(m, tmp_path / "m.ply")
    src, dst = _pairs(8, 0.002, seed=5)
    csv = tmp_path / "gcp.csv"
    csv.write_text("# surveyed points\nx,y,z,X,Y,Z,weight\n"
                   + "".join(",".join(f"{v:.9f}" for v in (*s, *d, 1.0)) + "\n" for s, d in zip(src, dst)))
    out = tmp_path / "placed.ply"
    assert main(["align", str(tmp_path / "m.ply"), "--points", str(csv), "-o", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["method"] == "ransac" and len(doc["pairs"]) == 8
    assert all(p["inlier"] and p["residual"] < 0.02 for p in doc["pairs"])
    placed = load_model(out)
    assert np.abs(placed.means.double().numpy() - _target(m.means.double().numpy())).max() < 0.02
    mfile = tmp_path / "placed.align.json"
    assert json.loads(mfile.read_text())["matrix"] == doc["matrix"]
    # the matrix file is what `photoreg transform --matrix` reads: the same model comes out
    assert main(["transform", str(tmp_path / "m.ply"), str(tmp_path / "again.ply"), "--matrix", str(mfile)]) == 0
    assert torch.allclose(load_model(tmp_path / "again.ply").means, placed.means, atol=1e-5)
    # text output lists one residual per pair; a second run refuses to overwrite
    assert main(["align", str(tmp_path / "m.ply"), "--points", str(csv), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    # two points and a distance: metric scale
    (tmp_path / "two.csv").write_text("0,0,0\n3,4,0\n")
    assert main(["align", str(tmp_path / "m.ply"), "--points", str(tmp_path / "two.csv"), "--distance", "10",
                 "-o", str(tmp_path / "metric.ply")]) == 0
    assert "pair 1: residual" in capsys.readouterr().out
    assert torch.allclose(load_model(tmp_path / "metric.ply").means, 2 * m.means, atol=1e-5)


@pytest.mark.parametrize("text,extra,needle", [
    ("0,0,0,0,0,0\n1,1,1,1,1,1\n2,2,2,2,2,2\n", [], "collinear"),
    ("0,0,0,0,0,0\n1,0,0,1,0,0\n", [], "at least three"),
    ("0,0,0,1,2\n", [], "5 values"),
    ("0,0,0,0,0,0\n1,0,0,a,0,0\n", [], "line 2: not a number"),
    ("0,0,0,0,0,nan\n1,0,0,1,0,0\n0,1,0,0,1,0\n", [], "non-finite"),
    ("0,0,0\n1,0,0\n2,0,0\n", ["--distance", "5"], "exactly two"),
    ("", [], "no point rows"),
])
def test_cli_align_refuses_bad_input_with_exit_2(tmp_path, capsys, text, extra, needle):
    save_model(_model(50), tmp_path / "m.ply")
    (tmp_path / "p.csv").write_text(text)
    code = main(["align", str(tmp_path / "m.ply"), "--points", str(tmp_path / "p.csv"), "-o",
                 str(tmp_path / "o.ply"), *extra])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "p.csv" in err and err.count("\n") == 1, err
    assert not (tmp_path / "o.ply").exists() and not (tmp_path / "o.align.json").exists()
