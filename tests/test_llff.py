"""`photoreg register` from LLFF poses_bounds.npy cameras (the train side is in test_train.py).

Oracle: the demo pair's known Sim(3); the LLFF rows are written here from the format's published
layout (columns [down, right, backwards] of the camera-to-world rotation, the centre, (H, W, focal))."""

from __future__ import annotations

import json

import numpy as np

from photoreg.cli import main
from photoreg.demo.run import make_demo_pair
from photoreg.eval.metrics import transform_errors
from photoreg.geometry.sim3 import Sim3
from photoreg.io import save_model


def _write_llff(cams, folder):
    folder.mkdir(parents=True)
    rows = []
    for c in cams:
        assert abs(c.cx - c.width / 2) < 1e-9 and abs(c.cy - c.height / 2) < 1e-9 and abs(c.fx - c.fy) < 1e-9
        R = c.R_c2w.double().numpy()
        M = np.stack([R[:, 1], R[:, 0], -R[:, 2], c.center.double().numpy(), [c.height, c.width, c.fx]], axis=1)
        rows.append(np.concatenate([M.reshape(-1), [0.1, 100.0]]))
    np.save(folder / "poses_bounds.npy", np.stack(rows))
    return folder / "poses_bounds.npy"


def test_cli_register_with_llff_cameras(tmp_path, capsys):
    d = make_demo_pair(overlap=0.6, seed=1)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    save_model(d["model_a"], a)
    save_model(d["model_b"], b)
    pa = _write_llff(d["cams_a"], tmp_path / "llff_a")
    pb = _write_llff(d["cams_b"], tmp_path / "llff_b")
    out = tmp_path / "out"
    code = main(["register", str(a), str(b), "--cameras-a", str(pa), "--cameras-b", str(pb), "-o", str(out),
                 "--quiet", "--no-refine"])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "registration.json").read_text())
    T = Sim3.from_matrix(doc["models"][1]["matrix"])
    err = transform_errors(T, d["truth"], d["model_b"].means, float(d["meta"]["extent"]))
    assert err["rotation_deg"] < 1.0 and err["scale_rel"] < 0.02 and err["translation_frac"] < 0.01
    assert doc["fusion"]["mode"] == "select"  # both models' cameras were used (a pair under 100k Gaussians)
