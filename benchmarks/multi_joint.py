"""Does a photometric refinement over all overlaps after the pose graph help? (registration/joint.py)

    python benchmarks/multi_joint.py [--rows ring:0,ring:1,chain:0] [--sweeps 1]

For each recorded run of benchmarks/results/multi.json: the demo data regenerated (deterministic),
the pose graph re-solved from the recorded pairwise registrations, then joint_refine() sweeps;
errors against the truth before and after -> benchmarks/results/multi_joint.md (+ .json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from photoreg.demo.multi import make_demo_models  # noqa: E402
from photoreg.eval.metrics import transform_errors  # noqa: E402
from photoreg.geometry.sim3 import Sim3  # noqa: E402
from photoreg.registration.joint import joint_refine  # noqa: E402
from photoreg.registration.multi import edge_weight, solve_consistent  # noqa: E402
from photoreg.registration.pipeline import RegistrationConfig  # noqa: E402
from photoreg.registration.posegraph import PoseEdge  # noqa: E402
from photoreg.registration.views import robust_bounds  # noqa: E402

RES = Path(__file__).resolve().parent / "results"


def worst(errs, key):
    return max(e[key] for e in errs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--input", default=str(RES / "multi.json"))
    ap.add_argument("--rows", default="ring:0,ring:1,ring:2,chain:0,chain:1,chain:2")
    ap.add_argument("--sweeps", type=int, default=1)
    ap.add_argument("--out", default=str(RES / "multi_joint"))
    args = ap.parse_args()
    rows = [r for r in json.loads(Path(args.input).read_text())["rows"] if r["kind"] == "accuracy"]
    want = [(w.split(":")[0], int(w.split(":")[1])) for w in args.rows.split(",")]
    out_rows = []
    jpath, mpath = Path(args.out + ".json"), Path(args.out + ".md")
    config = RegistrationConfig()
    for layout, seed in want:
        row = next((r for r in rows if r["layout"] == layout and r["seed"] == seed), None)
        if row is None:
            print(f"no recorded row {layout}:{seed}", flush=True)
            continue
        d = make_demo_models(row["n_models"], layout, seed, unrelated=row["unrelated"])
        n, extent = len(d["models"]), float(d["meta"]["extent"])
        b = [robust_bounds(m) for m in d["models"]]
        pe = [PoseEdge(e["i"], e["j"], Sim3.from_matrix(e["transform"]), edge_weight(e), {})
              for e in row["edges"] if e["success"]]
        sol, _ = solve_consistent(n, pe, [x[0].numpy() for x in b], [x[1] for x in b])
        nbrs: dict = {}
        for e in sol.edges:
            nbrs.setdefault(e.i, []).append(e.j)
            nbrs.setdefault(e.j, []).append(e.i)
        t0 = time.perf_counter()
        load0 = os.getloadavg()[0]
        poses, recs = joint_refine(d["models"], sol.poses, nbrs, d["cameras"], config, sweeps=args.sweeps,
                                   log=lambda m: print("  " + m, flush=True))
        wall = time.perf_counter() - t0
        related = [k for k in range(1, row["n_models"]) if sol.poses[k] is not None]
        before = [transform_errors(sol.poses[k], d["truths"][k], d["models"][k].means, extent) for k in related]
        after = [transform_errors(poses[k], d["truths"][k], d["models"][k].means, extent) for k in related]
        r = {"layout": layout, "seed": seed, "n_models": row["n_models"], "sweeps": args.sweeps, "wall_s": wall,
             "load": load0, "before": before, "after": after, "steps": recs}
        out_rows.append(r)
        print(f"{layout}:{seed} worst rot {worst(before, 'rotation_deg'):.3f} -> {worst(after, 'rotation_deg'):.3f}, "
              f"trans {100 * worst(before, 'translation_frac'):.3f} -> {100 * worst(after, 'translation_frac'):.3f} %, "
              f"scale {100 * worst(before, 'scale_rel'):.3f} -> {100 * worst(after, 'scale_rel'):.3f} % ({wall:.0f} s)",
              flush=True)
        jpath.write_text(json.dumps({"rows": out_rows}, indent=1, default=float))
        L = ["# Joint photometric refinement after the pose graph (registration/joint.py)", "",
             f"Command: `python benchmarks/multi_joint.py {' '.join(sys.argv[1:])}`; 2 shared CPU cores.", "",
             "Poses: the pose graph re-solved from the pairwise registrations recorded in multi.json; then "
             f"{args.sweeps} Gauss-Seidel sweep(s): each non-root model refined (refine(), default widths, "
             "iterations and depth weight) against all its placed neighbours at once, at up to 10 viewpoints "
             "where it overlaps them. Errors against the truth, worst over the placed models (model 0 excluded).", "",
             "| layout | seed | worst rotation (deg) graph -> joint | worst translation (%) | worst scale (%) | "
             "mean rotation (deg) | mean scale (%) | models refined / kept | wall (s) | load |",
             "|---|---|---|---|---|---|---|---|---|---|"]
        for q in out_rows:
            mean = lambda E, k: sum(e[k] for e in E) / len(E)  # noqa: E731
            kept = sum(s.get("accepted", False) for s in q["steps"])
            L.append(f"| {q['layout']} | {q['seed']} | {worst(q['before'], 'rotation_deg'):.3f} -> "
                     f"{worst(q['after'], 'rotation_deg'):.3f} | {100 * worst(q['before'], 'translation_frac'):.3f} -> "
                     f"{100 * worst(q['after'], 'translation_frac'):.3f} | {100 * worst(q['before'], 'scale_rel'):.3f} -> "
                     f"{100 * worst(q['after'], 'scale_rel'):.3f} | {mean(q['before'], 'rotation_deg'):.3f} -> "
                     f"{mean(q['after'], 'rotation_deg'):.3f} | {100 * mean(q['before'], 'scale_rel'):.3f} -> "
                     f"{100 * mean(q['after'], 'scale_rel'):.3f} | {len(q['steps'])} / {kept} | {q['wall_s']:.0f} | "
                     f"{q['load']:.1f} |")
        mpath.write_text("\n".join(L) + "\n")


if __name__ == "__main__":
    main()
