"""register(): the PhotoReg pipeline for two models, stage by stage.

    views -> hypotheses: [retrieval (top-k cross-model pairs) -> keypoint coarse Sim(3)],
                         [3D features of the Gaussians], [principal axes], ...
          -> verifier (render agreement of A and T(B); best + margin) -> scale cross-check
          -> photometric refinement -> confidence -> (fusion, by the caller or the CLI)
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import Camera
from ..geometry.rotation import rotation_angle
from ..geometry.sim3 import Sim3
from ..model import GaussianModel
from ..progress import progress_bar
from ..fusion.fuse import fuse, fusion_mode
from .config import GENERATORS, RegistrationConfig
from .refine import GeometryTerm, refine
from .scale import depth_ratio_rescale, scale_about
from .hypotheses import Hypothesis, model_clouds, overlap_score
from .verify import margins, rank_hypotheses, verify
from .views import choose_viewpoints, crop, render_views, robust_bounds


@dataclass
class RegistrationResult:
    """Outcome of registering model B into model A's frame (Open3D-style summary fields included)."""

    transform: Sim3 | None  # maps B's coordinates into A's frame
    success: bool
    confidence: float
    reason: str
    stages: dict  # per-stage estimates and diagnostics
    timings: dict
    overlap_fraction: float = 0.0
    photometric_residual: float = math.nan
    pairs: list = field(default_factory=list)
    evidence: dict = field(default_factory=dict)

    @property
    def transformation(self) -> np.ndarray:
        return (self.transform or Sim3.identity()).matrix().detach().numpy()

    @property
    def fitness(self) -> float:
        return self.overlap_fraction

    @property
    def inlier_rmse(self) -> float:
        """RMS distance (A's units) between the final answer's 3D inliers: Gaussian centres of B moved
        into A's frame and of A within 3 of A's units (the median spacing of its centres), normals and
        colours agreeing. NaN where there is no answer."""
        final = self.stages.get("verify", {}).get("final", {})
        return float(final.get("inlier_rmse", self.stages.get("coarse", {}).get("rmse", math.nan)))

    def fuse(self, model_a: GaussianModel, model_b: GaussianModel, mode: str = "auto",
             cameras: tuple | None = None) -> GaussianModel:
        """B moved into A's frame and merged with A. mode "auto": "select" when both models' cameras
        are given (cameras=(cams_a, cams_b), each in its model's frame) and the pair is small enough,
        "visibility" when it is larger, else "concat" (fuse.fusion_mode)."""
        if self.transform is None:
            raise ValueError("registration produced no transform")
        mode = fusion_mode(mode, cameras, (len(model_a), len(model_b)))
        return fuse([model_a, model_b], [Sim3.identity(), self.transform], mode=mode,
                    cameras=list(cameras) if mode in ("visibility", "select") and cameras else None)

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "confidence": self.confidence,
            "reason": self.reason,
            "transform": self.transform.to_dict() if self.transform is not None else None,
            "overlap_fraction": self.overlap_fraction,
            "photometric_residual": self.photometric_residual,
            "evidence": self.evidence,
            "stages": self.stages,
            "timings": self.timings,
            "pairs": self.pairs,
        }


def _log(config, msg):
    if config.progress:
        print(f"[photoreg] {msg}", file=sys.stderr, flush=True)


def _compile_ahead(config):
    """On the first run after an install: the refinement's and the fusion's kernels compiled by a second
    process while this one renders its views (rendering/kernel_cache.py); once per process."""
    if config.backend in ("auto", "numba"):
        from ..rendering.kernel_cache import compile_in_background

        if compile_in_background():
            _log(config, "first run after an install: compiling the CPU renderer's kernels, some in a second "
                         "process (later runs load them from numba's cache)")


def _sim3_summary(T: Sim3 | None) -> dict | None:
    return None if T is None else T.to_dict()


