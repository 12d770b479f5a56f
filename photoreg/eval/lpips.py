"""LPIPS (Zhang et al. 2018, version 0.1, AlexNet backbone) from weight files the user supplies.

No download and no torchvision (it does not run on every machine photoreg supports): the five
AlexNet convolutions are applied with torch.nn.functional, with the weights of torchvision's
``alexnet`` state dict (``features.{0,3,6,8,10}.{weight,bias}``, e.g. ``alexnet-owt-7be5be79.pth``)
and the LPIPS linear layers of the ``lpips`` package (``lin{0..4}.model.1.weight``, its ``alex.pth``).

    d = LPIPS.from_files("alexnet-owt-7be5be79.pth", "alex.pth")(img, ref)   # (H, W, 3) in [0, 1]

Distance: the images mapped to [-1, 1] and normalised per channel (LPIPS's scaling layer); at each
ReLU after a convolution, features unit-normalised over channels, squared differences weighted per
channel by the linear layer, averaged over the image, summed over the five layers.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from ..errors import InputError

__all__ = ["LPIPS"]

# (in, out, kernel, stride, padding) of AlexNet's convolutions; max-pooling (3, stride 2) after the first two
CONVS = [(3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1)]
TORCHVISION_KEYS = ["features.0", "features.3", "features.6", "features.8", "features.10"]
SHIFT = torch.tensor([-0.030, -0.088, -0.188])
SCALE = torch.tensor([0.458, 0.448, 0.450])
EPS = 1e-10


class LPIPS:
    def __init__(self, convs: list, lins: list):
        """convs: five (weight, bias) pairs of AlexNet's convolutions; lins: five (C,) channel weights."""
        if len(convs) != 5 or len(lins) != 5:
            raise ValueError("LPIPS needs five convolutions and five linear layers")
        for (w, b), lin, (cin, cout, k, _, _) in zip(convs, lins, CONVS):
            if tuple(w.shape) != (cout, cin, k, k) or tuple(b.shape) != (cout,) or tuple(lin.shape) != (cout,):
                raise ValueError(f"unexpected LPIPS/AlexNet weight shapes {tuple(w.shape)}, {tuple(b.shape)}, "
                                 f"{tuple(lin.shape)} for a {cin}->{cout} convolution")
        self.convs = [(w.float(), b.float()) for w, b in convs]
        self.lins = [lin.float() for lin in lins]

    @classmethod
    def from_files(cls, net_path, lin_path) -> "LPIPS":
        net, lin = _load(net_path), _load(lin_path)
        convs, lins = [], []
        for k, key in enumerate(TORCHVISION_KEYS):
            convs.append((_get(net, f"{key}.weight", net_path), _get(net, f"{key}.bias", net_path)))
            lins.append(_get(lin, f"lin{k}.model.1.weight", lin_path).reshape(-1))
        try:
            return cls(convs, lins)
        except ValueError as e:
            raise InputError(net_path, str(e)) from None

    def features(self, img: torch.Tensor) -> list:
        """(H, W, 3) in [0, 1] -> the five unit-normalised (C, h, w) feature maps."""
        x = ((img.float().permute(2, 0, 1)[None] * 2 - 1) - SHIFT[None, :, None, None]) / SCALE[None, :, None, None]
        out = []
        for k, ((w, b), (_, _, _, stride, pad)) in enumerate(zip(self.convs, CONVS)):
            if k in (1, 2):
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(F.conv2d(x, w, b, stride=stride, padding=pad))
            out.append(x[0] / (x[0].norm(dim=0, keepdim=True) + EPS))
        return out

    @torch.no_grad()
    def __call__(self, img: torch.Tensor, ref: torch.Tensor) -> float:
        if min(img.shape[0], img.shape[1]) < 32:
            raise ValueError(f"LPIPS needs images of at least 32 x 32 pixels, got {img.shape[1]} x {img.shape[0]}")
        return float(sum(((a - b) ** 2 * lin[:, None, None]).sum(0).mean()
                         for a, b, lin in zip(self.features(img), self.features(ref), self.lins)))


def _load(path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise InputError(path, "weights file not found")
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # a pickle that is not a state dict, a truncated file, ...
        raise InputError(path, f"not a torch state dict ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(sd, dict):
        raise InputError(path, "not a torch state dict")
    return sd


def _get(sd: dict, key: str, path) -> torch.Tensor:
    if key not in sd or not torch.is_tensor(sd[key]):
        raise InputError(path, f"no {key!r} in this weights file (expected torchvision's alexnet and the lpips "
                               "package's alex.pth, version 0.1)")
    return sd[key]
