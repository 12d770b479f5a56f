"""photoreg's two SSIM conventions against SSIM written out here with scipy.ndimage (an independent
filter): "valid" = the mean over pixels whose 11x11 window lies inside the image, "inria" = INRIA
3DGS's utils/loss_utils.py ssim (conv2d with zero padding window // 2, mean over every pixel)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from photoreg.eval.metrics import ssim, ssim_inria

ndimage = pytest.importorskip("scipy.ndimage")


def _ssim_reference(x, y, zero_pad: bool):
    ax = np.arange(11) - 5
    g = np.exp(-ax**2 / (2 * 1.5**2))
    g /= g.sum()
    k = np.outer(g, g)
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for ch in range(3):
        a, b = x[..., ch], y[..., ch]
        f = lambda z: ndimage.correlate(z, k, mode="constant", cval=0.0)  # noqa: E731
        mx, my = f(a), f(b)
        sxx, syy, sxy = f(a * a) - mx**2, f(b * b) - my**2, f(a * b) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
        maps.append(s if zero_pad else s[5:-5, 5:-5])  # the valid crop: windows wholly inside
    return float(np.mean(maps))


@pytest.mark.parametrize("h,w", [(96, 128), (40, 33)])
def test_both_conventions_match_the_written_out_formula(h, w):
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (h, w, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    X, Y = torch.from_numpy(x), torch.from_numpy(y)
    assert ssim(X, Y) == pytest.approx(_ssim_reference(x, y, False), abs=1e-10)
    assert ssim_inria(X, Y) == pytest.approx(_ssim_reference(x, y, True), abs=1e-10)
    assert ssim(X, Y, convention="inria") == ssim_inria(X, Y)
    assert ssim(X, X) == pytest.approx(1.0) and ssim_inria(X, X) == pytest.approx(1.0)


def test_the_conventions_differ_at_small_sizes():
    """Zero padding pulls the border windows' means towards 0: on a smooth image rendered with a small
    error the two differ visibly at 128 px, which is why tables must say which one they use."""
    yy, xx = np.mgrid[0:96, 0:128] / 128.0
    x = np.stack([0.5 + 0.3 * np.sin(6 * xx), 0.4 + 0.2 * np.cos(5 * yy), 0.3 + 0.1 * xx], -1)
    y = np.clip(x + np.random.default_rng(1).normal(0, 0.05, x.shape), 0, 1)
    a, b = ssim(torch.from_numpy(x), torch.from_numpy(y)), ssim_inria(torch.from_numpy(x), torch.from_numpy(y))
    assert abs(a - b) > 0.005
    with pytest.raises(ValueError, match="convention"):
        ssim(torch.from_numpy(x), torch.from_numpy(y), convention="same")
