"""Viewpoint-free Sim(3) generators (registration.features3d, registration.axes) on pairs with a known truth.

    python benchmarks/hypotheses.py                 # wild pairs (../shared/data), room parts, axes; writes
                                                    # benchmarks/results/hypotheses.{md,json}
    python benchmarks/hypotheses.py --big           # + the 2 x 1M-Gaussian timing pair
    python benchmarks/hypotheses.py --only big --no-write

Wild pairs: eval.pairs.make_pair on the two real Brush models in ../shared/data/wild (8,192 Gaussians
each) at overlap 0.5 / 0.3 / 0.15, seeds 0-9, perturbed independently (the default Perturbation).
Parameters were chosen on leica seeds 0-4 and the room; leica 5-9 and yashica are the hold-out.
Success: a returned hypothesis within 2 deg / 2 % (translation at B's centroid over A's extent) / 2 %
(scale). Room parts: make_pair on the demo room (photoreg.demo.scene.make_room, 20k Gaussians) and
the demo's camera-visibility parts (make_demo_pair). Axes: make_pair at overlap 0.9 (both parts hold
nearly everything), where a principal-axes seed applies. Big: two 1M-Gaussian models tiled from the
leica model (independent jitter), B under a random Sim(3). Times: wall and process CPU seconds, on
a shared 2-core machine (wall moves with the load of other jobs; CPU is the steadier number).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from photoreg import load_model
from photoreg.eval.pairs import errors, make_pair, random_sim3, robust_extent
from photoreg.geometry.transform import transform_model
from photoreg.model import GaussianModel
from photoreg.registration.axes import principal_axes_hypotheses
from photoreg.registration.features3d import geometric_hypotheses

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "wild"
WILD = {"leica": DATA / "leica_sofort_top8192" / "leica-sofort-top8192.ply",
        "yashica": DATA / "yashica_t4_top8192" / "yashica-t4-top8192.ply"}
OUT = Path(__file__).resolve().parent / "results"


def ok(e):
    return e["rot_deg"] < 2 and e["trans_pct"] < 2 and e["scale_pct"] < 2


def run(fn, a, b, truth, ext, **tags):
    t0, c0 = time.perf_counter(), time.process_time()
    hs = fn(a, b)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    es = [errors(h.transform, truth, b.means, ext) for h in hs]
    row = dict(**tags, wall=wall, cpu=cpu, errs=es, scores=[h.score for h in hs], na=len(a), nb=len(b))
    print(tags, f"wall {wall:.1f} s cpu {cpu:.1f} s", [round(e["rot_deg"], 2) for e in es][:3],
          [round(h.score, 3) for h in hs][:3], flush=True)
    return row


def group_name(r):
    if r["set"] == "wild" and r["model"] == "leica":
        return "tuning: leica seeds 0-4" if r["seed"] < 5 else "hold-out: leica seeds 5-9"
    if r["set"] == "wild":
        return f"hold-out: {r['model']} seeds 0-9"
    return f"{r['set']}: {r['model']}"


def table(rows) -> str:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["generator"], group_name(r), r["ov"]), []).append(r)
    lines = ["| generator | set | overlap | pairs | success@1 | success@any | median rot/trans/scale | "
             "max rot/trans/scale | wall s med/max | CPU s med/max |", "|" + "---|" * 10]
    for (gen, name, ov), rs in groups.items():
        s1 = sum(bool(r["errs"]) and ok(r["errs"][0]) for r in rs)
        sa = sum(any(ok(e) for e in r["errs"]) for r in rs)
        E = np.array([[e["rot_deg"], e["trans_pct"], e["scale_pct"]] for r in rs
                      for e in [next((e for e in r["errs"] if ok(e)), None)] if e])
        med = "/".join(f"{v:.2f}" for v in np.median(E, 0)) if len(E) else "-"
        mx = "/".join(f"{v:.2f}" for v in E.max(0)) if len(E) else "-"
        w, c = np.array([r["wall"] for r in rs]), np.array([r["cpu"] for r in rs])
        lines.append(f"| {gen} | {name} | {ov} | {len(rs)} | {s1}/{len(rs)} | {sa}/{len(rs)} | {med} | {mx} | "
                     f"{np.median(w):.1f}/{w.max():.1f} | {np.median(c):.1f}/{c.max():.1f} |")
    fails = [f"{r['generator']} {r['model']} ov={r['ov']} seed={r['seed']}: rot "
             f"{[round(e['rot_deg'], 1) for e in r['errs']][:3]}, scores {[round(s, 3) for s in r['scores']][:3]}"
             for r in rows if not any(ok(e) for e in r["errs"])]
    return "\n".join(lines) + "\n\nErrors are of the first returned hypothesis within tolerance (one per pair, " \
        "successful pairs only).\n\nNo hypothesis within tolerance:\n" + "\n".join(f"- {f}" for f in fails or ["none"]) + "\n"


def tiled(m, seed, n):
    g = torch.Generator().manual_seed(seed)
    big = GaussianModel.concatenate([m] * (-(-n // len(m)))).subset(torch.arange(n))
    return big.replace(means=big.means + 0.013 * torch.randn(n, 3, generator=g),
                       sh=big.sh + 0.03 * torch.randn(big.sh.shape, generator=g))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=["wild", "room", "axes", "big"], action="append")
    ap.add_argument("--big", action="store_true", help="also time the 2 x 1M pair")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    parts = args.only or ["wild", "room", "axes"] + (["big"] if args.big else [])
    rows = []
    have = all(p.exists() for p in WILD.values())
    if "wild" in parts and have:
        for name, path in WILD.items():
            m = load_model(path)
            for ov in (0.5, 0.3, 0.15):
                for sd in range(args.seeds):
                    p = make_pair(m, ov, sd)
                    rows.append(run(geometric_hypotheses, p.a, p.b, p.truth, robust_extent(p.a.means),
                                    generator="features3d", set="wild", model=name, ov=ov, seed=sd))
    if "room" in parts:
        from photoreg.demo.run import make_demo_pair
        from photoreg.demo.scene import make_room

        room = make_room(seed=0, n_gaussians=20000)[0]
        for ov in (0.5, 0.3, 0.15):
            for sd in range(3):
                p = make_pair(room, ov, sd)
                rows.append(run(geometric_hypotheses, p.a, p.b, p.truth, robust_extent(p.a.means),
                                generator="features3d", set="room", model="make_pair cut", ov=ov, seed=sd))
        for ov in (0.5, 0.3):
            for sd in range(2):
                d = make_demo_pair(ov, sd, 20000, width=64)
                rows.append(run(geometric_hypotheses, d["model_a"], d["model_b"], d["truth"],
                                float(d["meta"]["extent"]), generator="features3d", set="room",
                                model="demo camera parts", ov=ov, seed=sd))
    if "axes" in parts and have:
        for name, path in WILD.items():
            m = load_model(path)
            for sd in range(args.seeds):
                p = make_pair(m, 0.9, sd)
                rows.append(run(principal_axes_hypotheses, p.a, p.b, p.truth, robust_extent(p.a.means),
                                generator="axes", set="wild", model=name, ov=0.9, seed=sd))
    if "big" in parts and have:
        m = load_model(WILD["leica"]).with_sh_degree(0)
        a, b0 = tiled(m, 1, 1_000_000), tiled(m, 2, 1_000_000)
        truth = random_sim3(np.random.default_rng(7), robust_extent(a.means))
        b = transform_model(b0, truth.inverse())
        ext = robust_extent(a.means)
        for gen, fn in (("features3d", geometric_hypotheses), ("axes", principal_axes_hypotheses)):
            rows.append(run(fn, a, b, truth, ext, generator=gen, set="big", model="2 x 1M tiled leica",
                            ov=1.0, seed=0))
    md = table(rows)
    print(md)
    if not args.no_write:
        OUT.mkdir(exist_ok=True)
        (OUT / "hypotheses.json").write_text(json.dumps(rows, indent=1))
        (OUT / "hypotheses.md").write_text("# Viewpoint-free Sim(3) hypotheses (benchmarks/hypotheses.py)\n\n"
                                           + (__doc__.split("\n\n", 2)[2]) + "\n" + md)


if __name__ == "__main__":
    main()
