"""LPIPS from user-supplied weights (photoreg/eval/lpips.py), against a numpy implementation of the formula."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from photoreg.errors import InputError
from photoreg.eval.lpips import CONVS, LPIPS


def _random_weights(seed=0):
    g = torch.Generator().manual_seed(seed)
    net = {}
    for k, (key, (cin, cout, ks, _, _)) in enumerate(zip(["features.0", "features.3", "features.6", "features.8",
                                                            "features.10"], CONVS)):
        net[f"{key}.weight"] = torch.randn(cout, cin, ks, ks, generator=g) / (cin * ks * ks) ** 0.5
        net[f"{key}.bias"] = 0.1 * torch.randn(cout, generator=g)
    lin = {f"lin{k}.model.1.weight": torch.rand(1, c[1], 1, 1, generator=g) for k, c in enumerate(CONVS)}
    return net, lin


def _numpy_lpips(net, lin, img, ref):
    """The formula written out: scaling, conv (sliding windows), ReLU, max-pool, unit-normalise, weight, mean, sum."""
    def conv(x, w, b, stride, pad):
        x = np.pad(x, ((0, 0), (pad, pad), (pad, pad)))
        win = np.lib.stride_tricks.sliding_window_view(x, w.shape[2:], axis=(1, 2))[:, ::stride, ::stride]
        return np.einsum("chwij,ocij->ohw", win, w) + b[:, None, None]

    def pool(x):
        win = np.lib.stride_tricks.sliding_window_view(x, (3, 3), axis=(1, 2))[:, ::2, ::2]
        return win.max(axis=(3, 4))

    def feats(im):
        x = (im.transpose(2, 0, 1) * 2 - 1 - np.array([-0.030, -0.088, -0.188])[:, None, None]) \
            / np.array([0.458, 0.448, 0.450])[:, None, None]
        out = []
        for k, (key, (_, _, _, s, p)) in enumerate(zip(["features.0", "features.3", "features.6", "features.8",
                                                         "features.10"], CONVS)):
            if k in (1, 2):
                x = pool(x)
            x = np.maximum(conv(x, net[f"{key}.weight"].double().numpy(), net[f"{key}.bias"].double().numpy(), s, p), 0)
            out.append(x / (np.sqrt((x ** 2).sum(0, keepdims=True)) + 1e-10))
        return out

    total = 0.0
    for k, (a, b) in enumerate(zip(feats(img), feats(ref))):
        w = lin[f"lin{k}.model.1.weight"].double().numpy().reshape(-1)
        total += ((a - b) ** 2 * w[:, None, None]).sum(0).mean()
    return total


def test_lpips_matches_the_formula_written_in_numpy(tmp_path):
    net, lin = _random_weights()
    torch.save(net, tmp_path / "alexnet.pth")
    torch.save(lin, tmp_path / "alex.pth")
    metric = LPIPS.from_files(tmp_path / "alexnet.pth", tmp_path / "alex.pth")
    rng = np.random.default_rng(0)
    img = rng.random((48, 64, 3))
    ref = np.clip(img + 0.1 * rng.standard_normal(img.shape), 0, 1)
    d = metric(torch.from_numpy(img).float(), torch.from_numpy(ref).float())
    assert d == pytest.approx(_numpy_lpips(net, lin, img, ref), rel=1e-4)
    assert metric(torch.from_numpy(img).float(), torch.from_numpy(img).float()) == pytest.approx(0.0, abs=1e-9)
    assert d == pytest.approx(metric(torch.from_numpy(ref).float(), torch.from_numpy(img).float()), rel=1e-6)
    worse = np.clip(img + 0.3 * rng.standard_normal(img.shape), 0, 1)
    assert metric(torch.from_numpy(img).float(), torch.from_numpy(worse).float()) > d


def test_lpips_refuses_files_that_are_not_its_weights(tmp_path):
    net, lin = _random_weights()
    torch.save(net, tmp_path / "alexnet.pth")
    torch.save(lin, tmp_path / "alex.pth")
    with pytest.raises(InputError, match="not found"):
        LPIPS.from_files(tmp_path / "nope.pth", tmp_path / "alex.pth")
    with pytest.raises(InputError, match="lin0.model.1.weight"):
        LPIPS.from_files(tmp_path / "alexnet.pth", tmp_path / "alexnet.pth")  # the backbone given twice
    (tmp_path / "junk.pth").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="not a torch state dict"):
        LPIPS.from_files(tmp_path / "junk.pth", tmp_path / "alex.pth")
    net["features.3.weight"] = net["features.3.weight"][:, :10]
    torch.save(net, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="shapes"):
        LPIPS.from_files(tmp_path / "bad.pth", tmp_path / "alex.pth")
