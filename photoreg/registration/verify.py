"""One verifier for competing Sim(3) hypotheses: do A and T(B) show the same surfaces?

Every hypothesis, whichever generator made it (render keypoints, 3D features, principal axes, given
point pairs), is scored the same way: A and T(B) are rendered at shared viewpoints (A's cameras and
B's cameras moved by T, small images), and on the pixels either model renders we count those where
both render the same surface: depth within a few percent and the same colour. A wrong transform puts
B's surfaces in front of or behind A's, or paints other colours, and scores near zero whatever its
generator thought of it. Each hypothesis is also scored in 3D (geometric_agreement: the share of
both models' Gaussian centres that T lays onto the other's surface, normals and colours agreeing),
and ranked by the product of the two: at a small overlap a wrong transform that paints a similar
share of pixels rarely also lays the centres onto each other, and the other way round (wild.md:
on 13 tuning pairs at overlap 0.15 the render score alone put a wrong answer first on 2 and left the
right one within 1.25x of a different answer on 4 more; the product: 0 and 1). The best hypothesis
goes to the photometric refinement; its margins over the best *different* answers (margins) are
evidence for the confidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import Camera
from ..geometry.rotation import rotation_angle
from ..geometry.sim3 import Sim3
from ..model import GaussianModel

DEPTH_TOL = 0.03  # relative depth difference at which a pixel's agreement falls to 1/e
COLOUR_TOL = 0.12  # mean absolute RGB difference at which it falls to 1/e


@dataclass
class Verified:
    """A hypothesis' agreement. score: sum over views of agreeing pixels / pixels either model
    renders, averaged over views; covisible: pixels both render / pixels either renders;
    points: A-frame centroid of the agreeing pixels (a pivot for refinement); cameras: the views
    (A's frame) ordered by how much of the overlap they show."""

    score: float
    covisible: float
    depth_agreement: float
    colour_agreement: float
    points: np.ndarray | None = None
    cameras: list = field(default_factory=list)
    per_view: list = field(default_factory=list)
    surface_agreement: float = 0.0  # agreeing pixels / pixels both render, averaged over views
    geometric: float = 0.0  # geometric_agreement (set by rank_hypotheses)

    @property
    def combined(self) -> float:
        """What hypotheses are ranked by: the render score times the 3D agreement above chance."""
        return self.score * (self.geometric + GEOMETRIC_FLOOR)

    def to_dict(self) -> dict:
        return {"score": self.score, "covisible": self.covisible, "depth_agreement": self.depth_agreement,
                "colour_agreement": self.colour_agreement, "surface_agreement": self.surface_agreement,
                "geometric": self.geometric, "combined": self.combined}


def _spread(cams: list[Camera], k: int) -> list[Camera]:
    if len(cams) <= k:
        return list(cams)
    idx = np.unique(np.linspace(0, len(cams) - 1, k).round().astype(int))
    return [cams[i] for i in idx]


def _camera_key(cam: Camera) -> tuple:
    return (cam.R.detach().numpy().tobytes(), cam.t.detach().numpy().tobytes(), str(cam.R.dtype), cam.fx, cam.fy,
            cam.cx, cam.cy, cam.width, cam.height)


def verify(model_a: GaussianModel, model_b: GaussianModel, T: Sim3, cams_a: list[Camera], cams_b: list[Camera],
           *, width: int = 64, n_views: int = 12, backend: str = "auto", near: float = 1e-3,
           max_gaussians: int = 200_000, renders_a: dict | None = None) -> Verified:
    """Agreement of A and T(B) at up to n_views viewpoints (half A's cameras, half B's moved by T).

    renders_a: a dict that keeps A's renders by camera between calls on the same model_a (A does not
    move between hypotheses, so its render at its own cameras is the same for each: the same pixels,
    rendered once)."""
    from ..rendering import render

    a = model_a.most_visible(max_gaussians)
    b = T.apply_to_model(model_b.most_visible(max_gaussians))
    half = max(1, n_views // 2)
    cams = [c.resized(width) for c in _spread(cams_a, half)]
    cams += [T.apply_to_camera(c).resized(width) for c in _spread(cams_b, half)]
    per_view, pts = [], []
    tot_agree = tot_cov = tot_d = tot_c = tot_s = 0.0
    with torch.no_grad():
        for cam in cams:
            key = (id(model_a), max_gaussians, backend, near, _camera_key(cam))
            ra = renders_a.get(key) if renders_a is not None else None
            if ra is None:
                ra = render(a, cam, backend=backend, near=near)
                if renders_a is not None:
                    renders_a[key] = ra
            rb = render(b, cam, backend=backend, near=near)
            va, vb = ra.alpha.numpy() > 0.5, rb.alpha.numpy() > 0.5
            either = va | vb
            both = va & vb
            n_either = max(int(either.sum()), 1)
            da, db = ra.depth.numpy().astype(np.float64), rb.depth.numpy().astype(np.float64)
            rel = np.abs(da - db) / np.maximum(np.minimum(da, db), 1e-12)
            dcol = np.abs(ra.rgb.clamp(0, 1).numpy() - rb.rgb.clamp(0, 1).numpy()).mean(axis=2)
            wd = np.exp(-((rel / DEPTH_TOL) ** 2)) * both
            wc = np.exp(-((dcol / COLOUR_TOL) ** 2)) * both
            agree = wd * wc
            s = float(agree.sum()) / n_either
            per_view.append({"camera": cam.name, "score": s, "covisible": float(both.sum()) / n_either})
            tot_agree += s
            tot_cov += float(both.sum()) / n_either
            nb = max(float(both.sum()), 1.0)
            tot_d += float(wd.sum()) / nb
            tot_c += float(wc.sum()) / nb
            tot_s += float(agree.sum()) / nb
            if agree.sum() > 0:
                vv, uu = np.nonzero(agree > 0.5)
                if len(uu):
                    uv = torch.as_tensor(np.stack([uu + 0.5, vv + 0.5], 1), dtype=torch.float64)
                    pts.append(cam.unproject(uv, torch.as_tensor(da[vv, uu])).numpy())
    n = max(len(cams), 1)
    order = np.argsort([-v["score"] for v in per_view], kind="stable")
    centroid = np.concatenate(pts).mean(0) if pts else None
    return Verified(tot_agree / n, tot_cov / n, tot_d / n, tot_c / n, centroid,
                    [cams[i] for i in order], [per_view[i] for i in order], tot_s / n)


OVERLAP_RADIUS = 0.02  # of A's extent: an A Gaussian within this of a T(B) Gaussian is in the overlap


def overlap_cameras(model_a: GaussianModel, model_b: GaussianModel, T: Sim3, cams_a: list[Camera],
                    cams_b: list[Camera], *, extent: float, k: int = 12, near: float = 1e-3,
                    max_gaussians: int = 200_000) -> list[Camera]:
    """Of A's cameras and B's moved by T, the k (A's frame) whose frustums hold most of the overlap
    under T: A's Gaussians within OVERLAP_RADIUS * extent of a T(B) Gaussian. [] when there is none."""
    from scipy.spatial import cKDTree

    from ..rendering.projection import frustum_cull

    am = model_a.most_visible(max_gaussians).means.detach().double()
    bt = T.apply(model_b.most_visible(max_gaussians).means.detach().double()).numpy()
    d, _ = cKDTree(bt).query(am.numpy(), distance_upper_bound=OVERLAP_RADIUS * extent, workers=-1)
    shared = am[torch.as_tensor(np.isfinite(d))]
    if len(shared) == 0:
        return []
    cams = list(cams_a) + [T.apply_to_camera(c) for c in cams_b]
    counts = np.array([int(frustum_cull(shared, c, near).numel()) for c in cams])
    order = np.argsort(-counts, kind="stable")[:k]
    return [cams[i] for i in order if counts[i] > 0]


def verify_on_overlap(model_a: GaussianModel, model_b: GaussianModel, T: Sim3, cams_a: list[Camera],
                      cams_b: list[Camera], *, extent: float, width: int = 64, n_views: int = 12,
                      backend: str = "auto", near: float = 1e-3) -> Verified:
    """verify() at the viewpoints that look at the overlap under T (overlap_cameras): at a small
    overlap most pixels of a model's own views show what the other never saw, which dilutes score;
    its surface_agreement (agreeing / covisible pixels) here does not depend on how large the
    overlap is. A zero Verified when T leaves no overlap."""
    cams = overlap_cameras(model_a, model_b, T, cams_a, cams_b, extent=extent, k=n_views, near=near)
    if not cams:
        return Verified(0.0, 0.0, 0.0, 0.0)
    return verify(model_a, model_b, T, cams, [], width=width, n_views=2 * len(cams), backend=backend, near=near)


def same_transform(T1: Sim3, T2: Sim3, points: torch.Tensor, extent: float, *, deg: float = 2.0,
                   frac: float = 0.02) -> bool:
    """Whether two hypotheses are the same answer: rotation within `deg` and B's points placed within
    `frac` of A's extent (RMS) of each other."""
    if math.degrees(float(rotation_angle(T1.R @ T2.R.T))) > deg:
        return False
    p = points.detach().double()
    if len(p) > 5000:
        p = p[torch.randperm(len(p), generator=torch.Generator().manual_seed(0))[:5000]]
    d = (T1.apply(p) - T2.apply(p)).norm(dim=1)
    return float(d.pow(2).mean().sqrt()) <= frac * extent


# A model's centres against an unrelated cloud lie on its surface at a fraction below this
# (features3d.FAILURE_SCORE's measurement: random clouds < 0.01): what 3D agreement is worth at chance.
GEOMETRIC_FLOOR = 0.01


def geometric_agreement(model_a: GaussianModel, model_b: GaussianModel, transforms: list[Sim3], *,
                        seed: int = 0, clouds=None) -> list[float]:
    """Per transform T, the symmetric share of A's and T(B)'s Gaussian centres that lie on the other's
    surface (hypotheses.overlap_score: a centre of the other within 3 of A's units, normals agreeing
    to |cos| >= 0.8, RGB within 0.1), on both models' clouds as features3d builds them. Scale-free, in
    [0, 1]; 0 for every T when a model has too few usable Gaussians. clouds: hypotheses.model_clouds'
    (model_a, model_b, seed=seed), when the caller has built them already."""
    from .features3d import MAX_SUPPORT, SCORE_UNITS
    from .hypotheses import model_clouds, overlap_score

    ca, cb = clouds or model_clouds(model_a, model_b, seed=seed, max_points=MAX_SUPPORT)
    if len(ca) < 10 or len(cb) < 10:
        return [0.0] * len(transforms)
    return [overlap_score(ca, cb, T, units=SCORE_UNITS, seed=seed)["fraction"] for T in transforms]


def rank_hypotheses(model_a, model_b, hypotheses, cams_a, cams_b, *, extent_a: float, seed: int = 0, clouds=None,
                    **kw):
    """Verify every hypothesis (duplicates, the same answer from several generators, verified once),
    in the renders (verify) and in 3D (geometric_agreement, on `clouds` when given); returns
    [(hypothesis, Verified)] best first by Verified.combined ([] when there is none). How far the best
    stands out: margins()."""
    verified = []
    for h in hypotheses:
        dup = next((v for g, v in verified if same_transform(g.transform, h.transform, model_b.means, extent_a,
                                                             deg=0.5, frac=0.005)), None)
        verified.append((h, dup if dup is not None else verify(model_a, model_b, h.transform, cams_a, cams_b, **kw)))
    if not verified:
        return []
    unique = list({id(v): (h, v) for h, v in verified}.values())
    for (_, v), g in zip(unique, geometric_agreement(model_a, model_b, [h.transform for h, _ in unique], seed=seed,
                                                        clouds=clouds)):
        v.geometric = float(g)
    verified.sort(key=lambda hv: -hv[1].combined)
    return verified


def margins(ranked: list, points: torch.Tensor, extent: float) -> tuple[float, float]:
    """How far ranked[0] (rank_hypotheses' order) stands out, each measure against its own best
    *different* answer: (render score minus the highest render score of a different answer, combined
    score over the highest combined score of a different answer, capped at 1e6 so that it stays plain
    JSON). Without a different answer: (its render score, 1e6)."""
    best_h, best_v = ranked[0]
    rest = ranked[1:]
    by_render = sorted(rest, key=lambda hv: -hv[1].score)
    k = first_different(best_h.transform, [h.transform for h, _ in by_render], points, extent)
    margin = best_v.score - (by_render[k][1].score if k is not None else 0.0)
    k = first_different(best_h.transform, [h.transform for h, _ in rest], points, extent)
    ratio = min(best_v.combined / max(rest[k][1].combined, 1e-12), 1e6) if k is not None else 1e6
    return margin, ratio


def first_different(T: Sim3, others: list[Sim3], points: torch.Tensor, extent: float) -> int | None:
    """Index of the first of `others` that is a different answer from T (same_transform), or None."""
    return next((k for k, U in enumerate(others) if not same_transform(T, U, points, extent)), None)
