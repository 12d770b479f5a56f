"""Registration on real trained models it was not tuned on: success, accuracy, false successes, calibration.

    python benchmarks/wild.py                          # everything below, resumable (finished cases are kept)
    python benchmarks/wild.py --kinds wild --seeds 3   # a part of it
    python benchmarks/wild.py --report-only            # rewrite wild.md from wild.json

Pairs (photoreg/eval/pairs.py): two parts of one model cut by a random plane, sharing `overlap` of each
part's Gaussians (0.15 / 0.3 / 0.5), each part perturbed independently (30 % of its Gaussians dropped,
position noise 0.4 % of the extent, log-scale noise 0.1, opacity-logit noise 0.2, SH-DC noise 0.03: no
Gaussian is an exact copy of the other part's), the second moved by a random Sim(3) (scale log-uniform in
0.2-5, uniform rotation, translation ~ extent). Sources:
  wild     the two real Brush-trained objects in ../shared/data/wild (no cameras)
  demo     the procedural room: its two camera trajectories' partial models (overlap = IoU of the
           visible sets, make_trajectories), with and without cameras
  trained  models trained here with `photoreg train` on photo subsets of ../shared/data captures
           (benchmarks/paper_table.py's splits and cache): A and B trained independently, on photo
           sets sharing images in the overlap ("shared") and on disjoint ones ("disjoint"), with and
           without cameras
  lowtex   the procedural room with its texture removed (every surface one colour, smoothly shaded:
           low_texture), two partial models of ~100k Gaussians each as the demo makes them, with and
           without cameras (overlaps >= 0.3)
  sectors  three sectors of a wild model (azimuth about a random axis, neighbours sharing 30 % of a
           sector's range), each perturbed as the pairs are, sectors 1 and 2 under their own random
           Sim(3), registered together by register_many without cameras; the row's errors are the
           worse of the two moved sectors (each within the bounds for a success)
  ablation the wild pairs with part of the perturbation switched off (--ablations: no_jitter, jitter_only,
           none; ABLATIONS), to see which part limits the accuracy; left out of the calibration and
           generator tables
Negatives: parts of two different models; two disjoint parts of one model (a gap of 20 % between the
cuts); a part against its own mirror image (moved by a random Sim(3)).
Decoys: a wild, demo or trained pair registered with every hypothesis within 10 deg / 10 % of the truth
taken away before the verifier ranks them (without_truth): what register() reports when its generators
miss, as they do on fox without cameras; any reported success is a false success (seeds 0-4 of the wild
and demo pairs, the trained pairs at seed 0).

Tuning and hold-out: parameters (confidence terms, verifier tolerances, viewpoint scores) were chosen on
the "tune" split only (leica seeds 0-4, demo seeds 0-2; leica seeds from 10, which the default run does not
make, are tuning cases too: wild_extra_decoys.md); everything else is "holdout" (yashica, leica seeds
5-9, demo seeds 3-4, the trained, lowtex and sectors cases). Both are reported; wild.md says which hold-out rows had been
seen before a choice was made.
A registration counts as a success when photoreg reports success and it is within 2 deg / 2 % / 2 % of
the truth (a reported success outside that is a *wrong success*); on a negative any reported success
is a false success.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # notes.py, when this file is imported by path
import photoreg  # noqa: E402,F401
import numpy as np  # noqa: E402
import torch  # noqa: E402

from photoreg.eval.pairs import (correspondence_floor, errors, make_pair, mirrored, perturb, Perturbation,  # noqa: E402
                                 random_sim3, robust_extent)
from photoreg.geometry.sim3 import Sim3  # noqa: E402
from photoreg.geometry.transform import transform_model  # noqa: E402
from photoreg.io import load_model  # noqa: E402
from photoreg.io.safe import atomic_write_text  # noqa: E402
from photoreg.registration.pipeline import GENERATORS  # noqa: E402
from notes import write_keeping_notes  # noqa: E402

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"
WILD = {"leica": "wild/leica_sofort_top8192/leica-sofort-top8192.ply",
        "yashica": "wild/yashica_t4_top8192/yashica-t4-top8192.ply"}
OK = (2.0, 2.0, 2.0)  # deg, %, %: a success
_NOTHING = {f.name: 0.0 for f in dataclasses.fields(Perturbation)}  # every part of the perturbation off
ABLATIONS = {"no_jitter": dict(jitter=0.0), "jitter_only": {**_NOTHING, "jitter": Perturbation.jitter},
             "none": _NOTHING}
TIGHT = (0.5, 0.5, 0.5)  # the calibration's "correct"


def split_of(source: str, seed: int, kind: str = "wild") -> str:
    if kind in ("sectors", "lowtex"):  # added after every choice was made: hold-out only
        return "holdout"
    if source == "leica" and (seed < 5 or seed >= 10):  # seeds 10 on: tuning cases outside the default run
        return "tune"
    if source == "demo" and seed < 3:
        return "tune"
    return "holdout"


# ------------------------------------------------------------------------------------------------
# cases
# ------------------------------------------------------------------------------------------------
def cameras_for_part(cams, means_part, means_other):
    """The cameras that see more of this part than of the other (by frustum-visible Gaussians)."""
    from photoreg.rendering.projection import frustum_cull

    out = []
    for c in cams:
        na = int(frustum_cull(means_part, c, 1e-3).numel())
        nb = int(frustum_cull(means_other, c, 1e-3).numel())
        if na >= nb and na > 0:
            out.append(c)
    return out


def wild_pair(source, overlap, seed, perturbation: Perturbation | None = None):
    return make_pair(load_model(DATA / WILD[source]), overlap, seed, perturbation=perturbation)


def wild_case(source, overlap, seed, perturbation: Perturbation | None = None):
    p = wild_pair(source, overlap, seed, perturbation)
    return p.a, p.b, None, None, p.truth


def case_pair(case: dict):
    """The Pair of a wild or ablation case (the ablation's perturbation by name)."""
    pert = Perturbation(**ABLATIONS[case["pairing"]]) if case["kind"] == "ablation" else None
    return wild_pair(case["source"], case["overlap"], case["seed"], pert)


def floor_errors(p) -> dict:
    """Errors of pairs.correspondence_floor on a pair: what an estimator that knew which Gaussians
    correspond would get, i.e. what the perturbation leaves open."""
    return errors(correspondence_floor(p), p.truth, p.b.means, robust_extent(p.a.means))


def add_floors(rows) -> int:
    """Fill in floor_errors where a row lacks it (rows run before it was recorded); returns how many."""
    n = 0
    for r in rows:
        if "floor_errors" not in r and r["kind"] in ("wild", "ablation"):
            r["floor_errors"] = floor_errors(case_pair(r))
            n += 1
    return n


def demo_case(overlap, seed, cameras: bool):
    from photoreg.demo.run import make_demo_pair

    d = make_demo_pair(overlap, seed, n_gaussians=40_000)
    return d["model_a"], d["model_b"], d["cams_a"] if cameras else None, d["cams_b"] if cameras else None, d["truth"]


LOWTEX_GAUSSIANS = 440_000  # the room's size for the low-texture pairs: ~100k Gaussians per part


def low_texture(scene, meta):
    """The demo room with its texture removed: every surface one colour (its mean colour), shaded by
    a smooth brightening with height (soft light on smooth, untextured objects); the small
    view-dependent SH terms averaged per surface too, so no Gaussian-level speckle is left."""
    from photoreg.demo.scene import C0

    sh = scene.sh.detach().clone()
    labels = meta["labels"]
    for k in labels.unique():
        m = labels == k
        sh[m] = sh[m].mean(0)
    rgb = (C0 * sh[:, 0] + 0.5) * (0.85 + 0.05 * scene.means[:, 2:3].clamp(0, 3))
    sh[:, 0] = (rgb.clamp(0, 1) - 0.5) / C0
    return scene.replace(sh=sh)


def lowtex_case(overlap, seed, cameras: bool):
    """Two partial models of the untextured room (make_demo_pair's construction), ~100k Gaussians each."""
    from photoreg.demo.run import make_demo_pair

    d = make_demo_pair(overlap, seed, n_gaussians=LOWTEX_GAUSSIANS, recolour=low_texture)
    return d["model_a"], d["model_b"], d["cams_a"] if cameras else None, d["cams_b"] if cameras else None, d["truth"]


SECTOR_SHARE = 0.3  # of each sector's azimuth range shared with each neighbour


def sectors_case(source, seed, n: int = 3):
    """n sectors of a wild model by azimuth about a random axis through its centre, neighbours sharing
    SECTOR_SHARE of a sector's range, each perturbed as the pairs are, every sector but the first moved
    by its own random Sim(3). Returns (models, truths): truths[k] maps sector k into sector 0's frame."""
    m = load_model(DATA / WILD[source])
    rng = np.random.default_rng(2000 + seed)
    ext = robust_extent(m.means)
    p = m.means.detach().double().numpy()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    u = np.cross(axis, rng.normal(size=3))
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    q = p - np.median(p, axis=0)
    az = np.degrees(np.arctan2(q @ v, q @ u)) % 360.0
    width = 360.0 / n / (1 - SECTOR_SHARE)  # sector width W with 2 * margin = SECTOR_SHARE * W
    margin = (width - 360.0 / n) / 2
    models, truths = [], []
    for k in range(n):
        lo = k * 360.0 / n - margin
        d = (az - lo) % 360.0
        part = perturb(m.subset(torch.as_tensor(np.flatnonzero(d <= width))), rng, ext, Perturbation())
        if k == 0:
            models.append(part.detach())
            truths.append(None)
            continue
        G = random_sim3(rng, ext)  # sector 0's frame -> sector k's own frame
        models.append(transform_model(part, G).detach())
        truths.append(G.inverse())
    return models, truths


def run_sectors(case: dict, config) -> dict:
    from photoreg.multi.graph import register_many

    models, truths = sectors_case(case["source"], case["seed"])
    t0 = time.perf_counter()
    r = register_many(models, None, config)
    seconds = time.perf_counter() - t0
    ext = robust_extent(models[0].means)
    per = [errors(r.transforms[k], truths[k], models[k].means, ext) for k in range(1, len(models))]
    worst = {key: max(e[key] for e in per) for key in per[0]}
    conf = [float(e.get("confidence", 0.0)) for e in r.edges if e.get("success")]
    return {**case, "reported_success": bool(r.success), "confidence": min(conf) if r.success and conf else 0.0,
            "reason": "ok" if r.success else f"left out: {r.reasons}", "seconds": seconds, "evidence": {},
            "timings": r.timings, "n_gaussians": [len(m) for m in models], "hypotheses": [],
            "errors": worst, "model_errors": per, "edges": [{k: e[k] for k in ("i", "j", "success", "confidence")
                                                              if k in e} for e in r.edges]}


def trained_models(scene: str, kind: str, overlap_level: str):
    """A and B trained independently on photo subsets (paper_table's splits and cache)."""
    sys.path.insert(0, str(HERE))
    import paper_table as pt

    params = pt.REAL[scene]
    data = pt.scene_data(scene, params["width"])
    splits = pt.make_splits(data.cameras)
    ia, ib = splits["A"], splits[f"B_{overlap_level}"]
    if kind == "disjoint":
        ib = [i for i in ib if i not in set(ia)]
    a, _ = pt.trained_model(scene, "A", ia, params, log=lambda *x: print(*x, file=sys.stderr))
    b, _ = pt.trained_model(scene, f"B_{overlap_level}_{kind}" if kind == "disjoint" else f"B_{overlap_level}",
                            ib, params, log=lambda *x: print(*x, file=sys.stderr))
    cams = data.cameras
    return a, b, [cams[i] for i in ia], [cams[i] for i in ib]


def trained_case(scene, kind, level, seed, cameras: bool):
    a, b, ca, cb = trained_models(scene, kind, level)
    rng = np.random.default_rng(seed)
    G = random_sim3(rng, robust_extent(a.means))  # A's frame -> B's own frame
    b_moved = transform_model(b, G)
    cb_moved = [G.apply_to_camera(c) for c in cb]
    return a, b_moved, ca if cameras else None, cb_moved if cameras else None, G.inverse()


def negative_case(kind, source, seed):
    rng = np.random.default_rng(1000 + seed)
    if kind == "different":
        other = "yashica" if source == "leica" else "leica"
        a = make_pair(load_model(DATA / WILD[source]), 0.5, seed).a
        b = make_pair(load_model(DATA / WILD[other]), 0.5, seed + 1).b
        return a, b
    m = load_model(DATA / WILD[source]) if source in WILD else None
    if kind == "disjoint":
        d = rng.normal(size=3)
        proj = m.means.double().numpy() @ (d / np.linalg.norm(d))
        q4, q6 = np.quantile(proj, [0.4, 0.6])
        ext = robust_extent(m.means)
        a = perturb(m.subset(torch.as_tensor(np.flatnonzero(proj <= q4))), rng, ext, Perturbation())
        b = perturb(m.subset(torch.as_tensor(np.flatnonzero(proj >= q6))), rng, ext, Perturbation())
        return a, transform_model(b, random_sim3(rng, ext))
    if kind == "mirror":
        p = make_pair(m, 0.5, seed)
        return p.a, transform_model(mirrored(p.a), random_sim3(rng, robust_extent(m.means)))
    raise ValueError(kind)


@contextlib.contextmanager
def without_truth(truth: Sim3, extent: float, deg: float = 10.0, pct: float = 10.0):
    """register() as if its generators had missed: every hypothesis within deg / pct (rotation, scale) of
    the truth is taken away before the verifier ranks them. Yields [how many were taken away]."""
    import photoreg.registration.pipeline as pipeline

    ranked, taken = pipeline.rank_hypotheses, [0]

    def rank_without_truth(model_a, model_b, hypotheses, *args, **kw):
        keep = []
        for h in hypotheses:
            e = errors(h.transform, truth, model_b.means, extent)
            if e["rot_deg"] < deg and e["scale_pct"] < pct:
                taken[0] += 1
            else:
                keep.append(h)
        return ranked(model_a, model_b, keep, *args, **kw)

    pipeline.rank_hypotheses = rank_without_truth
    try:
        yield taken
    finally:
        pipeline.rank_hypotheses = ranked


def build_cases(args) -> list[dict]:
    cases = []
    seeds = range(args.seeds)
    overlaps = [float(x) for x in args.overlaps.split(",")]
    kinds = args.kinds.split(",")
    if "wild" in kinds:
        for source in args.wild_sources.split(","):
            for ov in overlaps:
                for seed in seeds:
                    cases.append(dict(kind="wild", source=source, overlap=ov, seed=seed, cameras=False))
    if "ablation" in kinds:
        for name in args.ablations.split(","):
            if name not in ABLATIONS:
                raise SystemExit(f"unknown ablation {name!r}: one of {', '.join(ABLATIONS)}")
            for source in WILD:
                for ov in overlaps:
                    for seed in seeds:
                        cases.append(dict(kind="ablation", source=source, overlap=ov, pairing=name, seed=seed,
                                          cameras=False))
    if "demo" in kinds:
        for ov in overlaps:
            for seed in range(min(args.seeds, 3) + args.demo_holdout):
                for cams in (True, False):
                    cases.append(dict(kind="demo", source="demo", overlap=ov, seed=seed, cameras=cams))
    if "lowtex" in kinds:
        for ov in [o for o in overlaps if o >= 0.3]:
            for seed in range(args.lowtex_seeds):
                for cams in (True, False):
                    cases.append(dict(kind="lowtex", source="lowtex", overlap=ov, seed=seed, cameras=cams))
    if "sectors" in kinds:
        for source in WILD:
            for seed in range(args.sector_seeds):
                cases.append(dict(kind="sectors", source=source, overlap=SECTOR_SHARE, seed=seed, cameras=False))
    if "trained" in kinds:
        for scene in args.trained_scenes.split(","):
            for kind in ("shared", "disjoint"):
                # disjoint: B's photos minus A's; both levels give the same set (B starts inside A's range)
                for level in (("moderate", "low") if kind == "shared" else ("moderate",)):
                    for cams in (True, False):
                        cases.append(dict(kind="trained", source=scene, overlap=level, pairing=kind, seed=0,
                                          cameras=cams))
    decoy_of = args.decoy_of.split(",")
    if "decoy" in kinds and "wild" in decoy_of:
        lo, _, hi = args.wild_decoy_seeds.partition("-")
        for source in args.wild_sources.split(","):
            for ov in overlaps:
                for seed in range(int(lo), int(hi or lo) + 1) if args.wild_decoy_seeds else range(min(args.seeds, 5)):
                    cases.append(dict(kind="decoy", of="wild", source=source, overlap=ov, seed=seed, cameras=False))
    if "decoy" in kinds and "demo" in decoy_of:
        for ov in [o for o in overlaps if o >= 0.3]:
            for seed in range(min(args.seeds, 3) + args.demo_holdout):
                for cams in (True, False):
                    cases.append(dict(kind="decoy", of="demo", source="demo", overlap=ov, seed=seed, cameras=cams))
    if "decoy" in kinds and "trained" in decoy_of:
        for scene in args.trained_scenes.split(","):
            for kind, level in (("shared", "moderate"), ("shared", "low"), ("disjoint", "moderate")):
                for cams in (True, False):
                    cases.append(dict(kind="decoy", of="trained", source=scene, overlap=level, pairing=kind, seed=0,
                                      cameras=cams))
    if "negative" in kinds:
        for source in WILD:
            for neg in ("different", "disjoint", "mirror"):
                for seed in range(max(1, args.seeds // 2)):
                    cases.append(dict(kind="negative", source=source, negative=neg, seed=seed, cameras=False))
    for c in cases:
        c["split"] = split_of(c["source"], c["seed"], c.get("of", c["kind"]))
        c["id"] = "/".join(str(c[k]) for k in ("kind", "of", "source", "overlap", "pairing", "negative", "seed", "cameras")
                           if k in c)
    return cases


def _sim3_of(d: dict) -> Sim3:
    """A stored transform (registration.json's schema), without from_matrix's checks: a generator's
    hypothesis may have an extreme scale (its determinant underflows) and still be reported."""
    M = torch.as_tensor(d["matrix"], dtype=torch.float64)
    s = torch.tensor(float(d["scale"]), dtype=torch.float64)
    return Sim3(s, M[:3, :3] / s, M[:3, 3])


def overlap_evidence(a, b, ca, cb, r, config) -> dict:
    """The answer and its best different runner-up verified at the views of their overlap
    (verify.verify_on_overlap), at the viewpoints register() used: recorded so that a confidence
    term built on it can be rescored on every row (not used by the confidence: wild.md)."""
    from photoreg.registration.pipeline import _cameras_for
    from photoreg.registration.verify import first_different, verify_on_overlap
    from photoreg.registration.views import robust_bounds

    ext = robust_bounds(a)[1]
    cams_a, cams_b = _cameras_for(a, ca, config, "A")[0], _cameras_for(b, cb, config, "B")[0]
    kw = dict(extent=ext, width=config.verify_width, n_views=config.verify_views, backend=config.backend,
              near=1e-3 * ext)
    hyps = [_sim3_of(h["transform"]) for h in r.stages["hypotheses"]]
    k = first_different(hyps[0], hyps[1:], b.means, ext)
    runner = verify_on_overlap(a, b, hyps[1 + k], cams_a, cams_b, **kw).surface_agreement if k is not None else 0.0
    return {"overlap_agreement": float(verify_on_overlap(a, b, r.transform, cams_a, cams_b, **kw).surface_agreement),
            "overlap_runner_up": float(runner)}


def run_case(case: dict, config) -> dict:
    from photoreg.registration.pipeline import register

    if case["kind"] == "sectors":
        return run_sectors(case, config)
    kind = case.get("of", case["kind"])  # a decoy is its pair's case, registered without_truth
    pair = None
    if kind in ("wild", "ablation"):
        pair = case_pair(case)
        a, b, ca, cb, truth = pair.a, pair.b, None, None, pair.truth
    elif kind == "lowtex":
        a, b, ca, cb, truth = lowtex_case(case["overlap"], case["seed"], case["cameras"])
    elif kind == "demo":
        a, b, ca, cb, truth = demo_case(case["overlap"], case["seed"], case["cameras"])
    elif kind == "trained":
        a, b, ca, cb, truth = trained_case(case["source"], case["pairing"], case["overlap"], case["seed"],
                                           case["cameras"])
    else:
        (a, b), ca, cb, truth = negative_case(case["negative"], case["source"], case["seed"]), None, None, None
    decoy = case["kind"] == "decoy"
    t0 = time.perf_counter()
    with without_truth(truth, robust_extent(a.means)) if decoy else contextlib.nullcontext() as taken:
        r = register(a, b, ca, cb, config=config)
    seconds = time.perf_counter() - t0
    out = {**case, "reported_success": bool(r.success), "confidence": float(r.confidence), "reason": r.reason,
           "seconds": seconds, "evidence": r.evidence, "timings": r.timings,
           "n_gaussians": [len(a), len(b)], **({"taken_away": taken[0]} if decoy else {})}
    hyps = r.stages.get("hypotheses", [])
    out["hypotheses"] = [{"source": h["source"], "score": h["score"], "verified": h["verified"]["score"],
                          "geometric": h["verified"].get("geometric"),
                          "transform": {k: h["transform"][k] for k in ("matrix", "scale")}}
                         for h in hyps]
    if r.transform is not None:
        out["evidence"].update(overlap_evidence(a, b, ca, cb, r, config))
    if truth is not None:
        ext = robust_extent(a.means)
        out["errors"] = errors(r.transform, truth, b.means, ext)
        out["hypothesis_errors"] = [errors(_sim3_of(h["transform"]), truth, b.means, ext) for h in hyps]
    if pair is not None:
        out["floor_errors"] = floor_errors(pair)
    return out


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------
def _within(e, lim):
    return e is not None and e["rot_deg"] <= lim[0] and e["trans_pct"] <= lim[1] and e["scale_pct"] <= lim[2]


def _pct(v, q):
    return float(np.percentile(v, q)) if len(v) else math.nan


def summarise(rows):
    groups = {}
    for r in rows:
        if r["kind"] in ("negative", "decoy"):
            continue
        key = (r["split"], r["kind"] + ("/" + r["pairing"] if "pairing" in r else ""), str(r["overlap"]),
               "cameras" if r["cameras"] else "no cameras")
        groups.setdefault(key, []).append(r)
    lines = ["| split | kind | overlap | cameras | n | success | wrong success | median rot deg | p90 rot deg | "
             "p90 trans % | p90 scale % | within 0.3 deg/0.5 %/0.5 % | median time s | "
             "floor: median / p90 rot deg |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups):
        g = groups[key]
        ok = [r for r in g if r["reported_success"] and _within(r["errors"], OK)]
        wrong = [r for r in g if r["reported_success"] and not _within(r["errors"], OK)]
        rot = [r["errors"]["rot_deg"] for r in ok]
        tr = [r["errors"]["trans_pct"] for r in ok]
        sc = [r["errors"]["scale_pct"] for r in ok]
        tight = [r for r in ok if _within(r["errors"], (0.3, 0.5, 0.5))]
        floor = [r["floor_errors"]["rot_deg"] for r in g if r.get("floor_errors")]  # every case, not only successes
        floor_cell = f"{_pct(floor, 50):.3f} / {_pct(floor, 90):.3f}" if floor else "-"
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {len(g)} | {len(ok)}/{len(g)} | {len(wrong)} | "
                     f"{_pct(rot, 50):.3f} | {_pct(rot, 90):.3f} | {_pct(tr, 90):.3f} | {_pct(sc, 90):.3f} | "
                     f"{len(tight)}/{len(g)} | {_pct([r['seconds'] for r in g], 50):.1f} | {floor_cell} |")
    return lines


def negatives(rows):
    lines = ["| split | source | negative | n | false successes | max confidence |", "|---|---|---|---|---|---|"]
    groups = {}
    for r in rows:
        if r["kind"] == "negative":
            groups.setdefault((r["split"], r["source"], r["negative"]), []).append(r)
        elif r["kind"] == "decoy":  # the answer is wrong by construction
            groups.setdefault((r["split"], r["source"], f"decoy ({r['of']}{', cameras' if r['cameras'] else ''})"),
                              []).append(r)
    for key in sorted(groups):
        g = groups[key]
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(g)} | {sum(r['reported_success'] for r in g)} | "
                     f"{max(r['confidence'] for r in g):.3f} |")
    return lines


def calibration(rows):
    bins = [0.0, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01]
    lines = ["| confidence | n | within 0.5 deg / 0.5 % / 0.5 % | within 2 deg / 2 % / 2 % | negatives and decoys |",
             "|---|---|---|---|---|"]
    for lo, hi in zip(bins[:-1], bins[1:]):
        # the benchmark's pairs only
        g = [r for r in rows if lo <= r["confidence"] < hi and r["kind"] not in ("sectors", "ablation")]
        pos = [r for r in g if r["kind"] not in ("negative", "decoy")]
        tight = sum(_within(r["errors"], TIGHT) for r in pos)
        loose = sum(_within(r["errors"], OK) for r in pos)
        frac = (lambda k: f"{k}/{len(pos)} ({100 * k / len(pos):.0f} %)" if pos else "-")
        lines.append(f"| [{lo:.2f}, {min(hi, 1):.2f}) | {len(g)} | {frac(tight)} | {frac(loose)} | "
                     f"{len(g) - len(pos)} |")
    return lines


SOURCES = (*GENERATORS, "depth_ratio")  # hypothesis sources: the generators and register()'s depth-ratio rival


def generators(rows):
    """Which generator's hypothesis won, and how often each generator had a hypothesis within 2 deg / 2 %."""
    lines = ["| kind | n | best from keypoints | best from features3d | best from axes | best from the depth ratio | "
             "keypoints had a good one | features3d had a good one | axes had a good one | "
             "the depth ratio had a good one |", "|---|---|---|---|---|---|---|---|---|---|"]
    groups = {}
    for r in rows:
        if r["kind"] not in ("negative", "sectors", "ablation", "decoy"):
            groups.setdefault(r["kind"] + ("" if not r["cameras"] else " (cameras)"), []).append(r)
    for key in sorted(groups):
        g = groups[key]
        best = {s: sum(1 for r in g if r["evidence"].get("hypothesis") == s) for s in SOURCES}
        good = {s: sum(1 for r in g if any(h["source"] == s and _within(e, OK)
                                           for h, e in zip(r["hypotheses"], r.get("hypothesis_errors", []))))
                for s in SOURCES}
        lines.append(f"| {key} | {len(g)} | " + " | ".join(str(best[s]) for s in best) + " | "
                     + " | ".join(str(good[s]) for s in good) + " |")
    return lines


def rescore(rows):
    """Confidence and success from each row's stored evidence with the current confidence terms
    (pipeline.confidence_from: the transform does not depend on them, so this equals a rerun, except
    where a row's confidence moves into the chirality check's band without having had it: those are
    listed on stderr, to be rerun)."""
    from photoreg.registration.pipeline import RegistrationConfig, chance_level, confidence_from

    defaults = RegistrationConfig()
    thr = defaults.min_confidence
    for r in rows:
        if r.get("evidence") and "verify_final" in r["evidence"]:
            hyps = r.get("hypotheses", [])  # stored as register() ranked them, best first
            if hyps:  # the current chance level, from the stored scores and rotations
                r["evidence"]["verify_null"] = chance_level([h["verified"] for h in hyps],
                                                            [_sim3_of(h["transform"]).R for h in hyps])
            r["confidence"], weakest = confidence_from(r["evidence"])
            if (thr <= r["confidence"] < defaults.chirality_below and "mirror_ratio" not in r["evidence"]
                    and r["kind"] != "sectors"):
                print(f"[wild] rescored into the chirality band without its check, rerun: {r['id']}", file=sys.stderr)
            r["reported_success"] = r["confidence"] >= thr
            r["reason"] = "ok" if r["reported_success"] else f"low confidence {r['confidence']:.2f} ({weakest})"


def markdown(rows, machine) -> str:
    out = ["# Registration on real trained models (benchmarks/wild.py)", "",
           f"Machine: {machine}. Cases: {len(rows)}. Success: reported success and within 2 deg / 2 % / 2 % of "
           "the truth; errors over the successes. See the script's docstring for how pairs are made, and which "
           "cases were used to choose parameters (split 'tune'); which 'holdout' rows had been seen before "
           "a choice is stated below the tables. Floor (perturbed pairs only): the rotation error of Umeyama on "
           "the Gaussians both parts kept from the same source Gaussian (pairs.correspondence_floor), over every "
           "case of the row: what the perturbation leaves undetermined even to an estimator that knew the "
           "correspondences, which photoreg does not.", "",
           "## Positive pairs", ""] + summarise(rows) + ["", "## Negative pairs", ""] + negatives(rows) + \
          ["", "## Confidence calibration (every case)", ""] + calibration(rows) + \
          ["", "## Which generator found it", ""] + generators(rows) + [""]
    return "\n".join(out)


NOTES_MARK = "<!-- generated above by benchmarks/wild.py; the notes below are kept when it rewrites this file -->"


def machine_line() -> str:
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    return f"{cpu}, {os.cpu_count()} cores, {platform.python_version()}, torch {torch.__version__}"


def main(argv=None):
    from photoreg.registration.pipeline import RegistrationConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kinds", default="wild,demo,negative,trained,decoy")
    ap.add_argument("--seeds", type=int, default=10, help="seeds per source and overlap (tune: leica 0-4)")
    ap.add_argument("--demo-holdout", type=int, default=2, help="demo seeds after the 3 tuning ones")
    ap.add_argument("--overlaps", default="0.15,0.3,0.5")
    ap.add_argument("--lowtex-seeds", type=int, default=3, help="seeds of the low-texture room (overlaps >= 0.3)")
    ap.add_argument("--sector-seeds", type=int, default=3, help="seeds of the three-sector cases per wild source")
    ap.add_argument("--trained-scenes", default="snowmiku_plush,fox")
    ap.add_argument("--ablations", default=",".join(ABLATIONS), help="perturbations of the 'ablation' kind")
    ap.add_argument("--wild-sources", default=",".join(WILD), help="the wild models of the wild and decoy cases")
    ap.add_argument("--decoy-of", default="wild,demo,trained", help="which pairs get decoys")
    ap.add_argument("--wild-decoy-seeds", default="", metavar="FIRST-LAST",
                    help="seeds of the wild decoys (default: the first 5 of --seeds); leica seeds from 10 are tuning "
                         "cases outside the default run (wild_extra_decoys.md: 10-29)")
    ap.add_argument("--split", choices=("all", "tune", "holdout"), default="all")
    ap.add_argument("--out", default=str(HERE / "results" / "wild"))
    ap.add_argument("--fresh", action="store_true", help="rerun finished cases")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--merge", nargs="*", default=[], metavar="JSON",
                    help="add the rows of these result files (runs split across processes) before reporting")
    args = ap.parse_args(argv)
    unknown = [x for x in args.wild_sources.split(",") if x not in WILD]
    if unknown:
        ap.error(f"--wild-sources: unknown {', '.join(unknown)} (one of {', '.join(WILD)})")
    if args.wild_decoy_seeds and not all(x.isdigit() for x in args.wild_decoy_seeds.split("-", 1)):
        ap.error(f"--wild-decoy-seeds: {args.wild_decoy_seeds!r} is not FIRST-LAST (for example 10-29)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_suffix(".json")
    done = {} if args.fresh or not path.is_file() else {r["id"]: r for r in json.loads(path.read_text())["rows"]}
    for extra in args.merge:
        done.update({r["id"]: r for r in json.loads(Path(extra).read_text())["rows"]})
    machine = machine_line()
    if not args.report_only:
        cases = [c for c in build_cases(args) if args.split in ("all", c["split"])]
        for i, case in enumerate(cases):
            if case["id"] in done:
                continue
            print(f"[wild] {i + 1}/{len(cases)} {case['id']}", file=sys.stderr, flush=True)
            try:
                row = run_case(case, RegistrationConfig())
            except Exception as e:  # a crash is a result too: it is reported, not hidden
                row = {**case, "reported_success": False, "confidence": 0.0, "reason": f"crash: {e!r}",
                       "seconds": math.nan, "evidence": {}, "hypotheses": [], "errors": None}
            done[case["id"]] = row
            e = row.get("errors") or {}
            print(f"[wild]   success={row['reported_success']} conf={row['confidence']:.2f} "
                  f"rot={e.get('rot_deg', math.nan):.3f} scale%={e.get('scale_pct', math.nan):.3f} "
                  f"{row['seconds']:.0f}s {row['reason']}", file=sys.stderr, flush=True)
            atomic_write_text(path, json.dumps({"machine": machine, "rows": list(done.values())}, indent=1,
                                               default=float))
    rows = list(done.values())
    rescore(rows)
    if add_floors(rows) or args.merge:
        atomic_write_text(path, json.dumps({"machine": machine, "rows": rows}, indent=1, default=float))
    md = markdown(rows, machine)
    write_keeping_notes(out.with_suffix(".md"), md, NOTES_MARK)
    print(md)


if __name__ == "__main__":
    main()
