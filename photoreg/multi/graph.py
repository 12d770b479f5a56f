"""register_many(): any number of models into the first model's frame.

    views (once per model) -> overlap discovery (retrieval scores of every model pair, on the views
    rendered once) -> pairwise registration of the promising pairs only (register(), reusing the
    views and the retrieval pairs) -> pose graph: maximum-confidence spanning tree rooted at model 0,
    then Sim(3) pose-graph optimisation over every edge (posegraph.py) -> (fusion)

Models that connect to nothing reachable from model 0 are left out (transform None) and reported.
The cost: rendering and feature extraction grow with the number of models, the cheap discovery
matching with the number of model pairs, and the expensive part (coarse + photometric refinement)
with the number of promising (overlapping) pairs only.

Then (MultiConfig.joint_refine, see benchmarks/results/multi_joint.md):
"photometric": every registered pair refitted at its own overlap views, the pose graph solved over
those edges with their photometric Hessians as information matrices (joint.py; a Laplace
approximation of one photometric optimisation of all poses over all overlaps), kept only when the
refitted edges agree better around the graph's loops than the registered ones (the default);
"gauss-seidel": each model refined against all its neighbours at once after the pose graph; "off".
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..model import GaussianModel
from ..fusion.fuse import fuse, fusion_mode
from ..registration.pipeline import RegistrationConfig, RegistrationResult, _for_estimation, prepare_views, register
from .config import MultiConfig
from .posegraph import PoseEdge, PoseGraphSolution, solve_pose_graph
from ..registration.views import robust_bounds


@dataclass
class MultiRegistrationResult:
    transforms: list  # Sim3 | None per model: model k -> model 0's frame (global optimisation)
    tree_transforms: list  # the same from the spanning tree alone
    candidates: list  # every model pair: {"i", "j", "score", "registered"}
    edges: list  # registered pairs: {"i", "j", "success", "confidence", ...}
    graph: PoseGraphSolution | None
    timings: dict
    reasons: dict = field(default_factory=dict)  # model index -> why it was left out
    pair_results: dict = field(default_factory=dict)  # (i, j) -> RegistrationResult
    joint: list | dict | None = None  # the photometric step's records (MultiConfig.joint_refine)
    inputs: list | None = None  # per model: what _for_estimation dropped and how many Gaussians were used
    graph_transforms: list | None = None  # the pose graph's poses (== transforms without joint refinement)

    @property
    def left_out(self) -> list[int]:
        return [k for k, T in enumerate(self.transforms) if T is None]

    @property
    def n_placed(self) -> int:
        return sum(T is not None for T in self.transforms)

    @property
    def success(self) -> bool:
        return not self.left_out

    def fuse(self, models: list[GaussianModel], mode: str = "auto", cameras: list | None = None,
             progress: bool = False) -> GaussianModel:
        """The placed models, in model 0's frame, merged (left-out models are not included). mode "auto"
        (the CLI's default): fuse.fusion_mode's choice (with every model's cameras select for a small
        pair, else visibility fusion; concat without). `progress`: distill's bar on stderr."""
        keep = [k for k, T in enumerate(self.transforms) if T is not None]
        cams = None if cameras is None else [cameras[k] for k in keep]
        mode = fusion_mode(mode, cams, [len(models[k]) for k in keep])
        return fuse([models[k] for k in keep], [self.transforms[k] for k in keep], mode=mode,
                    cameras=cams, progress=progress)

    def to_dict(self, files: list[str] | None = None) -> dict:
        files = files or [f"model_{k}" for k in range(len(self.transforms))]
        none = {"matrix": None, "scale": None, "rotation": None, "translation": None}
        models = []
        for k, (T, Tt) in enumerate(zip(self.transforms, self.tree_transforms)):
            entry = {"file": files[k], **(T.to_dict() if T is not None else none), "placed": T is not None}
            if T is None:
                entry["reason"] = self.reasons.get(k, "not connected to the first model")
            else:
                entry["spanning_tree"] = Tt.to_dict()["matrix"]
            models.append(entry)
        g = self.graph
        graph = {"candidates": self.candidates, "edges": self.edges}
        if g is not None:
            graph.update({
                "spanning_tree": [[g.edges[k].i, g.edges[k].j] for k in g.tree_edges],
                "component": g.component, "optimized": g.optimized, "iterations": g.iterations,
                "cost_initial": g.cost_initial, "cost_final": g.cost_final, "loop_closure": g.loop_closure(),
            })
        out = {"models": models, "success": self.success, "left_out": [files[k] for k in self.left_out],
               "graph": graph, "timings": self.timings}
        if self.joint is not None:
            out["joint_refinement"] = self.joint
        if self.inputs is not None:
            out["input_check"] = self.inputs
        return out


def _log(config, msg):
    if config.progress:
        print(f"[photoreg] {msg}", file=sys.stderr, flush=True)


def _promising(candidates: list[dict], retrieval: str, mc: MultiConfig, n_models: int = 0) -> list[dict]:
    thr = mc.min_view_matches if retrieval == "sift" else mc.min_similarity
    every = n_models <= mc.try_all_pairs_up_to
    chosen = [c for c in candidates if every or c["score"] >= thr]
    chosen.sort(key=lambda c: (-c["score"], c["i"], c["j"]))
    if mc.max_pairs_per_model is not None:
        count: dict[int, int] = {}
        kept = []
        for c in chosen:
            if count.get(c["i"], 0) < mc.max_pairs_per_model or count.get(c["j"], 0) < mc.max_pairs_per_model:
                kept.append(c)
                count[c["i"]] = count.get(c["i"], 0) + 1
                count[c["j"]] = count.get(c["j"], 0) + 1
        chosen = kept
    return chosen


def edge_weight(edge: dict) -> float:
    """An edge's weight in the spanning tree (maximum weight) and the pose graph: the registration's
    confidence x overlap_fraction^4 x min(1, coarse inliers / 150). The confidence saturates at 1 for
    most pairs that register; pairs that overlap less (fewer pixels compared photometrically, fewer
    keypoint inliers) give measurably less accurate transforms on the demo, so they should neither be
    chosen for the tree over a better edge nor pull the optimum as hard. The exponent was chosen on
    the demo benchmark runs (benchmarks/results/multi.md compares confidence only, ^2, ^4, ^8)."""
    support = (edge["coarse_inliers"] / 150.0 if edge.get("hypothesis", "keypoints") == "keypoints"
               else edge.get("verify_final", 0.0) / 0.3)  # another generator's: its render agreement
    return float(edge["confidence"] * min(1.0, max(edge["overlap_fraction"], 0.0)) ** WEIGHT_EXPONENT
                 * min(1.0, support))


WEIGHT_EXPONENT = 4


def joint_mode(mc: MultiConfig) -> str:
    v = mc.joint_refine
    mode = {False: "off", True: "gauss-seidel"}[v] if isinstance(v, bool) else ("off" if v is None else v)
    if mode not in ("off", "photometric", "gauss-seidel"):
        raise ValueError(f"MultiConfig.joint_refine: unknown {v!r} (off, photometric, gauss-seidel)")
    return mode


def photometric_edges(models, cameras, pose_edges: list[PoseEdge], extents, config: RegistrationConfig,
                      log=None) -> tuple[list[PoseEdge], list[dict]]:
    """Each registered pair's term of the photometric objective over all overlaps (joint.refine_edge):
    copies of the edges with the pair's optimum at its own overlap views and the information there
    (unscaled; see scale_information). Returns (edges, per-edge records)."""
    from .joint import refine_edge

    out, records = [], []
    for e in pose_edges:
        T, L, rec = refine_edge(models[e.i], models[e.j], e.transform, cameras[e.i], cameras[e.j], config)
        rec.update({"i": e.i, "j": e.j, "transform": T.to_dict()["matrix"]})
        records.append(rec)
        out.append(PoseEdge(e.i, e.j, T, e.confidence, dict(e.info), information=L))
        if log is not None:
            log(f"photometric edge {e.i}-{e.j}: {rec['views']} views, moved {rec.get('change_rotation_deg', 0):.3f} deg")
    return out, records


def inconsistency(sol: PoseGraphSolution, mc: MultiConfig) -> float | None:
    """The worst loop-closure errors after optimisation (rotation, scale, translation), each over the
    expected edge error (mc.sigmas), summed; None without loops. Without the truth, how well independent
    pairwise registrations agree around loops is the evidence of which set of edges is more accurate (on
    the demo it picked the better set in 6 of 6 tuning runs, benchmarks/results/multi_joint.md)."""
    lc = sol.loop_closure()
    if not lc["n_loops"] or lc["global"] is None:
        return None
    g = lc["global"]
    return (g["translation_frac"] / mc.sigmas[0] + math.radians(g["rotation_deg"]) / mc.sigmas[1]
            + g["scale_rel"] / mc.sigmas[2])


def scale_information(pose_edges: list[PoseEdge], extents, mc: MultiConfig) -> float:
    """Scale every edge information by one factor so that the median edge's (geometric-mean)
    information equals the scalar weighting's diag(1/sigma^2) in the pose graph's normalised frames:
    the relative weights of the edges and of their directions stay photometric, and the Huber
    threshold keeps its meaning. Edges with a non-positive-definite information lose it."""
    gdets = []
    for e in pose_edges:
        if e.information is None:
            continue
        sign, logdet = np.linalg.slogdet(e.information)
        if sign <= 0 or np.linalg.eigvalsh(e.information).min() <= 0:
            e.information = None
            continue
        # the normalised frames scale the tangent by model j's extent: det -> det x extent^6
        gdets.append((logdet + 6 * math.log(extents[e.j])) / 7)
    if not gdets:
        return math.nan
    sig = np.asarray([mc.sigmas[0]] * 3 + [mc.sigmas[1]] * 3 + [mc.sigmas[2]], float)
    factor = math.exp(float(np.mean(np.log(1.0 / sig ** 2))) - float(np.median(gdets)))
    for e in pose_edges:
        if e.information is not None:
            e.information = e.information * factor
    return factor


def _edge_summary(i, j, r: RegistrationResult) -> dict:
    return {"i": i, "j": j, "success": bool(r.success), "confidence": float(r.confidence), "reason": r.reason,
            "transform": r.transform.to_dict()["matrix"] if r.transform is not None else None,
            "overlap_fraction": float(r.overlap_fraction), "photometric_residual": float(r.photometric_residual),
            "coarse_inliers": int(r.stages.get("coarse", {}).get("n_inliers", 0)),
            "hypothesis": r.evidence.get("hypothesis", "keypoints"), "verify_final": float(r.evidence.get("verify_final", 0.0)),
            "time_s": float(r.timings.get("total", math.nan))}


def checked_cameras(models: list, cameras: list | None) -> list:
    """cameras as one entry per model (None: no cameras for any), after checking there are two or more
    models and as many camera lists."""
    n = len(models)
    if n < 2:
        raise InputError(None, f"need at least two models, got {n}")
    cameras = list(cameras) if cameras is not None else [None] * n
    if len(cameras) != n:
        raise InputError(None, f"got {len(cameras)} camera lists for {n} models")
    return cameras


def register_many(models: list[GaussianModel], cameras: list | None = None, config: RegistrationConfig | None = None,
                  multi_config: MultiConfig | None = None) -> MultiRegistrationResult:
    """Place every model in models[0]'s frame. cameras: None or a list with, per model, its cameras
    (list[Camera]) or None (viewpoints chosen from the geometry)."""
    from ..registration.retrieval import rank_pairs

    config = config or RegistrationConfig()
    mc = multi_config or MultiConfig()
    mode = joint_mode(mc)
    n = len(models)
    cameras = checked_cameras(models, cameras)
    # as register() does: unusable Gaussians dropped (counted), large models estimated on their most
    # visible Gaussians; the transforms found apply to (and fuse) the models as passed
    checked = [_for_estimation(m, f"model {k}", config) for k, m in enumerate(models)]
    models = [c[0] for c in checked]
    input_info = [c[1] for c in checked]
    timings: dict = {}

    t0 = time.perf_counter()
    _log(config, f"rendering the views of {n} models")
    prepared: list[tuple[list[Camera], list]] = [prepare_views(m, c, config) for m, c in zip(models, cameras)]
    bounds = [robust_bounds(m) for m in models]
    centres = [b[0].numpy() for b in bounds]
    extents = [b[1] for b in bounds]
    timings["views"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _log(config, f"overlap discovery over {n * (n - 1) // 2} model pairs ({config.retrieval})")
    ranked: dict[tuple[int, int], list] = {}
    candidates = []
    for i in range(n):
        for j in range(i + 1, n):
            pairs = rank_pairs(prepared[i][1], prepared[j][1], backend=config.retrieval, top_k=config.top_k,
                               **config.retrieval_options)
            ranked[(i, j)] = pairs
            candidates.append({"i": i, "j": j, "score": float(pairs[0].score) if pairs else 0.0,
                               "top_scores": [float(p.score) for p in pairs], "registered": False})
    timings["discovery"] = time.perf_counter() - t0

    chosen = _promising(candidates, config.retrieval, mc, n)
    _log(config, "promising pairs: " + (", ".join(f"{c['i']}-{c['j']} ({c['score']:.0f})" for c in chosen) or "none"))
    t0 = time.perf_counter()
    edges, pose_edges, pair_results = [], [], {}
    for c in chosen:
        i, j = c["i"], c["j"]
        c["registered"] = True
        _log(config, f"registering model {j} into model {i}")
        pre = {"cams_a": prepared[i][0], "views_a": prepared[i][1], "cams_b": prepared[j][0],
               "views_b": prepared[j][1], "pairs": ranked[(i, j)]}
        r = register(models[i], models[j], config=config, precomputed=pre)
        pair_results[(i, j)] = r
        edges.append(_edge_summary(i, j, r))
        _log(config, f"  {j} -> {i}: {'ok' if r.success else 'failed'}, confidence {r.confidence:.2f} ({r.reason})")
        edges[-1]["weight"] = edge_weight(edges[-1])
        if r.success and r.transform is not None:
            pose_edges.append(PoseEdge(i, j, r.transform.detach(), edges[-1]["weight"], {"edge": len(edges) - 1}))
    timings["pairs"] = time.perf_counter() - t0
    timings["n_pairs_registered"] = len(chosen)

    joint_records = None
    t0 = time.perf_counter()
    sol, dropped = solve_consistent(n, pose_edges, centres, extents, mc)
    timings["pose_graph"] = time.perf_counter() - t0
    if mode == "photometric" and sol.loop_closure()["n_loops"]:
        t0 = time.perf_counter()
        _log(config, f"photometric objective over the overlaps of {len(pose_edges)} pairs")
        ph_edges, recs = photometric_edges(models, [p[0] for p in prepared], pose_edges, extents, config,
                                           log=lambda m: _log(config, m))
        # like for like: the refitted edges under the same scalar weights as the registered ones
        plain = [PoseEdge(e.i, e.j, e.transform, e.confidence, e.info) for e in ph_edges]
        before, after = inconsistency(sol, mc), inconsistency(solve_consistent(n, plain, centres, extents, mc)[0], mc)
        joint_records = {"edges": recs, "inconsistency_registered": before, "inconsistency_photometric": after,
                         "used": after is not None and before is not None and after < before}
        if joint_records["used"]:
            joint_records["information_scale"] = scale_information(ph_edges, extents, mc)
            sol, dropped = solve_consistent(n, ph_edges, centres, extents, mc)
            for pe in ph_edges:
                edges[pe.info["edge"]]["photometric_transform"] = pe.transform.to_dict()["matrix"]
        _log(config, f"photometric edges {'used' if joint_records['used'] else 'not used'}: loop inconsistency "
                     f"{before} registered, {after} photometric")
        timings["joint_photometric"] = time.perf_counter() - t0
    elif mode == "photometric":
        joint_records = {"used": False, "skipped": "no loop in the graph: nothing tells which edges are better"}
    for pe in dropped:
        edges[pe.info["edge"]]["dropped"] = "inconsistent with the other edges after global optimisation"
        _log(config, f"dropped edge {pe.i}-{pe.j}: inconsistent with the others")
    pose_edges = sol.edges
    timings["total"] = sum(v for k, v in timings.items() if k != "n_pairs_registered")

    transforms = sol.poses
    if mode == "gauss-seidel":
        from .joint import joint_refine

        t0 = time.perf_counter()
        nbrs: dict[int, list[int]] = {}
        for e in sol.edges:
            nbrs.setdefault(e.i, []).append(e.j)
            nbrs.setdefault(e.j, []).append(e.i)
        transforms, joint_records = joint_refine(models, sol.poses, nbrs, [p[0] for p in prepared], config,
                                                 sweeps=mc.joint_sweeps, log=lambda m: _log(config, m))
        timings["joint_refine"] = time.perf_counter() - t0
        timings["total"] += timings["joint_refine"]
    for pe, et, eg in zip(pose_edges, sol.errors_tree, sol.errors_global):
        e = edges[pe.info["edge"]]
        e["in_spanning_tree"] = any(sol.edges[k] is pe for k in sol.tree_edges)
        e["residual_tree"] = et
        e["residual_global"] = eg
    reasons = {}
    for k in sol.left_out:
        tried = [e for e in edges if k in (e["i"], e["j"])]
        if not tried:
            reasons[k] = "no overlap found with any other model (retrieval found no matching views)"
        elif not any(e["success"] for e in tried):
            reasons[k] = "every registration with it failed: " + "; ".join(
                f"with model {e['j'] if e['i'] == k else e['i']}: {e['reason']}" for e in tried)
        else:
            reasons[k] = "registered only to models that are not connected to the first model"
    return MultiRegistrationResult(transforms=transforms, tree_transforms=sol.tree_poses, candidates=candidates,
                                   edges=edges, graph=sol, timings=timings, reasons=reasons, pair_results=pair_results,
                                   joint=joint_records, graph_transforms=sol.poses, inputs=input_info)


def solve_consistent(n: int, pose_edges: list[PoseEdge], centres, extents, mc: MultiConfig | None = None
                     ) -> tuple[PoseGraphSolution, list[PoseEdge]]:
    """solve_pose_graph, dropping the edge that disagrees most with the optimised poses (beyond
    mc.max_edge_*) and solving again until every remaining edge agrees. Returns (solution, dropped)."""
    mc = mc or MultiConfig()
    dropped: list[PoseEdge] = []
    while True:
        sol = solve_pose_graph(n, pose_edges, centres, extents, optimize=mc.optimize, sigmas=tuple(mc.sigmas),
                               huber=mc.huber)
        bad = _worst_inconsistent(sol, mc)
        if bad is None:
            return sol, dropped
        dropped.append(pose_edges[bad])
        pose_edges = [e for k, e in enumerate(pose_edges) if k != bad]


def _worst_inconsistent(sol: PoseGraphSolution, mc: MultiConfig) -> int | None:
    worst, worst_k = 1.0, None
    for k, (e, err) in enumerate(zip(sol.edges, sol.errors_global)):
        if not (e.i in sol.component and e.j in sol.component):
            continue
        ratio = max(err["rotation_deg"] / mc.max_edge_rotation_deg, err["scale_rel"] / mc.max_edge_scale,
                    err["translation_frac"] / mc.max_edge_translation)
        if ratio > worst:
            worst, worst_k = ratio, k
    return worst_k
