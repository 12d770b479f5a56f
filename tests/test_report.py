"""report.html: built for a demo pair at the true transform, loaded in headless Chromium: no script
errors, every image decodes, and the screenshot is not blank."""

import shutil
import subprocess

import numpy as np
import pytest

from photoreg.registration.pipeline import RegistrationConfig, RegistrationResult
from photoreg.report import write_report

CHROMIUM = shutil.which("chromium-headless-shell") or shutil.which("chromium")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from photoreg.demo.run import make_demo_pair

    d = make_demo_pair(0.5, 0, 4000)
    cams_a, cams_b = d["cams_a"], d["cams_b"]
    # correspondences as registration stores them: B's points projected into B's and (by the truth) A's view
    pts = d["model_b"].means.double()[::50][:40]
    assert len(pts) == 26  # the page's caption below counts them
    uv_b = cams_b[0].project(pts)[0].numpy()
    uv_a = cams_a[0].project(d["truth"].apply(pts))[0].numpy()
    matches = [{"a": 0, "b": 0, "width": cams_a[0].width, "uv_a": uv_a.tolist(), "uv_b": uv_b.tolist(),
                "inlier": [k % 4 != 0 for k in range(len(pts))]}]
    hyps = [{"source": "keypoints", "score": 50.0, "transform": d["truth"].to_dict(),
             "verified": {"score": 0.31, "covisible": 0.6}},
            {"source": "axes", "score": 0.2, "transform": d["truth"].to_dict(), "verified": {"score": 0.02, "covisible": 0.3}}]
    result = RegistrationResult(
        d["truth"], True, 0.9, "ok",
        stages={"coarse": {"n_inliers": 50, "rmse": 0.01, "matches": matches}, "hypotheses": hyps,
                "refine": {"history": [[64, 0, 0.05], [64, 1, 0.04], [128, 0, 0.045], [128, 1, 0.03]],
                           "loss_initial": 0.05, "loss_final": 0.03, "iterations": 2}},
        timings={"views": 1.0, "retrieval": 0.5, "coarse": 0.2, "refine": 3.0, "total": 4.7},
        overlap_fraction=0.6, photometric_residual=0.03,
        pairs=[{"a": 0, "b": 0, "score": 100.0, "camera_a": cams_a[0].name, "camera_b": cams_b[0].name}],
        evidence={"n_inliers": 50})
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report(path, d["model_a"], d["model_b"], result, cams_a, cams_b, RegistrationConfig(progress=False))
    return path


def test_report_is_self_contained(report):
    text = report.read_text()
    assert "<svg" in text and text.count("data:image/png;base64,") >= 8
    assert "src=\"http" not in text and "href=\"http" not in text  # nothing fetched from outside
    assert "loss 0.05000 -> 0.03000 in 2 iterations" in text and "<polyline" in text
    # the stored correspondences and every hypothesis are what the page shows
    assert "26 correspondences, 19 RANSAC inliers" in text  # k % 4 != 0 for k < 26
    assert "<td>keypoints</td>" in text and "<td>axes</td>" in text and "<td>0.3100</td>" in text


@pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium (bash .ci/run installs Debian's "
                                              "chromium-headless-shell)")
def test_report_screenshot_in_headless_chromium(report, tmp_path):
    from PIL import Image

    args = [CHROMIUM, "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--allow-file-access-from-files"]
    dom = subprocess.run(args + ["--dump-dom", report.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr
    n = report.read_text().count("<img ")
    assert f'data-images-loaded="{n}/{n}"' in dom.stdout  # the page's load handler: every image decoded
    assert 'data-errors="0"' in dom.stdout and "Uncaught" not in dom.stderr
    shot = tmp_path / "shot.png"
    run = subprocess.run(args + ["--window-size=1200,1600", f"--screenshot={shot}", report.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.exists(), run.stderr
    img = np.asarray(Image.open(shot).convert("RGB")).astype(float)
    assert img.shape[:2] == (1600, 1200)
    assert img.std() > 20  # renders and text, not a blank page