def _for_estimation(model: GaussianModel, name: str, config: RegistrationConfig) -> tuple[GaussianModel, dict]:
    """The Gaussians registration estimates from: the usable ones (the rest dropped and counted, see
    io/validate.py) and, for models over config.max_gaussians, the most visible of them (opacity x
    projected area): the small faint ones barely change a render at registration resolutions. The
    transform found applies to the whole model (the caller fuses the models it passed)."""
    from ..io.validate import MIN_REGISTER_GAUSSIANS, clean_model

    model, check = clean_model(model, name, min_gaussians=MIN_REGISTER_GAUSSIANS)
    info = check.to_dict()
    if config.max_gaussians:
        model = model.most_visible(config.max_gaussians)
    info["estimated_on"] = len(model)
    return model, info


def _cameras_for(model, cameras, config, name):
    """(cameras at the matching width, the model as the views show it, viewpoint info)."""
    if cameras:
        return [c.resized(config.match_width) for c in cameras], model, {"given": len(cameras)}
    h = round(config.match_width * 3 / 4)
    cams, info = choose_viewpoints(model, config.n_views, config.match_width, h, seed=config.seed,
                                   backend=config.backend)
    return cams, crop(model, info["crop"]), info


def _generator(name: str):
    """A Sim(3) hypothesis generator that needs no views: f(model_a, model_b, seed, clouds) -> [Hypothesis]
    (clouds: hypotheses.model_clouds(model_a, model_b, seed=seed), or None to build them)."""
    if name == "features3d":
        from .features3d import geometric_hypotheses

        return lambda a, b, seed, clouds=None: geometric_hypotheses(a, b, seed=seed, clouds=clouds)
    if name == "axes":
        from .axes import principal_axes_hypotheses

        return lambda a, b, seed, clouds=None: principal_axes_hypotheses(a, b, seed=seed, clouds=clouds)
    raise ValueError(f"unknown hypothesis generator {name!r} (choose from {', '.join(GENERATORS)})")


def _used_matches(coarse, cams_a, cams_b, max_per_pair: int = 400) -> list[dict]:
    """The keypoint correspondences the coarse stage pooled, per view pair, as pixel positions in
    each view (at the matching width) with their RANSAC inlier flag: what the report draws."""
    out = []
    for k, (i, j) in enumerate(coarse.pairs_used):
        sel = np.flatnonzero(coarse.pair_ids == k)[:max_per_pair]
        if len(sel) == 0:
            continue
        uv_a, _ = cams_a[i].project(torch.as_tensor(coarse.dst_a[sel]))
        uv_b, _ = cams_b[j].project(torch.as_tensor(coarse.src_b[sel]))
        out.append({"a": int(i), "b": int(j), "width": int(cams_a[i].width),
                    "uv_a": np.round(uv_a.numpy(), 2).tolist(), "uv_b": np.round(uv_b.numpy(), 2).tolist(),
                    "inlier": [bool(x) for x in coarse.inliers[sel]]})
    return out


def prepare_views(model: GaussianModel, cameras: list[Camera] | None, config: RegistrationConfig):
    """(cameras, views) of one model exactly as register() renders them."""
    _compile_ahead(config)
    _, extent, _ = robust_bounds(model)
    cams, shown, _ = _cameras_for(model, cameras, config, "")
    return cams, render_views(shown, cams, backend=config.backend, near=1e-3 * extent)


# The refined transform is kept unless it verifies this much (relative) worse than its start. On the
# tuning split of wild.py (wild, demo and ablation rows) a refinement that brought the answer nearer the
# truth fell at most 0.69 % below its start's score (verifier noise at a moved viewpoint set). 5 % before
# the fifth session; of the hold-out positives that fell 1.0-2.6 %, refinement had moved 4 of 6 away from
# the truth, by up to 1.1 deg (wild.md).
REFINED_WORSE = 0.01

# With both models' cameras, a depth-ratio scale this far (relative) from the best hypothesis' competes
# with it (register): the success bound on scale of every benchmark here, and same_transform's 2 %.
SCALE_RIVAL = 0.02

# Evidence -> confidence: each term maps one measurement to [0, 1] (1 = as good as a correct
# registration shows); chosen on the tuning split of benchmarks/wild.py and the demo (see wild.md).
CHANCE_FLOOR = 0.005  # verify scores below this are noise (a model verified against nothing scores 0)


# Hypotheses whose rotation is within this of the best's are its near misses, not chance: they lay much
# of the same surface onto A (a room seen from its cameras: 4-10 deg off, they verified at 0.65 of the
# answer's score and refused it; wild.md, seventh session).
NEAR_MISS_DEG = 10.0


