"""benchmarks/paper_table.py --smoke: the CI-sized run of the paper-table benchmark (demo scene)."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("paper_table", ROOT / "benchmarks" / "paper_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_splits_hold_out_a_fifth_and_overlap_as_designed():
    import torch

    from photoreg.camera import Camera

    pt = _load()
    cams = [Camera.look_at((3 * torch.cos(torch.tensor(a)).item(), 3 * torch.sin(torch.tensor(a)).item(), 1.0),
                           (0, 0, 0)) for a in torch.linspace(0.2, 3.0, 50).tolist()]  # an arc, as the fox
    sp = pt.make_splits(cams)
    assert len(sp["test"]) == 10 and not set(sp["test"]) & set(sp["all"])
    assert set(sp["A"]) | set(sp["B_moderate"]) == set(sp["all"])
    both_mod = set(sp["A"]) & set(sp["B_moderate"])
    both_low = set(sp["A"]) & set(sp["B_low"])
    assert 0.2 < len(both_mod) / len(sp["all"]) < 0.4 and 0.03 < len(both_low) / len(sp["all"]) < 0.2
    # A holds the first cameras along the arc, B the last
    assert 0 in sp["A"] + sp["test"] and 49 in sp["B_low"] + sp["test"]


def test_smoke_run(tmp_path, monkeypatch):
    """The CI-sized table, with LPIPS from randomly initialised weights (the real ones are not on this machine)."""
    from test_lpips import _random_weights

    import torch

    monkeypatch.setenv("PHOTOREG_CACHE", str(tmp_path / "cache"))
    net, lin = _random_weights()
    torch.save(net, tmp_path / "alexnet.pth")
    torch.save(lin, tmp_path / "alex.pth")
    pt = _load()
    out = tmp_path / "table"
    assert pt.main(["--smoke", "--out", str(out), "--lpips-net", str(tmp_path / "alexnet.pth"),
                    "--lpips-lin", str(tmp_path / "alex.pth")]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    rows = {r["method"]: r for r in data["rows"]}
    assert set(rows) == {"photoreg_no_refine", "icp_from_coarse", "icp_identity"}
    p = rows["photoreg_no_refine"]
    assert p["status"] == "ok" and p["success"] and p["rotation_deg"] < 2.0 and p["psnr"] > 15 and p["psnr_concat"] > 15
    assert p["psnr_ft"] > p["psnr"]  # the fine-tune on A's and B's images (20 steps here) helps a good transform
    assert "psnr_ft" in data["scenes"]["demo"]["overlap_0.3"]["upper_bound_true_transform_fusion"]
    ran = {name: r for name, r in rows.items() if r["status"] == "ok"}  # open3d-cpu (ICP) is optional
    assert all(isinstance(r["lpips"], float) and r["lpips"] > 0 for r in ran.values())
    assert all(r["lpips"] == "n/a" for name, r in rows.items() if name not in ran)
    if "icp_identity" in ran:
        assert ran["photoreg_no_refine"]["lpips"] < ran["icp_identity"]["lpips"]  # the registered fusion looks closer
    for name in ("icp_from_coarse", "icp_identity"):  # run, or say why not (open3d-cpu is optional)
        assert rows[name]["status"] == "ok" or rows[name]["status"].startswith("not available here")
    md = out.with_suffix(".md").read_text()
    assert "| demo | 0.3 | photoreg_no_refine |" in md and "| SSIM | SSIM INRIA |" in md
    assert 0 < p["ssim_inria"] <= 1 and 0 < p["ssim"] <= 1 and p["ssim_inria"] != p["ssim"]
