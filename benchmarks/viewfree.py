"""Time of the view-free hypothesis generators (features3d, axes) against a baseline commit, same answers.

    python benchmarks/viewfree.py                    # baseline ce94f4d, 3 rounds
    python benchmarks/viewfree.py --baseline 7dab60a --rounds 5

Pairs: the demo pair (photoreg.demo.run.make_demo_pair(0.5, 0)) and the two real models of
../shared/data/wild cut into perturbed pairs at overlaps 0.5 / 0.3 / 0.15 (photoreg.eval.pairs.make_pair),
made once by this tree and saved as .ply. Each round runs one child process per install (the baseline
extracted as benchmarks/speed.py does), alternating; a child builds each pair's clouds once and times each
generator on them (process start-up and imports excluded). Per pair and generator: the fastest round of
each install, the ratio, and whether both installs returned the same hypotheses (scores, transforms and
diagnostics compared exactly). Writes benchmarks/results/viewfree.md and .json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from speed import (NEUTRAL, RESULTS, ROOT, _env, install_baseline, machine_meta, short_commit,  # noqa: E402
                   write_results)

WILD = ROOT.parent / "shared" / "data" / "wild"
MODELS = {"leica": WILD / "leica_sofort_top8192" / "leica-sofort-top8192.ply",
          "yashica": WILD / "yashica_t4_top8192" / "yashica-t4-top8192.ply"}
CUTS = ((0.5, 0), (0.3, 2), (0.15, 1))  # (overlap, seed)

_MAKE = r'''
import sys
from pathlib import Path
from photoreg.demo.run import make_demo_pair
from photoreg.eval.pairs import make_pair
from photoreg.io import load_model, save_model
out = Path(sys.argv[1]); models = dict(a.split("=", 1) for a in sys.argv[2:])
d = make_demo_pair(0.5, 0)
save_model(d["model_a"], out / "demo_a.ply"); save_model(d["model_b"], out / "demo_b.ply")
for name, path in models.items():
    m = load_model(path)
    for ov, seed in %r:
        p = make_pair(m, ov, seed)
        save_model(p.a, out / f"{name}{ov}_a.ply"); save_model(p.b, out / f"{name}{ov}_b.ply")
''' % (CUTS,)

_TIME = r'''
import json, sys, time
from pathlib import Path
from photoreg.io import load_model
from photoreg.registration.axes import principal_axes_hypotheses
from photoreg.registration.features3d import geometric_hypotheses
from photoreg.registration.hypotheses import model_clouds
out = {}
for name in sys.argv[2:]:
    a, b = (load_model(Path(sys.argv[1]) / f"{name}_{s}.ply") for s in "ab")
    clouds = model_clouds(a, b, seed=0)
    for gen, f in (("features3d", geometric_hypotheses), ("axes", principal_axes_hypotheses)):
        t0 = time.perf_counter()
        hyps = f(a, b, seed=0, clouds=clouds)
        dt = time.perf_counter() - t0
        answer = [[h.score, h.transform.matrix().tolist(),
                   {k: v for k, v in h.info.items() if not k.startswith("seconds")}] for h in hyps]
        out[f"{name}/{gen}"] = {"s": dt, "answer": json.dumps(answer, sort_keys=True)}
print("VIEWFREE_JSON " + json.dumps(out))
'''


def child(py: str, tree: Path, folder: Path, names: list[str]) -> dict:
    r = subprocess.run([py, "-c", _TIME, str(folder), *names], env=_env(tree), cwd=NEUTRAL, capture_output=True,
                       text=True)
    line = [x for x in r.stdout.splitlines() if x.startswith("VIEWFREE_JSON ")]
    if r.returncode != 0 or not line:
        raise SystemExit(f"timing child failed ({r.returncode}): {r.stderr[-800:]}")
    return json.loads(line[0].split(" ", 1)[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="ce94f4d")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--work", default=str(Path.home() / ".cache" / "photoreg" / "speed"))
    ap.add_argument("--out", default=str(RESULTS / "viewfree"))
    args = ap.parse_args(argv)
    work = Path(args.work)
    head = short_commit()
    base_py, base_src = install_baseline(args.baseline, work)
    folder = work / "viewfree-pairs"
    models = {k: v for k, v in MODELS.items() if v.exists()}
    names = ["demo"] + [f"{m}{ov}" for m in models for ov, _ in CUTS]
    if not all((folder / f"{n}_b.ply").exists() for n in names):
        folder.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-c", _MAKE, str(folder), *(f"{k}={v}" for k, v in models.items())],
                       check=True, env=_env(ROOT), cwd=NEUTRAL)
    installs = {args.baseline: (str(base_py), base_src), "this tree": (sys.executable, ROOT)}
    runs = {k: [] for k in installs}
    for i in range(args.rounds):
        for k, (py, tree) in installs.items():
            print(f"[viewfree] round {i + 1} {k}", file=sys.stderr, flush=True)
            runs[k].append(child(py, tree, folder, names))
    b, t = runs[args.baseline], runs["this tree"]
    rows = []
    for key in b[0]:
        fb, ft = min(r[key]["s"] for r in b), min(r[key]["s"] for r in t)
        same = all(r[key]["answer"] == b[0][key]["answer"] for r in b + t)
        rows.append({"case": key, "baseline_s": fb, "this_s": ft, "same_answer": same})
    tb, tt = sum(r["baseline_s"] for r in rows), sum(r["this_s"] for r in rows)
    meta = machine_meta(head=head, baseline=args.baseline, rounds=args.rounds)
    lines = [f"# View-free generators: this tree ({head}) against {args.baseline}", "",
             f"`python benchmarks/viewfree.py` ({meta['date']}): {args.rounds} rounds, alternating installs, the "
             f"fastest round kept; {meta['cpus']} cores shared with other work (load average at the end "
             f"{meta['load_avg_at_end'][0]:.1f}). Seconds of each generator on clouds built once per pair; "
             "'same answer': every hypothesis (score, transform, diagnostics) identical in every round of both.", "",
             f"| pair / generator | {args.baseline} s | this tree s | ratio | same answer |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['baseline_s']:.2f} | {r['this_s']:.2f} | "
                     f"{r['baseline_s'] / r['this_s']:.2f}x | {'yes' if r['same_answer'] else '**no**'} |")
    lines.append(f"| **all** | {tb:.2f} | {tt:.2f} | **{tb / tt:.2f}x** | "
                 f"{'yes' if all(r['same_answer'] for r in rows) else '**no**'} |")
    write_results(args.out, {"meta": meta, "rows": rows, "runs": runs}, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