def chance_level(scores: list[float], rotations: list | None = None) -> float:
    """verify_null: the median verify score of the hypotheses after the best (scores best first, as
    rank_hypotheses orders them; 0 when there is no other) that are not near misses of it: with
    `rotations` (each hypothesis' 3x3 rotation tensor, the same order), those whose rotation is more than
    NEAR_MISS_DEG from the best's (0 when none is). It depends on the models (colour, texture, how much
    of each view they fill), so the agreement and margin terms are measured against it, not against
    fixed levels: fixed levels chosen on one object (leica) refused true pairs of another whose scores
    all sit lower (yashica)."""
    rest = list(scores[1:])
    if rotations is not None:
        R0 = rotations[0].double()
        rest = [s for s, R in zip(rest, rotations[1:])
                if math.degrees(float(rotation_angle(R0 @ R.double().T))) > NEAR_MISS_DEG]
    return float(np.median(rest)) if rest else 0.0


def _chance(e: dict) -> float:
    return max(e.get("verify_null", 0.0), CHANCE_FLOOR)


def _runner_up(e: dict) -> float:
    """The verify score of the best answer different from the chosen one."""
    return max(e.get("verify_score", 0.0) - e.get("verify_margin", 0.0), CHANCE_FLOOR)


CONFIDENCE_TERMS = {
    # share of the pixels either model renders where A and T(B) show the same surface (verify.py),
    # as a multiple of what the wrong hypotheses get (true pairs at overlap >= 0.15: 1.9-9 times;
    # different objects and disjoint parts: 1.5-1.7; tune split of wild.py), and at least 0.01
    "agreement": lambda e: min((e.get("verify_final", 0.0) - 0.01) / 0.03,
                               (e.get("verify_final", 0.0) / _chance(e) - 1.7) / 2.0),
    # how much better the best answer verifies than the best different one: as a ratio (negatives,
    # a part against its own mirror image included, 1.05-1.21; true pairs 1.03-1.6 at overlap 0.15,
    # 2.4-5 at 0.3: tune split of wild.py) or, as before, as a difference (a part against its mirror
    # image 0.015, true pairs at overlap >= 0.3 0.03-0.11): where both models agree on much of each
    # view, a different answer a few degrees off also verifies well and only the difference shows
    # or as the ratio of the combined scores (render x 3D agreement, verify.rank_hypotheses): on the
    # tuning pairs at overlap 0.15 (leica seeds 0-4 and 10-17) 1.2-6.9 for the true answer, against
    # 1.0-1.7 for different objects and disjoint parts (a part against its mirror image: chirality)
    "margin": lambda e: max((e.get("verify_score", 0.0) / _runner_up(e) - 1.3) / 0.7,
                            (e.get("verify_margin", 0.0) - 0.015) / 0.04,
                            (e.get("combined_ratio", 0.0) - 1.8) / 0.7),
    "overlap": lambda e: e.get("overlap_fraction", 0.0) / 0.08,
    "photometric": lambda e: (0.85 - e.get("residual_ratio", 1.0)) / 0.35,
    # refinement stayed near the verified hypothesis (a wrong start wanders off)
    "stability": lambda e: min((6.0 - e.get("coarse_refined_deg", 0.0)) / 4.0,
                               (0.15 - e.get("coarse_refined_scale", 0.0)) / 0.1),
}


