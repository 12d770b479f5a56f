"""End-to-end speed of `photoreg register` against a baseline commit, process start to exit.

    python benchmarks/speed.py                       # baseline 7dab60a; demo, 100k, 1m and a real pair
    python benchmarks/speed.py --pairs demo,100k --repeats 3
    python benchmarks/speed.py --baseline-pairs demo,100k,real   # the 1M pair from this tree only
    python benchmarks/speed.py --baseline HEAD --pairs demo --cold 2 --no-profile --out benchmarks/results/speed_first_run

The baseline commit is extracted (`git archive`) into a work folder and installed into its own
virtual environment (`python -m venv --system-site-packages` + `pip install --no-deps -e`, so torch
and the other dependencies are the system's, not downloaded again). Each pair is registered by the
CLI of each install on the same files, alternating baseline / this tree, `--repeats` times each;
the faster run of each is kept (wall time; CPU time = user + system of the child, peak memory =
the child's maximum resident set, both from os.wait4). Every install is warmed once first (numba
compiles into its own tree's cache on a first run; that is a one-off cost, measured with `--cold N`:
N runs per install on the first pair, alternating, each with an empty numba cache).

Pairs (made once, kept in the work folder):
* demo: photoreg.demo.run.make_demo_pair(0.5, 0) (the `photoreg demo` pair, ~10k Gaussians each, cameras);
* 100k: the same scene generator with 420k scene Gaussians (~97k / ~103k per model, cameras);
* 1m: 4.2M scene Gaussians (~0.96M / ~1.02M per model, cameras);
* real: two parts of ../shared/data/wild/leica_sofort_top8192 (photoreg.eval.pairs.make_pair, overlap
  0.7, seed 0; no cameras), skipped when ../shared/data is absent.
Errors are against each pair's known truth (eval.metrics.transform_errors; translation and scale in
percent). The stage profile is a cProfile of each stage of register() (this tree, in a separate
process, the top functions by own time), with register()'s own stage timings for both installs.
Writes benchmarks/results/speed.md and speed.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
REAL_PLY = ROOT.parent / "shared" / "data" / "wild" / "leica_sofort_top8192" / "leica-sofort-top8192.ply"
SCENE_SIZES = {"demo": 40_000, "100k": 420_000, "1m": 4_200_000}
TARGETS = {"ratio": 5.0, "1m_wall_s": 60.0, "1m_peak_gb": 4.0, "rot_deg": 0.2, "trans_pct": 0.5, "scale_pct": 0.5,
           "worse_deg": 0.02}
CLI = "from photoreg.cli import main; main()"

_MAKE_PAIR = r'''
import json, sys
from pathlib import Path
import photoreg
from photoreg.io import save_model, write_cameras_json, load_model
name, out, n = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
out.mkdir(parents=True, exist_ok=True)
if name == "real":
    from photoreg.eval.pairs import make_pair, robust_extent
    p = make_pair(load_model(sys.argv[4]), 0.7, 0)
    a, b, truth, extent = p.a, p.b, p.truth, robust_extent(p.a.means)
else:
    from photoreg.demo.run import make_demo_pair
    d = make_demo_pair(0.5, 0, n)
    a, b, truth, extent = d["model_a"], d["model_b"], d["truth"], float(d["meta"]["extent"])
    write_cameras_json(d["cams_a"], out / "cameras_a.json")
    write_cameras_json(d["cams_b"], out / "cameras_b.json")
save_model(a, out / "model_a.ply")
save_model(b, out / "model_b.ply")
json.dump({"truth": truth.matrix().tolist(), "extent": extent, "n_a": len(a), "n_b": len(b)},
          open(out / "truth.json", "w"))
'''

# per-stage cProfile of register() in a fresh process (argv: pair folder, top N)
_PROFILE = r'''
import cProfile, io, json, pstats, sys, time
t0 = time.perf_counter()
import photoreg
from pathlib import Path
from photoreg.io import load_model, read_cameras
from photoreg.registration import coarse, pipeline, retrieval
t_import = time.perf_counter() - t0
profs = {}
def wrap(mod, name, stage):
    f = getattr(mod, name)
    def g(*a, **k):
        p = profs.setdefault(stage, cProfile.Profile())
        p.enable()
        try:
            return f(*a, **k)
        finally:
            p.disable()
    setattr(mod, name, g)
for mod, name, stage in ((pipeline, "render_views", "views"), (retrieval, "rank_pairs", "retrieval"),
                         (coarse, "estimate_coarse", "coarse"), (pipeline, "depth_ratio_rescale", "scale"),
                         (pipeline, "refine", "refine")):
    wrap(mod, name, stage)
d, top = Path(sys.argv[1]), int(sys.argv[2])
a, b = load_model(d / "model_a.ply"), load_model(d / "model_b.ply")
ca = read_cameras(d / "cameras_a.json") if (d / "cameras_a.json").exists() else None
cb = read_cameras(d / "cameras_b.json") if (d / "cameras_b.json").exists() else None
r = pipeline.register(a, b, ca, cb)
out = {"import_s": t_import, "timings": r.timings, "stages": {}}
root = str(Path(photoreg.__file__).parent.parent)
for st, p in profs.items():
    rows = []
    for (fn, line, func), (cc, nc, tt, ct, _) in pstats.Stats(p).stats.items():
        rows.append((tt, ct, nc, f"{fn.replace(root + '/', '')}:{line}({func})"))
    rows.sort(reverse=True)
    out["stages"][st] = [{"tottime": tt, "cumtime": ct, "calls": nc, "function": f} for tt, ct, nc, f in rows[:top]]
print("PROFILE_JSON " + json.dumps(out))
'''


NEUTRAL = "/"  # working folder of every child: `python -c` puts it first on sys.path, ahead of PYTHONPATH


def sh(cmd, **kw):
    kw.setdefault("cwd", NEUTRAL)
    return subprocess.run(cmd, check=True, text=True, capture_output=True, **kw)


def short_commit(rev: str = "HEAD") -> str:
    return sh(["git", "-C", str(ROOT), "rev-parse", "--short", rev]).stdout.strip()


def machine_meta(**fields) -> dict:
    """fields plus the machine and the moment (for benchmarks/startup.py and viewfree.py's JSON)."""
    return {**fields, "cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")}


