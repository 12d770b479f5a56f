"""Registration test pairs cut from one model, with a known Sim(3): the benchmark's and the tests' oracle.

A pair is two overlapping parts of one model (cut by a plane), each optionally perturbed so that no
Gaussian of one is an exact copy of the other's (a stand-in for two independent trainings), the second
moved by a random Sim(3). The truth is the transform that maps the moved part back into the first's frame.

Overlap is per part: `overlap` of each part's Gaussians (before dropping) lies in the other part too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.sim3 import Sim3
from ..geometry.transform import transform_model
from ..geometry.transform import mirror_model as mirrored  # noqa: F401 (the negatives' mirror image)
from ..model import GaussianModel



@dataclass
class Perturbation:
    """How a part is made independent of the other (all relative to the model's extent)."""

    drop: float = 0.3  # fraction of Gaussians removed, independently per part
    jitter: float = 0.004  # position noise, sigma as a fraction of the extent
    log_scale_sigma: float = 0.1  # noise on each log-scale
    colour_sigma: float = 0.03  # noise on the SH DC coefficients (all channels)
    opacity_sigma: float = 0.2  # noise on the opacity logits


@dataclass
class Pair:
    a: GaussianModel
    b: GaussianModel  # part B, moved by truth.inverse()
    truth: Sim3  # maps b into a's frame
    overlap: float
    index_a: np.ndarray  # row k of `a` is the source model's Gaussian index_a[k] (after any drop)
    index_b: np.ndarray


def random_sim3(rng: np.random.Generator, extent: float, scale_range=(0.2, 5.0)) -> Sim3:
    """A random similarity: log-uniform scale in scale_range, a uniformly random rotation, and a
    translation of up to 2 extents."""
    from scipy.spatial.transform import Rotation

    lo, hi = np.log(scale_range[0]), np.log(scale_range[1])
    s = float(np.exp(rng.uniform(lo, hi)))
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(size=3) * extent
    return Sim3(torch.tensor(s), torch.as_tensor(R), torch.as_tensor(t))


def robust_extent(means: torch.Tensor) -> float:
    m = means.detach().double()
    lo, hi = torch.quantile(m, 0.02, dim=0), torch.quantile(m, 0.98, dim=0)
    return float((hi - lo).norm())


def cut_indices(model: GaussianModel, overlap: float, rng: np.random.Generator, direction=None):
    """Indices of two parts along a random direction, each sharing `overlap` of its Gaussians."""
    if not 0 <= overlap < 1:
        raise ValueError("overlap must be in [0, 1)")
    d = np.asarray(direction, dtype=np.float64) if direction is not None else rng.normal(size=3)
    d = d / np.linalg.norm(d)
    proj = model.means.detach().double().numpy() @ d
    a = 1.0 / (2.0 - overlap)  # part A: quantiles [0, a], part B: [1 - a, 1]; common 2a - 1 = overlap * a
    qa, qb = np.quantile(proj, a), np.quantile(proj, 1 - a)
    return np.flatnonzero(proj <= qa), np.flatnonzero(proj >= qb)


def perturb(model: GaussianModel, rng: np.random.Generator, extent: float, p: Perturbation) -> GaussianModel:
    """A copy of `model` with p.drop of its Gaussians removed and noise on the rest (see Perturbation)."""
    return perturb_indexed(model, rng, extent, p)[0]


def perturb_indexed(model: GaussianModel, rng: np.random.Generator, extent: float,
                    p: Perturbation) -> tuple[GaussianModel, np.ndarray]:
    """perturb(), and the rows of `model` that were kept (row k of the copy is model's keep[k])."""
    n = len(model)
    keep = np.sort(rng.permutation(n)[: max(1, int(round(n * (1 - p.drop))))])
    m = model.subset(torch.as_tensor(keep)).detach().clone()
    k = len(m)

    def noise(shape, sigma):
        return torch.as_tensor(rng.normal(size=shape) * sigma, dtype=m.means.dtype)

    sh = m.sh.clone()
    sh[:, 0] = sh[:, 0] + noise((k, 3), p.colour_sigma)
    return m.replace(
        means=m.means + noise((k, 3), p.jitter * extent),
        log_scales=m.log_scales + noise((k, 3), p.log_scale_sigma),
        opacity_logits=m.opacity_logits + noise((k,), p.opacity_sigma),
        sh=sh,
    ), keep


def make_pair(model: GaussianModel, overlap: float, seed: int, *, independent: bool = True,
              perturbation: Perturbation | None = None, scale_range=(0.2, 5.0)) -> Pair:
    """Two parts of `model` sharing `overlap`, made independent (when asked), B moved by a random Sim(3)."""
    rng = np.random.default_rng(seed)
    extent = robust_extent(model.means)
    ia, ib = cut_indices(model, overlap, rng)
    a, b = model.subset(torch.as_tensor(ia)), model.subset(torch.as_tensor(ib))
    if independent:
        p = perturbation or Perturbation()
        (a, ka), (b, kb) = perturb_indexed(a, rng, extent, p), perturb_indexed(b, rng, extent, p)
        ia, ib = ia[ka], ib[kb]
    truth = random_sim3(rng, extent, scale_range)  # maps moved B back into A's frame
    b_moved = transform_model(b, truth.inverse())
    return Pair(a.detach(), b_moved.detach(), truth, overlap, ia, ib)


def correspondence_floor(pair: Pair) -> Sim3 | None:
    """The transform an estimator that knew which Gaussians correspond would find: Umeyama on the
    Gaussians both parts kept from the same source Gaussian (their perturbed means). Not available
    to photoreg; it measures how much the perturbation itself leaves undetermined (None: fewer than
    3 shared). Its scale is biased low by the noise on B's means (errors in the variables)."""
    from ..geometry.sim3 import umeyama

    _, ra, rb = np.intersect1d(pair.index_a, pair.index_b, return_indices=True)
    if len(ra) < 3:
        return None
    return umeyama(pair.b.means[torch.as_tensor(rb)].double(), pair.a.means[torch.as_tensor(ra)].double())


def errors(estimate: Sim3 | None, truth: Sim3, points_b: torch.Tensor, extent_a: float) -> dict:
    """eval.metrics.transform_errors in percent (inf when there is no estimate)."""
    if estimate is None:
        return {"rot_deg": math.inf, "trans_pct": math.inf, "scale_pct": math.inf}
    from .metrics import transform_errors

    e = transform_errors(estimate, truth, points_b, extent_a)
    return {"rot_deg": e["rotation_deg"], "trans_pct": 100 * e["translation_frac"], "scale_pct": 100 * e["scale_rel"]}