def chirality_check(model_a, model_b, T: Sim3, cams_a, config: RegistrationConfig, extent_a: float,
                    near_a: float, clouds=None, renders_a: dict | None = None) -> dict:
    """How well B's mirror image fits A, against B itself: both verified at A's own viewpoints and in
    3D (verify.Verified.combined, as hypotheses are ranked), the mirror under the best of the
    view-free generators' hypotheses for it. ratio = mirror / B; a part and its mirror image cannot
    both fit, so ratio >= 1 says the evidence does not know which one it saw (wild.md: a real object
    against its own mirror image registered at 0.515). clouds: register()'s hypotheses.model_clouds."""
    from ..geometry.transform import mirror_model
    from .hypotheses import CLOUD_POINTS, model_cloud, model_clouds, subsample_rate
    from .verify import geometric_agreement

    mirror = mirror_model(model_b)
    ca, cb = clouds or model_clouds(model_a, model_b, seed=config.seed)
    cm = model_cloud(mirror, rate=subsample_rate([model_a, mirror], CLOUD_POINTS), seed=config.seed + 1)
    found = []
    for name in config.generators:
        if name == "keypoints":
            continue
        try:
            found += _generator(name)(model_a, mirror, config.seed, (ca, cm))
        except (ArithmeticError, np.linalg.LinAlgError):
            pass
    kw = dict(width=config.verify_width, n_views=config.verify_views, backend=config.backend, near=near_a,
              renders_a=renders_a)
    # A's viewpoints for both halves (B's cameras cannot be mirrored into proper cameras)
    own = verify(model_a, model_b, T, cams_a, [T.inverse().apply_to_camera(c) for c in cams_a], **kw)
    own.geometric = geometric_agreement(model_a, model_b, [T], seed=config.seed, clouds=(ca, cb))[0]
    geometric = geometric_agreement(model_a, mirror, [h.transform for h in found], seed=config.seed,
                                   clouds=(ca, cm)) if found else []
    best, best_source = None, None
    for h, g in zip(found, geometric):
        v = verify(model_a, mirror, h.transform, cams_a, [h.transform.inverse().apply_to_camera(c) for c in cams_a],
                   **kw)
        v.geometric = g
        if best is None or v.combined > best.combined:
            best, best_source = v, h.source
    ratio = best.combined / max(own.combined, 1e-12) if best is not None else 0.0
    return {"verify_b": float(own.score), "geometric_b": float(own.geometric),
            "verify_mirror": float(best.score) if best else 0.0,
            "geometric_mirror": float(best.geometric) if best else 0.0, "mirror_hypothesis": best_source,
            "n_mirror_hypotheses": len(found), "ratio": float(ratio)}


def scale_tie_note(ranked: list, rivals) -> str:
    """What to tell the user when the runner-up that keeps the margin small is the same answer at another
    scale (the depth-ratio rival, register): '' otherwise."""
    if rivals is None or len(ranked) < 2 or not all(any(h is r for r in rivals) for h, _ in ranked[:2]):
        return ""
    (h1, v1), (h2, v2) = ranked[:2]
    name = {"depth_ratio": "the depth ratio"}
    return (f"; the scale is not determined: {float(h1.transform.scale):.4g} ({name.get(h1.source, h1.source)}) and "
            f"{float(h2.transform.scale):.4g} ({name.get(h2.source, h2.source)}) verify alike "
            f"({v1.score:.3f} against {v2.score:.3f})")


# the confidence is at most WEAKEST_CAP[0] + WEAKEST_CAP[1] * (the weakest term): 0.25 where a term is at
# the level of wrong answers, rising to no cap at 0.3, so that a success (0.5) needs every term at least
# 0.1. A hard cap at 0 alone let one term barely above it pass: with the other four at 1, a term at 0.03
# gave 0.50 (the geometric mean). On wild.py's tune split, answers with the true hypotheses taken away
# (the "decoy" kind) have four terms at 1 and the photometric term at 0; the weakest term of a right
# tune answer is at least 0.22.
WEAKEST_CAP = (0.25, 2.5)


def confidence_from(evidence: dict) -> tuple[float, str]:
    """Combine independent evidence into a confidence in [0, 1] and the weakest reason: the geometric
    mean of the terms, capped by the weakest term (WEAKEST_CAP)."""
    terms = {k: float(np.clip(f(evidence), 0, 1)) for k, f in CONFIDENCE_TERMS.items()}
    weakest = min(terms, key=terms.get)
    conf = float(np.prod([max(v, 1e-6) for v in terms.values()]) ** (1.0 / len(terms)))
    conf = min(conf, WEAKEST_CAP[0] + WEAKEST_CAP[1] * terms[weakest])
    if evidence.get("mirror_ratio", 0.0) >= 1.0:  # B's mirror image fits as well (chirality_check)
        conf, weakest = min(conf, 0.25), "chirality"
    return conf, weakest