def write_results(out: str, doc: dict, lines: list[str]) -> None:
    """out.json (doc) and out.md (lines), and the table on stdout."""
    Path(out).with_suffix(".json").write_text(json.dumps(doc, indent=1))
    Path(out).with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def install_baseline(commit: str, work: Path) -> tuple[Path, Path]:
    """(python of the baseline's venv, its source tree), made once per commit."""
    src, venv = work / f"src-{commit}", work / f"venv-{commit}"
    if not (src / "photoreg").exists():
        src.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    py = venv / "bin" / "python"
    if not py.exists():
        sh([sys.executable, "-m", "venv", "--system-site-packages", str(venv)])
        try:  # the build backend (setuptools + wheel) from the index; else the system's
            sh([str(py), "-m", "pip", "install", "-q", "--no-deps", "-e", str(src)])
        except subprocess.CalledProcessError:
            sh([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "-e", str(src)])
    return py, src


def make_pairs(names, work: Path, py: str) -> dict:
    pairs = {}
    for name in names:
        d = work / "pairs" / name
        if name == "real" and not REAL_PLY.exists():
            print(f"[speed] skipping the real pair: {REAL_PLY} is absent", file=sys.stderr)
            continue
        if not (d / "truth.json").exists():
            t0 = time.perf_counter()
            print(f"[speed] making pair {name}", file=sys.stderr, flush=True)
            subprocess.run([py, "-c", _MAKE_PAIR, name, str(d), str(SCENE_SIZES.get(name, 0)), str(REAL_PLY)],
                           check=True, env=_env(ROOT), cwd=NEUTRAL)
            print(f"[speed]   {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        pairs[name] = d
    return pairs


def _env(tree: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)  # ahead of any editable install of another checkout
    return env


def run_register(py: str, tree: Path, pair: Path, out: Path, timeout: float, extra_env: dict | None = None) -> dict:
    """One `photoreg register` from process start to exit: wall, CPU, peak RSS, registration.json."""
    cmd = [py, "-c", CLI, "register", str(pair / "model_a.ply"), str(pair / "model_b.ply"), "-o", str(out),
           "--overwrite", "--quiet"]
    if (pair / "cameras_a.json").exists():
        cmd += ["--cameras-a", str(pair / "cameras_a.json"), "--cameras-b", str(pair / "cameras_b.json")]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env={**_env(tree), **(extra_env or {})}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, cwd=NEUTRAL)
    deadline = t0 + timeout
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() > deadline:
            proc.kill()
            os.wait4(proc.pid, 0)
            return {"timed_out": True, "wall_s": timeout}
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    err = proc.stderr.read()
    row = {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_mb": ru.ru_maxrss / 1024.0,
           "returncode": os.waitstatus_to_exitcode(status), "load": os.getloadavg()[0]}
    doc = out / "registration.json"
    if doc.exists():
        reg = json.loads(doc.read_text())
        row["timings"] = reg.get("timings", {})
        row["success"] = reg.get("success")
        row["matrix"] = reg["models"][1]["matrix"] if reg.get("models") else None
        doc.unlink()
    else:
        row["stderr"] = err[-2000:]
    return row


