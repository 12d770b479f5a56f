"""`photoreg view`: a self-contained HTML page (no network), each model moved by registration.json into
the first model's frame, layers and cameras toggled; drawn in headless Chromium (software WebGL), whose
screenshot shows the splats of the visible layers and not the hidden ones.

Oracles: the known Sim(3) that moved model B (the page's embedded positions of B must be B's original
coordinates), and the screenshot's pixels (A is pure red, B pure blue)."""

from __future__ import annotations

import base64
import json
import math
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from photoreg.cli import main
from photoreg.geometry.sim3 import Sim3
from photoreg.io import save_model, write_cameras_json
from photoreg.model import GaussianModel

CHROMIUM = shutil.which("chromium-headless-shell") or shutil.which("chromium")
C0 = 0.28209479177387814


def _blob(n, centre, rgb, seed):
    g = torch.Generator().manual_seed(seed)
    sh = torch.zeros(n, 1, 3)
    sh[:, 0] = (torch.tensor(rgb) - 0.5) / C0
    return GaussianModel(torch.randn(n, 3, generator=g) * 0.3 + torch.tensor(centre),
                         torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), -3.5),
                         torch.full((n,), 3.0), sh)


@pytest.fixture()
def page(tmp_path):
    from photoreg.camera import Camera

    a = _blob(2000, [-0.6, 0, 0], [1.0, 0.0, 0.0], 0)
    b = _blob(2000, [0.6, 0, 0], [0.0, 0.0, 1.0], 1)
    T = Sim3.from_params(math.log(2.0), [0.3, 0.5, -0.2], [1.0, 2.0, 3.0])  # B as it was written: moved by T
    save_model(a, tmp_path / "a.ply")
    save_model(T.apply_to_model(b), tmp_path / "b.ply")
    (tmp_path / "reg").mkdir()
    (tmp_path / "reg" / "registration.json").write_text(json.dumps(
        {"models": [{"file": "a.ply", **Sim3.identity().to_dict()}, {"file": "b.ply", **T.inverse().to_dict()}]}))
    cams = [Camera.look_at((3 * math.cos(t), -1.0, 3 * math.sin(t)), (0.0, 0.0, 0.0), fov_deg=50, width=64,
                           height=48) for t in (0.4, 1.2, 2.0)]
    write_cameras_json(cams, tmp_path / "ca.json")
    out = tmp_path / "view.html"
    assert main(["view", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--registration",
                 str(tmp_path / "reg" / "registration.json"), "--cameras", str(tmp_path / "ca.json"),
                 "-o", str(out), "--quiet"]) == 0
    return out, a, b


def test_page_is_self_contained_and_places_b_by_the_registration(page):
    out, a, b = page
    text = out.read_text()
    assert not re.search(r"(src|href)=[\"']?(https?:)?//", text)  # nothing fetched from the network
    data = json.loads(re.search(r'<script type="application/json" id="data">(.*?)</script>', text, re.S)
                      .group(1).replace("<\\/", "</"))
    assert [l["name"] for l in data["layers"]] == ["a.ply", "b.ply"] and data["cameras"][0]["n"] == 3
    pos_b = np.frombuffer(base64.b64decode(data["layers"][1]["pos"]), "<f4").reshape(-1, 3)
    assert np.abs(pos_b - b.means.numpy()).max() < 1e-4  # T^-1 (T (b)) = b, in A's frame
    pos_a = np.frombuffer(base64.b64decode(data["layers"][0]["pos"]), "<f4").reshape(-1, 3)
    assert np.array_equal(pos_a, a.means.numpy())


def test_refusals(page, tmp_path, capsys):
    out, _, _ = page
    assert main(["view", str(tmp_path / "a.ply"), "-o", str(out)]) == 2  # exists
    assert "exists" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "a.ply"), "--registration", str(tmp_path / "reg" / "registration.json"),
                 "-o", str(tmp_path / "x.html")]) == 2
    assert "has 2 models but 1" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "nope.ply"), "-o", str(tmp_path / "y.html")]) == 2


def _shoot(url, shot):
    args = [CHROMIUM, "--no-sandbox", "--hide-scrollbars", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--allow-file-access-from-files", "--window-size=800,600", "--virtual-time-budget=5000"]
    dom = subprocess.run(args + ["--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr
    body = re.search(r"<body[^>]*>", dom.stdout).group(0)
    run = subprocess.run(args + [f"--screenshot={shot}", url], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.exists(), run.stderr
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    keep = np.ones(img.shape[:2], bool)
    keep[:170, :350] = False  # the controls panel
    red = ((img[..., 0] > 150) & (img[..., 2] < 90))[keep].mean()
    blue = ((img[..., 2] > 150) & (img[..., 0] < 90))[keep].mean()
    return body, red, blue


@pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium (bash .ci/run installs Debian's "
                                              "chromium-headless-shell)")
def test_viewer_draws_the_splats_in_headless_chromium(page, tmp_path):
    out, _, _ = page
    body, red, blue = _shoot(out.as_uri(), tmp_path / "all.png")
    assert 'data-webgl="webgl' in body and 'data-drawn="4000"' in body
    assert red > 0.01 and blue > 0.01  # both models' splats, not an empty canvas
    body, red, blue = _shoot(out.as_uri() + "#layers=0", tmp_path / "a.png")
    assert 'data-drawn="2000"' in body and red > 0.01 and blue < 0.0005
    body, red, blue = _shoot(out.as_uri() + "#layers=1&cameras=", tmp_path / "b.png")
    assert 'data-drawn="2000"' in body and blue > 0.01 and red < 0.0005  # B only, and no (red) camera lines