def register(model_a: GaussianModel, model_b: GaussianModel, cameras_a: list[Camera] | None = None,
             cameras_b: list[Camera] | None = None, config: RegistrationConfig | None = None, *,
             precomputed: dict | None = None, points=None) -> RegistrationResult:
    """Find the Sim(3) that maps model_b into model_a's frame.

    precomputed (for registering many models, multi/graph.py): {"cams_a", "views_a", "cams_b", "views_b"}
    rendered as this function would (see prepare_views), and optionally "pairs" (rank_pairs' output
    with this config), so views and features are computed once per model, not once per pair.

    points: (src_b (N, 3), dst_a (N, 3), weights (N,) or None), known pairs of the same point in B and
    in A (N >= 3): fitted (geometry.sim3.fit_sim3_points) into one more hypothesis, which the verifier
    ranks like every other."""
    from .coarse import estimate_coarse
    from .retrieval import rank_pairs

    config = config or RegistrationConfig()
    timings: dict = {}
    stages: dict = {}
    _compile_ahead(config)
    model_a, stages_input_a = _for_estimation(model_a, "model A", config)
    model_b, stages_input_b = _for_estimation(model_b, "model B", config)
    stages["input"] = {"a": stages_input_a, "b": stages_input_b}
    torch.manual_seed(config.seed)

    t0 = time.perf_counter()
    _, extent_a, _ = robust_bounds(model_a)
    _, extent_b, _ = robust_bounds(model_b)
    near_a, near_b = 1e-3 * extent_a, 1e-3 * extent_b
    if precomputed is not None:
        cams_a, views_a = precomputed["cams_a"], precomputed["views_a"]
        cams_b, views_b = precomputed["cams_b"], precomputed["views_b"]
    else:
        cams_a, shown_a, stages["viewpoints_a"] = _cameras_for(model_a, cameras_a, config, "A")
        cams_b, shown_b, stages["viewpoints_b"] = _cameras_for(model_b, cameras_b, config, "B")
        _log(config, f"rendering {len(cams_a)} + {len(cams_b)} views at {config.match_width} px")
        with progress_bar(len(cams_a) + len(cams_b), "rendering views", config.progress) as bar:
            views_a = render_views(shown_a, cams_a, backend=config.backend, near=near_a, bar=bar)
            views_b = render_views(shown_b, cams_b, backend=config.backend, near=near_b, bar=bar)
    timings["views"] = time.perf_counter() - t0

    hypotheses: list[Hypothesis] = []
    pairs, pair_list, coarse = [], [], None
    if "keypoints" in config.generators:
        t0 = time.perf_counter()
        _log(config, f"ranking cross-model pairs ({config.retrieval})")
        if precomputed is not None and precomputed.get("pairs") is not None:
            pairs = precomputed["pairs"]
        else:
            pairs = rank_pairs(views_a, views_b, backend=config.retrieval, top_k=config.top_k,
                               **config.retrieval_options)
        timings["retrieval"] = time.perf_counter() - t0
        pair_list = [{"a": int(p.i), "b": int(p.j), "score": float(p.score),
                      "camera_a": cams_a[p.i].name, "camera_b": cams_b[p.j].name} for p in pairs]

        t0 = time.perf_counter()
        _log(config, f"coarse registration ({config.coarse})")
        coarse = estimate_coarse(views_a, views_b, pairs, backend=config.coarse, **config.coarse_options)
        timings["coarse"] = time.perf_counter() - t0
        stages["coarse"] = {
            "transform": _sim3_summary(coarse.transform), "n_correspondences": int(coarse.n_correspondences),
            "n_inliers": int(coarse.n_inliers), "inlier_ratio": float(coarse.inlier_ratio),
            "rmse": float(coarse.rmse), "pairs_used": [list(map(int, p)) for p in coarse.pairs_used],
        }
        stages["coarse"]["matches"] = _used_matches(coarse, cams_a, cams_b)
        if coarse.transform is not None:
            hypotheses.append(Hypothesis(coarse.transform, "keypoints", float(coarse.n_inliers),
                                         {"n_inliers": int(coarse.n_inliers),
                                          "inlier_ratio": float(coarse.inlier_ratio)}))
    evidence = {"n_inliers": int(coarse.n_inliers) if coarse else 0,
                "inlier_ratio": float(coarse.inlier_ratio) if coarse else 0.0}
    t0 = time.perf_counter()
    clouds = model_clouds(model_a, model_b, seed=config.seed)  # for every view-free stage
    timings["clouds"] = time.perf_counter() - t0
    for name in config.generators:
        if name == "keypoints":
            continue
        t0 = time.perf_counter()
        _log(config, f"hypotheses from {name}")
        try:
            found = _generator(name)(model_a, model_b, config.seed, clouds)
        except (ArithmeticError, np.linalg.LinAlgError) as e:  # a generator may fail on a pair: the others go on
            found = []
            stages.setdefault("generator_failures", {})[name] = f"{type(e).__name__}: {e}"
        hypotheses += found
        timings[f"hypotheses_{name}"] = time.perf_counter() - t0

    if points is not None:
        from ..geometry.sim3 import fit_sim3_points

        fit = fit_sim3_points(np.asarray(points[0]), np.asarray(points[1]),
                              None if len(points) < 3 or points[2] is None else np.asarray(points[2]))
        hypotheses.append(Hypothesis(fit.transform, "points", float(fit.inliers.sum()),
                                     {"rms": fit.rms, "pairs": int(len(fit.residuals)), "method": fit.method}))
    t0 = time.perf_counter()
    _log(config, f"verifying {len(hypotheses)} hypotheses")
    renders_a: dict = {}  # A's renders by camera, shared by every verify() of this registration
    verify_kw = dict(extent_a=extent_a, width=config.verify_width, n_views=config.verify_views,
                     backend=config.backend, near=near_a, seed=config.seed, clouds=clouds, renders_a=renders_a)
    ranked = rank_hypotheses(model_a, model_b, hypotheses, cams_a, cams_b, **verify_kw)
    timings["verify"] = time.perf_counter() - t0
    if not ranked:
        reason = ("no hypothesis: no generator found a consistent transform "
                  f"({evidence['n_inliers']} keypoint inliers): the models may not overlap")
        return RegistrationResult(None, False, 0.0, reason, stages, timings, pairs=pair_list, evidence=evidence)

    def record_ranking(rivals=None):
        """The verifier's ranking into stages and evidence (again when a hypothesis joins it). rivals: two
        hypotheses that are different answers although same_transform may call them one (the same
        rotation, scales apart): when one of them ranks first, the other counts as its runner-up too."""
        stages["hypotheses"] = [{"source": h.source, "score": float(h.score), "info": h.info,
                                 "transform": _sim3_summary(h.transform), "verified": v.to_dict()}
                                for h, v in ranked]
        best, best_v = ranked[0]
        margin, combined_ratio = margins(ranked, model_b.means, extent_a)
        if rivals is not None and any(best is h for h in rivals):
            other = rivals[1] if best is rivals[0] else rivals[0]
            other_v = next(v for h, v in ranked if h is other)
            margin = min(margin, best_v.score - other_v.score)
            combined_ratio = min(combined_ratio, best_v.combined / max(other_v.combined, 1e-12))
        stages["verify"] = {"best": best.source, "score": best_v.score, "margin": float(margin),
                            "combined_ratio": float(combined_ratio), "n_hypotheses": len(ranked)}
        evidence.update({"hypothesis": best.source, "verify_score": float(best_v.score),
                         "verify_margin": float(margin),
                         "verify_null": chance_level([v.score for _, v in ranked], [h.transform.R for h, _ in ranked]),
                         "geometric": float(best_v.geometric), "combined_ratio": float(combined_ratio)})
        return best, best_v

    best, best_v = record_ranking()
    T = T_coarse = best.transform
    rivals = None  # (the best hypothesis, its depth-ratio rescaling) when the scale stage makes them compete

    # the cameras where the two models are compared: the best pairs' cameras, all in A's frame
    ref_cams: list[Camera] = []
    if best.source == "keypoints":
        for p in pairs:
            for cam in (cams_a[p.i], T.apply_to_camera(cams_b[p.j])):
                if len(ref_cams) < config.refine_views:
                    ref_cams.append(cam)
    else:  # the verifier's views that show most of the overlap, at the matching width
        ref_cams = [c.resized(config.match_width) for c in best_v.cameras[:config.refine_views]]

    # the overlap's centre in A: the refinement's pivot, and where a rival scale keeps the overlap in place
    if best.source == "keypoints":
        pivot = torch.as_tensor(coarse.dst_a[coarse.inliers], dtype=torch.float64).mean(0)
    elif best_v.points is not None:
        pivot = torch.as_tensor(best_v.points, dtype=torch.float64)
    else:
        pivot = robust_bounds(model_a)[0]
    t0 = time.perf_counter()
    scale_info = depth_ratio_rescale(model_a, model_b, T, ref_cams[::2] or ref_cams, backend=config.backend,
                                     near=near_a, width=min(config.match_width, 128))
    stages["scale"] = {"depth_ratio_scale": scale_info.scale, "coarse_scale": float(T.scale),
                       "relative_difference": scale_info.scale / float(T.scale) - 1, "mode": config.scale_stage}
    if config.scale_stage == "on" and scale_info.transform is not None:
        T = scale_info.transform
    timings["scale"] = time.perf_counter() - t0
    if (config.scale_stage == "check" and scale_info.transform is not None and cameras_a is not None
            and cameras_b is not None and abs(stages["scale"]["relative_difference"]) > SCALE_RIVAL):
        # With both models' own cameras the depth ratio is a scale measured apart from the hypotheses'
        # geometry. Where it disagrees, the hypothesis rescaled to it about the overlap's centre (a fit to
        # correspondences errs in scale about their centroid) competes in the verifier's ranking, and each
        # of the two is the other's runner-up: a model that cannot tell the scales apart gets a small
        # margin (a keypoint answer 4 % off in scale had been reported at 0.83 while the depth ratio was
        # within 0.4 % of the truth: wild.md, seventh session). Without cameras the views are guessed and
        # the ratio is no such measurement (0.7-24 % from right answers on wild.py's tune split).
        t0 = time.perf_counter()
        rival = Hypothesis(scale_about(pivot, scale_info.scale / float(T.scale)) @ T, "depth_ratio",
                           float(scale_info.scale),
                           {"from": best.source, "relative_difference": stages["scale"]["relative_difference"]})
        rivals = (best, rival)
        ranked = sorted(ranked + rank_hypotheses(model_a, model_b, [rival], cams_a, cams_b, **verify_kw),
                        key=lambda hv: -hv[1].combined)
        stages["scale"]["competed"] = True
        stages["scale"]["rank"] = next(k for k, (h, _) in enumerate(ranked) if h is rival)
        best, best_v = record_ranking(rivals)
        T = T_coarse = best.transform
        timings["verify"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    # the refinement's objective at the pivot and views: for refining, and for measuring a kept hypothesis
    refine_args = dict(pivot=pivot, extent=extent_a, widths=config.refine_widths, backend=config.backend, near=near_a,
                       depth_weight=config.depth_weight, same_surface_tol=config.same_surface_tol)
    if config.refine:
        _log(config, f"photometric refinement at {len(ref_cams)} viewpoints, widths {list(config.refine_widths)}")
        with progress_bar(len(config.refine_widths) * config.refine_iters, "refining", config.progress) as bar:
            def report(width, it, loss):
                bar.set_postfix_str(f"{width}px loss {loss:.5f}")
                bar.update(1)

            ref = refine(model_a, model_b, T, ref_cams, max_iters=config.refine_iters,
                         geometry=GeometryTerm(*clouds, config.geometry_weight, seed=config.seed), progress=report,
                         **refine_args)
        levels = {}
        for width, _, loss in ref.history:
            levels.setdefault(width, []).append(loss)
        _log(config, "refinement loss " + ", ".join(f"{w}px {v[0]:.5f} -> {v[-1]:.5f}" for w, v in levels.items()))
        T_final = ref.transform
        stages["refine"] = {"transform": _sim3_summary(T_final), "loss_initial": ref.loss_initial,
                            "loss_final": ref.loss_final, "iterations": ref.iterations,
                            "history": [list(h) for h in ref.history]}
        overlap, residual = ref.overlap_fraction, ref.loss_final
    else:
        T_final = T
        from .refine import photometric_residual

        overlap, residual = photometric_residual(model_a, model_b, T, ref_cams, width=config.refine_widths[-1],
                                                 backend=config.backend, near=near_a)
    timings["refine"] = time.perf_counter() - t0

    from .refine import image_contrast

    contrast = image_contrast(model_a, ref_cams, width=config.refine_widths[-1], backend=config.backend, near=near_a)
    evidence.update({
        "overlap_fraction": float(overlap),
        "photometric_residual": float(residual),
        "residual_ratio": float(residual / max(contrast, 1e-6)),
        "coarse_refined_deg": float(np.degrees(float(rotation_angle(T_final.R @ T_coarse.R.T)))),
        "coarse_refined_scale": float(abs(math.log(float(T_final.scale) / float(T_coarse.scale)))),
    })
    t0 = time.perf_counter()
    final_v = verify(model_a, model_b, T_final, cams_a, cams_b, width=config.verify_width,
                     n_views=config.verify_views, backend=config.backend, near=near_a, renders_a=renders_a)
    timings["verify"] += time.perf_counter() - t0
    if config.refine and final_v.score < (1 - REFINED_WORSE) * best_v.score:
        # refinement is a polish: where it verifies clearly worse than the hypothesis it started from,
        # its objective (colour at a few views) disagrees with the verifier's (surfaces at many); keep
        # the start (wild.md: a trained pair moved 0.09 -> 4.5 deg by refinement, verified 0.136 -> 0.105).
        # coarse_refined_deg keeps how far refinement wanted to move: the stability term still sees it.
        _log(config, f"refinement verified worse ({final_v.score:.3f} < {best_v.score:.3f}): keeping the hypothesis")
        stages["refine"]["kept"] = False
        stages["refine"]["verify_refined"] = float(final_v.score)
        T_final = T
        # the residual the refinement would report at the hypothesis (its levels, no step: the same
        # same-surface pixels), so that the photometric term compares like with like: the plain
        # residual over every pixel both render is several times larger and refused right answers
        at_start = refine(model_a, model_b, T, ref_cams, max_iters=0, **refine_args)
        overlap, residual = at_start.overlap_fraction, at_start.loss_final
        evidence.update({"overlap_fraction": float(overlap), "photometric_residual": float(residual),
                         "residual_ratio": float(residual / max(contrast, 1e-6))})
        final_v = best_v if T is T_coarse else verify(model_a, model_b, T_final, cams_a, cams_b,
                                                      width=config.verify_width, n_views=config.verify_views,
                                                      backend=config.backend, near=near_a, renders_a=renders_a)
    elif config.refine:
        stages["refine"]["kept"] = True
    evidence["verify_final"] = float(final_v.score)
    stages["verify"]["final"] = final_v.to_dict()
    # the answer's 3D inliers (centres of T(B) and A within 3 of A's units, normals and colours agreeing;
    # hypotheses.overlap_score): inlier_rmse for every answer, whichever generator found it
    if len(clouds[0]) >= 10 and len(clouds[1]) >= 10:
        from .features3d import SCORE_UNITS

        o = overlap_score(*clouds, T_final, units=SCORE_UNITS, seed=config.seed)
        stages["verify"]["final"].update(inlier_fraction=o["fraction"], inlier_rmse=o["rms_units"] * clouds[0].unit)
    conf, weakest = confidence_from(evidence)
    # (needs a view-free generator: B's mirror image has no cameras of its own)
    if config.min_confidence <= conf < config.chirality_below and any(g != "keypoints" for g in config.generators):
        t0 = time.perf_counter()
        stages["chirality"] = chirality_check(model_a, model_b, T_final, cams_a, config, extent_a, near_a, clouds,
                                              renders_a)
        timings["chirality"] = time.perf_counter() - t0
        evidence["mirror_ratio"] = stages["chirality"]["ratio"]
        conf, weakest = confidence_from(evidence)
    success = conf >= config.min_confidence
    reason = "ok" if success else f"low confidence {conf:.2f} (weakest evidence: {weakest})"
    if not success and weakest == "margin":
        reason += scale_tie_note(ranked, rivals)
    timings["total"] = sum(timings.values())
    return RegistrationResult(T_final, success, conf, reason, stages, timings, overlap_fraction=float(overlap),
                              photometric_residual=float(residual), pairs=pair_list, evidence=evidence)