def errors(matrix, pair: Path) -> dict | None:
    if matrix is None:
        return None
    import torch

    from photoreg.eval.metrics import transform_errors
    from photoreg.geometry.sim3 import Sim3
    from photoreg.io import load_model

    tr = json.loads((pair / "truth.json").read_text())
    truth = Sim3.from_matrix(torch.tensor(tr["truth"], dtype=torch.float64))
    est = Sim3.from_matrix(torch.tensor(matrix, dtype=torch.float64))
    b = load_model(pair / "model_b.ply")
    e = transform_errors(est, truth, b.means, tr["extent"])
    return {"rot_deg": e["rotation_deg"], "trans_pct": 100 * e["translation_frac"], "scale_pct": 100 * e["scale_rel"]}


def profile(py: str, tree: Path, pair: Path, top: int) -> dict | None:
    p = subprocess.run([py, "-c", _PROFILE, str(pair), str(top)], env=_env(tree), capture_output=True, text=True,
                       cwd=NEUTRAL)
    for line in p.stdout.splitlines():
        if line.startswith("PROFILE_JSON "):
            return json.loads(line[len("PROFILE_JSON "):])
    print(p.stderr[-2000:], file=sys.stderr)
    return None


def best(rows):
    ok = [r for r in rows if not r.get("timed_out") and r.get("returncode") == 0]
    return min(ok, key=lambda r: r["wall_s"]) if ok else (rows[0] if rows else None)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="7dab60a")
    ap.add_argument("--pairs", default="demo,real,100k,1m")
    ap.add_argument("--baseline-pairs", default=None, help="pairs the baseline also runs (default: all)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per register run")
    ap.add_argument("--work", default="/tmp/photoreg-speed")
    ap.add_argument("--profile-top", type=int, default=8)
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--profile-pairs", default="demo,real,100k,1m")
    ap.add_argument("--out", default=str(RESULTS / "speed"))
    ap.add_argument("--cold", type=int, default=0, metavar="N",
                    help="also N first runs per install on the first pair, each with an empty numba cache "
                         "(NUMBA_CACHE_DIR): what a fresh install's first registration costs")
    ap.add_argument("--report-from", default=None, help="only rewrite the .md from this .json")
    args = ap.parse_args()
    if args.report_from:
        doc = json.loads(Path(args.report_from).read_text())
        Path(args.out + ".md").write_text(report(doc["meta"], doc["results"]))
        return
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    names = [p for p in args.pairs.split(",") if p]
    base_names = set(names if args.baseline_pairs is None else args.baseline_pairs.split(","))
    commit, head = short_commit(args.baseline), short_commit()
    dirty = bool(sh(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"]).stdout.strip())
    base_py, base_src = install_baseline(commit, work)
    installs = {"baseline": (str(base_py), base_src), "new": (sys.executable, ROOT)}
    for label, (py, tree) in installs.items():  # which photoreg each install imports
        f = sh([py, "-c", "import photoreg; print(photoreg.__file__)"], env=_env(tree)).stdout.strip()
        if not f.startswith(str(tree)):
            raise SystemExit(f"{label} imports {f}, not {tree}")
    pairs = make_pairs(names, work, sys.executable)
    # one untimed run per install: numba compiles (or loads) its kernels into that tree's cache
    warm = {}
    first = next(iter(pairs.values()))
    for label, (py, tree) in installs.items():
        warm[label] = run_register(py, tree, first, work / f"out-warm-{label}", args.timeout)
    cold = {"pair": next(iter(pairs)), "runs": {label: [] for label in installs}}
    for rep in range(args.cold):  # alternating, each in a fresh numba cache
        for label, (py, tree) in installs.items():
            cache = work / f"numba-cold-{label}-{rep}"
            shutil.rmtree(cache, ignore_errors=True)
            print(f"[speed] first run {label} {rep + 1}", file=sys.stderr, flush=True)
            r = run_register(py, tree, first, work / f"out-cold-{label}", args.timeout, {"NUMBA_CACHE_DIR": str(cache)})
            r["errors"] = errors(r.get("matrix"), first)
            print(f"[speed]   wall {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
            cold["runs"][label].append(r)
    results = {}
    for name, pair in pairs.items():
        runs = {"baseline": [], "new": []}
        for rep in range(args.repeats):
            for label, (py, tree) in installs.items():
                if label == "baseline" and name not in base_names:
                    continue
                print(f"[speed] {name} {label} run {rep + 1}", file=sys.stderr, flush=True)
                r = run_register(py, tree, pair, work / f"out-{name}-{label}", args.timeout)
                r["errors"] = errors(r.get("matrix"), pair)
                print(f"[speed]   wall {r['wall_s']:.1f} s, cpu {r.get('cpu_s', 0):.1f} s, errors {r['errors']}",
                      file=sys.stderr, flush=True)
                runs[label].append(r)
        results[name] = {"runs": runs, "best": {k: best(v) for k, v in runs.items() if v},
                         "sizes": json.loads((pair / "truth.json").read_text())}
        if not args.no_profile and name in args.profile_pairs.split(","):
            results[name]["profile"] = profile(sys.executable, ROOT, pair, args.profile_top)
        meta = {"baseline": commit, "head": head, "dirty": dirty, "repeats": args.repeats, "warm": warm, "cold": cold,
                "nproc": os.cpu_count(), "load_end": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # after every pair: a partial run still reports
        Path(args.out + ".json").write_text(json.dumps({"meta": meta, "results": results}, indent=1))
        Path(args.out + ".md").write_text(report(meta, results))
    print(report(meta, results))


def _fmt_err(e):
    if not e:
        return "failed"
    return f"{e['rot_deg']:.3f} deg / {e['trans_pct']:.3f} % / {e['scale_pct']:.3f} %"


STAGES = ("views", "retrieval", "coarse", "hypotheses_features3d", "hypotheses_axes", "verify", "scale", "refine",
          "total")  # register()'s timings, in the stage table


def report(meta, results) -> str:
    L = [f"# Registration speed: this tree ({meta['head']}{' + uncommitted changes' if meta['dirty'] else ''}) "
         f"against {meta['baseline']}", "",
         f"`python benchmarks/speed.py` ({meta['date']}): `photoreg register` from process start to exit, each "
         f"install on the same files, alternating, {meta['repeats']} runs each, the faster kept; {meta['nproc']} "
         f"cores shared with other work (1-minute load average at each run in the JSON; at the end "
         f"{meta['load_end'][0]:.1f}), so single timings vary by 15 % or more. CPU = user + system time of the "
         f"process, peak = its maximum resident set. Errors against the pair's truth: rotation / translation "
         f"(% of the extent) / scale.", "",
         "| pair | Gaussians A / B | install | wall s | CPU s | peak MB | errors | wall ratio |",
         "|---|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        sz = res["sizes"]
        b, n = res["best"].get("baseline"), res["best"].get("new")
        ratio = f"**{b['wall_s'] / n['wall_s']:.1f}x**" if b and n and not b.get("timed_out") else "-"
        for label, r in (("7dab60a" if meta["baseline"].startswith("7dab60a") else meta["baseline"], b),
                         ("this tree", n)):
            if r is None:
                L.append(f"| {name} | {sz['n_a']:,} / {sz['n_b']:,} | {label} | not run | | | | |")
                continue
            if r.get("timed_out"):
                L.append(f"| {name} | {sz['n_a']:,} / {sz['n_b']:,} | {label} | > {r['wall_s']:.0f} (timed out) | | | | |")
                continue
            L.append(f"| {name} | {sz['n_a']:,} / {sz['n_b']:,} | {label} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{r['peak_mb']:.0f} | {_fmt_err(r.get('errors'))} | {ratio if label == 'this tree' else ''} |")
    cold = meta.get("cold") or {}
    if any(cold.get("runs", {}).values()):
        L += ["", f"## First run: an empty numba cache (`--cold`, the {cold['pair']} pair)", "",
              "Each run in a fresh NUMBA_CACHE_DIR, alternating installs: what the first registration after an "
              "install costs (numba compiles every kernel it uses; later runs load them from the cache).", "",
              "| install | wall s, each run | views s | refine s | errors |", "|---|---|---|---|---|"]
        for label, rs in cold["runs"].items():
            if not rs:
                continue
            f = min(rs, key=lambda r: r["wall_s"])
            t = f.get("timings", {})
            L.append(f"| {meta['baseline'] if label == 'baseline' else 'this tree'} | "
                     + ", ".join(f"{r['wall_s']:.1f}" for r in rs)
                     + f" | {t.get('views', 0):.1f} | {t.get('refine', 0):.1f} | {_fmt_err(f.get('errors'))} |")
    L += ["", "## Stage timings (register()'s own, faster run; seconds)", "",
          "Blank: a stage the install does not have (7dab60a has no view-free generators and no verifier).", "",
          "| pair | install | views | retrieval | coarse | features3d | axes | verify | scale | refine | register total "
          "| process wall |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        for label, r in res["best"].items():
            if r is None or "timings" not in r:
                continue
            t = r["timings"]
            L.append(f"| {name} | {label} | " + " | ".join(f"{t[k]:.2f}" if k in t else "" for k in STAGES)
                     + f" | {r['wall_s']:.1f} |")
    L += ["", "## Per-stage profile of this tree (cProfile, top functions by own time; a separate run)", ""]
    for name, res in results.items():
        p = res.get("profile")
        if not p:
            continue
        L.append(f"### {name}: import {p['import_s']:.2f} s; " +
                 ", ".join(f"{k} {v:.2f} s" for k, v in p["timings"].items()))
        L.append("")
        for st, rows in p["stages"].items():
            L.append(f"- **{st}**: " + "; ".join(f"`{r['function']}` {r['tottime']:.2f} s ({r['calls']})" for r in rows))
        L.append("")
    L += ["## Targets (issue 15)", ""]
    for name in ("demo", "100k"):
        res = results.get(name)
        if res and res["best"].get("baseline") and res["best"].get("new"):
            ratio = res["best"]["baseline"]["wall_s"] / res["best"]["new"]["wall_s"]
            L.append(f"- {name}: {ratio:.1f}x faster end to end (target >= {TARGETS['ratio']:.0f}x: "
                     + ("met" if ratio >= TARGETS["ratio"] else f"missed by a factor {TARGETS['ratio'] / ratio:.2f}") + ").")
    res = results.get("1m")
    if res and res["best"].get("new") and not res["best"]["new"].get("timed_out"):
        n = res["best"]["new"]
        L.append(f"- 1m: {n['wall_s']:.1f} s wall (target < {TARGETS['1m_wall_s']:.0f} s: "
                 f"{'met' if n['wall_s'] < TARGETS['1m_wall_s'] else 'missed'}), peak {n['peak_mb'] / 1024:.2f} GB "
                 f"(target < {TARGETS['1m_peak_gb']:.0f} GB: {'met' if n['peak_mb'] / 1024 < TARGETS['1m_peak_gb'] else 'missed'}).")
    for name, res in results.items():
        n, b = res["best"].get("new"), res["best"].get("baseline")
        e = n.get("errors") if n else None
        if not e:
            L.append(f"- {name}: no transform from this tree.")
            continue
        within = e["rot_deg"] < TARGETS["rot_deg"] and e["trans_pct"] < TARGETS["trans_pct"] and e["scale_pct"] < TARGETS["scale_pct"]
        worse = (e["rot_deg"] - b["errors"]["rot_deg"]) if b and b.get("errors") else None
        L.append(f"- {name}: {_fmt_err(e)} ({'within' if within else 'NOT within'} 0.2 deg / 0.5 % / 0.5 %)"
                 + (f"; rotation {worse:+.3f} deg against the baseline (limit +0.02)" if worse is not None else ""))
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
