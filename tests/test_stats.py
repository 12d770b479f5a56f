import math

import numpy as np
import pytest
import torch

from photoreg.model import GaussianModel
from photoreg.stats import format_stats, model_stats


def _model():
    means = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [float("nan"), 9.0, 9.0],
                          [-1.0, 5.0, 0.5]])
    quats = torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 0], [0, 1.0, 0, 0], [0.5, 0.5, 0.5, 0.5]])
    log_scales = torch.log(torch.tensor([[1.0, 2.0, 4.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0],
                                         [8.0, 0.25, 1.0]]))
    opacity = torch.tensor([0.0, 400.0, float("inf"), -math.log(3.0)])  # 0.5, 1, 1, 0.25
    sh = torch.zeros(4, 4, 3)
    sh[3, 2, 1] = float("-inf")
    extras = {"nx": np.zeros(4, np.float32), "tag": np.arange(4)}
    return GaussianModel(means, quats, log_scales, opacity, sh, extras=extras)


def test_model_stats_values():
    s = model_stats(_model())
    assert s["count"] == 4 and s["sh_degree"] == 1
    assert s["bbox_min"] == [-1.0, -2.0, 0.0]  # the NaN centre is left out
    assert s["bbox_max"] == [1.0, 5.0, 3.0]
    op = s["opacity"]
    assert op["min"] == pytest.approx(0.25) and op["max"] == pytest.approx(1.0)
    assert op["median"] == pytest.approx(0.75) and op["mean"] == pytest.approx(2.75 / 4)
    assert s["opacity_saturated"] == 2  # logit 400 and +inf give exactly 1 in float32
    sc = s["scale"]
    assert sc["min"] == pytest.approx(0.25) and sc["max"] == pytest.approx(8.0)
    assert sc["median"] == pytest.approx(1.0)
    assert s["non_finite"] == {"means": 1, "quats": 0, "log_scales": 0, "opacity_logits": 1,
                               "sh": 1}
    assert s["non_finite_total"] == 3 and s["non_finite_gaussians"] == 2
    assert s["degenerate_quats"] == 1
    assert s["num_extras"] == 2 and s["extras"] == ["nx", "tag"]


def test_format_stats_aligned():
    text = format_stats(model_stats(_model()))
    lines = text.splitlines()
    assert lines[0].startswith("Gaussians") and lines[0].rstrip().endswith("4")
    # every value starts in the same column
    col = {len(ln) - len(ln[ln.index("  "):].lstrip()) for ln in lines}
    assert len(col) == 1, text
    assert "Non-finite values" in text and "means 1" in text and "sh 1" in text
    assert "Extra properties" in text and "nx, tag" in text
    assert "SH degree" in text


def test_stats_of_big_and_empty_models():
    empty = model_stats(GaussianModel.empty(3))
    assert empty["count"] == 0 and empty["bbox_min"] is None and empty["opacity"] is None
    assert empty["non_finite_total"] == 0
    assert "none" in format_stats(empty)
    n = 10_000
    g = torch.Generator().manual_seed(0)
    m = GaussianModel(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                      torch.randn(n, 3, generator=g), torch.randn(n, generator=g),
                      torch.randn(n, 16, 3, generator=g).requires_grad_(True))
    s = model_stats(m)
    assert s["count"] == n and s["sh_degree"] == 3 and s["non_finite_total"] == 0
    assert 0.4 < s["opacity"]["median"] < 0.6
    assert "10,000" in format_stats(s)
