"""The 3D Gaussian Splatting model type."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


def num_sh_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_degree_from_coeffs(k: int) -> int:
    degree = int(round(k**0.5)) - 1
    if num_sh_coeffs(degree) != k or not 0 <= degree <= 3:
        raise ValueError(f"{k} SH coefficients per channel is not (d+1)^2 for d in 0..3")
    return degree


@dataclass
class GaussianModel:
    """A set of 3D Gaussians in one world frame.

    means:          (N, 3) centres
    quats:          (N, 4) unit rotation quaternions, w x y z
    log_scales:     (N, 3) log of the standard deviations along the rotated axes
    opacity_logits: (N,)   opacity before the sigmoid
    sh:             (N, K, 3) SH coefficients, K = (degree+1)^2; sh[:, 0] is the DC term (f_dc),
                    sh[:, k, c] for k >= 1 is f_rest[c * (K-1) + k-1] in the INRIA PLY
    extras:         per-Gaussian properties a trainer wrote that photoreg does not interpret,
                    kept as numpy arrays (original dtype) so they survive read/transform/write
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        n = self.means.shape[0]
        shapes = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "log_scales": (self.log_scales, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (t, shape) in shapes.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"sh has shape {tuple(self.sh.shape)}, expected ({n}, K, 3)")
        sh_degree_from_coeffs(self.sh.shape[1])
        for name, arr in self.extras.items():
            if arr.shape[0] != n:
                raise ValueError(f"extra property {name!r} has {arr.shape[0]} rows, expected {n}")

    # --- basic properties -------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_coeffs(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {
            "means": self.means,
            "quats": self.quats,
            "log_scales": self.log_scales,
            "opacity_logits": self.opacity_logits,
            "sh": self.sh,
        }

    # --- construction -----------------------------------------------------
    @classmethod
    def empty(cls, sh_degree: int = 0, dtype=torch.float32) -> "GaussianModel":
        k = num_sh_coeffs(sh_degree)
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return cls(z(0, 3), z(0, 4), z(0, 3), z(0), z(0, k, 3))

    def replace(self, **changes) -> "GaussianModel":
        fields = {**self.tensors(), "extras": self.extras, **changes}
        return GaussianModel(**fields)

    def subset(self, index) -> "GaussianModel":
        """Gaussians selected by a boolean mask or an integer index (torch or numpy)."""
        if isinstance(index, np.ndarray):
            index = torch.from_numpy(index)
        index = torch.as_tensor(index, device=self.device)
        np_index = index.cpu().numpy()
        return GaussianModel(
            **{k: v[index] for k, v in self.tensors().items()},
            extras={k: v[np_index] for k, v in self.extras.items()},
        )

    def most_visible(self, k: int) -> "GaussianModel":
        """The k Gaussians that cover most of a render (opacity x area of the two largest axes), in
        their original order; the model itself when it has at most k. The small faint ones left out
        barely change a render at the resolutions registration and fusion compare at."""
        if len(self) <= k:
            return self
        with torch.no_grad():
            ls = self.log_scales.detach().to(torch.float64)
            score = torch.nn.functional.logsigmoid(self.opacity_logits.detach().to(torch.float64)) \
                + ls.sum(1) - ls.min(1).values
            keep = torch.topk(score, k, sorted=False).indices.sort().values
        return self.subset(keep)

    def with_sh_degree(self, degree: int) -> "GaussianModel":
        """Truncate (or zero-pad) the SH coefficients to `degree`."""
        k = num_sh_coeffs(degree)
        if k <= self.sh.shape[1]:
            sh = self.sh[:, :k]
        else:
            pad = self.sh.new_zeros(len(self), k - self.sh.shape[1], 3)
            sh = torch.cat([self.sh, pad], dim=1)
        return self.replace(sh=sh)

    @staticmethod
    def concatenate(models: list["GaussianModel"]) -> "GaussianModel":
        """Stack models. SH degrees must agree (use with_sh_degree first); extras kept where all have them."""
        if not models:
            raise ValueError("nothing to concatenate")
        degrees = {m.sh_degree for m in models}
        if len(degrees) != 1:
            raise ValueError(f"SH degrees differ: {sorted(degrees)}")
        common = set(models[0].extras)
        for m in models[1:]:
            common &= set(m.extras)
        names = [n for n in models[0].extras if n in common]
        extras = {n: np.concatenate([m.extras[n] for m in models]) for n in names}
        keys = models[0].tensors().keys()
        return GaussianModel(
            **{k: torch.cat([m.tensors()[k] for m in models]) for k in keys}, extras=extras
        )

    def to(self, device=None, dtype=None) -> "GaussianModel":
        return self.replace(**{k: v.to(device=device, dtype=dtype) for k, v in self.tensors().items()})

    def detach(self) -> "GaussianModel":
        return self.replace(**{k: v.detach() for k, v in self.tensors().items()})

    def clone(self) -> "GaussianModel":
        return self.replace(
            **{k: v.clone() for k, v in self.tensors().items()},
            extras={k: v.copy() for k, v in self.extras.items()},
        )

    def finite_mask(self) -> torch.Tensor:
        """True for Gaussians whose every attribute is finite."""
        ok = torch.ones(len(self), dtype=torch.bool, device=self.device)
        for v in self.tensors().values():
            ok &= torch.isfinite(v.flatten(1)).all(dim=1) if v.ndim > 1 else torch.isfinite(v)
        return ok

    def __repr__(self) -> str:
        return f"GaussianModel(n={len(self)}, sh_degree={self.sh_degree}, extras={list(self.extras)})"
