"""A bare-.ply peer on the same pairs as benchmarks/wild.py, side by side with photoreg's rows.

    python benchmarks/peers.py                              # splatreg (init "robust") on the wild pairs and negatives
    python benchmarks/peers.py --init features --seeds 2    # another of its registrars, fewer pairs
    python benchmarks/peers.py --report-only                # rewrite wild_peers.md from wild_peers.json

The peer is installed at benchmark time into a virtual environment outside the repository
(`python -m venv --system-site-packages` + `pip install --no-deps <spec>`: it uses this machine's torch,
numpy and, where installed, open3d and networkx); photoreg never imports it. Each case is made exactly as
wild.py makes it (the same cut, perturbation and random Sim(3)), both models are written as standard 3DGS
.ply files, and the peer registers B onto A in its own process (Sim(3), its documented API:
`splatreg.api.register(target, source, init=..., transform="sim3")`), with a time limit per case.

The peer's reported success: it converged, and its result is not flagged (`info["ambiguous"]` not true,
`info["success"]` not false). Success, wrong success and false success are then counted as wild.py counts
them for photoreg (within 2 deg / 2 % / 2 % of the truth). photoreg's columns are read from
benchmarks/results/wild.json (the same case ids): run wild.py first.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import wild  # noqa: E402  (the pairs, their truths and the success rule)

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

# runs inside the peer's environment: register B onto A, print one JSON line
RUNNER = r"""
import json, sys, time
import torch
from splatreg.api import register
from splatreg.io import load_ply
a_path, b_path, init = sys.argv[1:4]
t = load_ply(a_path, device="cpu")
s = load_ply(b_path, device="cpu")
t0 = time.perf_counter()
r = register(t, s, init=init, transform="sim3")
info = {k: v for k, v in (r.info or {}).items() if isinstance(v, (bool, int, float, str))}
print(json.dumps({"T": r.T.detach().cpu().double().tolist(), "scale": float(r.scale),
                  "converged": bool(r.converged), "info": info, "seconds": time.perf_counter() - t0}))
"""


def install(spec: str, venv: Path) -> tuple[Path, str]:
    """(the venv's python, the installed version), installing spec into the venv itself when it is not
    there yet (a copy in the system site-packages, e.g. from photoreg's `bench` extra, does not count)."""
    py = venv / "bin" / "python"
    name = spec.split("=")[0].split("<")[0].split(">")[0]
    if not py.is_file():
        subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    probe = [str(py), "-c", f"import importlib.metadata as m; d = m.distribution({name!r}); "
             "print(d.version, d.locate_file(''))"]
    got = subprocess.run(probe, capture_output=True, text=True)
    if got.returncode != 0 or not got.stdout.split()[-1].startswith(str(venv.resolve())):
        subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--ignore-installed", spec], check=True)
        got = subprocess.run(probe, capture_output=True, text=True, check=True)
    return py, got.stdout.split()[0]


def peer_success(out: dict) -> bool:
    info = out.get("info", {})
    return bool(out.get("converged")) and not info.get("ambiguous", False) and info.get("success", True) is not False


def case_models(case: dict):
    """(A, B, truth or None), as wild.run_case makes them (no cameras: the peer takes bare .ply files)."""
    if case["kind"] == "wild":
        a, b, _, _, truth = wild.wild_case(case["source"], case["overlap"], case["seed"])
    elif case["kind"] == "trained":
        a, b, _, _, truth = wild.trained_case(case["source"], case["pairing"], case["overlap"], case["seed"], False)
    elif case["kind"] == "negative":
        (a, b), truth = wild.negative_case(case["negative"], case["source"], case["seed"]), None
    else:
        raise SystemExit(f"kind {case['kind']!r}: the peer runs on wild, trained and negative cases")
    return a, b, truth


def run_peer(py: Path, a, b, init: str, timeout: float | None = None) -> tuple[dict | None, str, float]:
    """Both models written as .ply files, the peer run on them in its own process: (its JSON output or
    None, why not, process wall seconds). Raises subprocess.TimeoutExpired past the timeout."""
    from photoreg.io import save_model

    with tempfile.TemporaryDirectory() as tmp:
        pa, pb = Path(tmp) / "a.ply", Path(tmp) / "b.ply"
        save_model(a, pa)
        save_model(b, pb)
        t0 = time.perf_counter()
        p = subprocess.run([str(py), "-c", RUNNER, str(pa), str(pb), init], capture_output=True, text=True,
                           timeout=timeout)
        wall = time.perf_counter() - t0
    line = next((ln for ln in reversed(p.stdout.splitlines()) if ln.startswith("{")), None)
    if p.returncode != 0 or line is None:
        return None, f"crash: {(p.stderr.strip().splitlines() or ['?'])[-1][:200]}", wall
    return json.loads(line), "", wall


def run_case(case: dict, py: Path, init: str, timeout: float) -> dict:
    a, b, truth = case_models(case)
    row = {**case, "init": init}
    try:
        out, why, wall = run_peer(py, a, b, init, timeout)
    except subprocess.TimeoutExpired:
        return {**row, "reported_success": False, "reason": f"timeout after {timeout:.0f} s", "seconds": timeout,
                "errors": None}
    if out is None:
        return {**row, "reported_success": False, "reason": why, "seconds": wall, "errors": None}
    row.update(reported_success=peer_success(out), reason="ok" if peer_success(out) else "flagged or not converged",
               seconds=out["seconds"], process_seconds=wall, converged=out["converged"], info=out["info"],
               transform={"matrix": out["T"], "scale": out["scale"]})
    if truth is not None:
        row["errors"] = wild.errors(wild._sim3_of(row["transform"]), truth, b.means, wild.robust_extent(a.means))
    return row


def convention_check(py: Path, init: str) -> dict:
    """The peer on an exact copy of a wild model under a rigid 30 deg turn and under the same turn with
    scale 2: the first must come back at ~0 error, else the transform convention or the .ply exchange is
    wrong and the table below would measure that, not the peer."""
    import torch

    from photoreg.geometry.rotation import rotvec_to_matrix
    from photoreg.geometry.sim3 import Sim3
    from photoreg.geometry.transform import transform_model
    from photoreg.io import load_model

    m = load_model(wild.DATA / wild.WILD["leica"])
    ext = wild.robust_extent(m.means)
    axis = torch.tensor([0.3, 0.5, 0.8], dtype=torch.float64)
    out = {}
    for name, s in (("rigid", 1.0), ("scale 2", 2.0)):
        G = Sim3(torch.tensor(s, dtype=torch.float64), rotvec_to_matrix(axis / axis.norm() * math.radians(30.0)),
                 torch.tensor([0.1, 0.2, -0.1], dtype=torch.float64) * ext)
        b = transform_model(m, G)
        o, _, _ = run_peer(py, m, b, init)
        out[name] = None if o is None else wild.errors(wild._sim3_of({"matrix": o["T"], "scale": o["scale"]}),
                                                        G.inverse(), b.means, ext)
    return out


def group_key(r: dict) -> tuple:
    if r["kind"] == "negative":
        return ("negative", r["negative"], r["split"])
    return (r["kind"], str(r["overlap"]), r["split"])


def markdown(peer_rows: list[dict], ours: dict, meta: dict) -> str:
    ok = lambda r: r.get("reported_success") and wild._within(r.get("errors"), wild.OK)  # noqa: E731
    wrong = lambda r: r.get("reported_success") and r["kind"] != "negative" and not wild._within(r.get("errors"), wild.OK)  # noqa: E731
    med = lambda v: f"{np.median(v):.3f}" if v else "-"  # noqa: E731
    lines = ["# A bare-.ply peer on wild.py's pairs (benchmarks/peers.py)", "",
             f"Peer: {meta['spec']} (installed {meta['version']}), init {meta['init']!r}, Sim(3); "
             f"machine: {meta['machine']}; per-case limit {meta['timeout']:.0f} s. photoreg's columns: the same case "
             "ids in wild.json (photoreg with its defaults, without cameras). Success: reported success and within "
             "2 deg / 2 % / 2 % of the truth; on negatives, any reported success is a false success. Rotation "
             "medians over each method's own successes.", ""]
    chk = meta.get("convention_check") or {}
    fmt = lambda e: "did not finish" if e is None else f"{e['rot_deg']:.3f} deg / {e['trans_pct']:.3f} % / {e['scale_pct']:.3f} %"  # noqa: E731
    if chk:
        lines += ["Convention check (convention_check): the peer on an exact copy of the leica model under a rigid "
                  f"30 deg turn: {fmt(chk.get('rigid'))}; the same turn with scale 2: {fmt(chk.get('scale 2'))}.", ""]
    lines += ["| kind | overlap / negative | split | n | photoreg success | peer success | photoreg wrong / false "
              "successes | peer wrong / false successes | photoreg median rot deg | peer median rot deg | "
              "peer median rot deg, all its answers | peer median s | peer runs that failed to finish |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict = {}
    for r in peer_rows:
        groups.setdefault(group_key(r), []).append(r)
    for key in sorted(groups):
        g = groups[key]
        mine = [ours[r["id"]] for r in g if r["id"] in ours]
        neg = key[0] == "negative"
        p_ok = "-" if neg else f"{sum(map(ok, g))}/{len(g)}"
        o_ok = "-" if neg else f"{sum(map(ok, mine))}/{len(mine)}"
        p_bad = sum(r["reported_success"] for r in g) if neg else sum(map(wrong, g))
        o_bad = sum(r["reported_success"] for r in mine) if neg else sum(map(wrong, mine))
        p_rot = [r["errors"]["rot_deg"] for r in g if not neg and ok(r)]
        o_rot = [r["errors"]["rot_deg"] for r in mine if not neg and ok(r)]
        p_all = [r["errors"]["rot_deg"] for r in g if not neg and r.get("errors")]
        unfinished = sum(1 for r in g if r["reason"].startswith(("timeout", "crash")))
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(g)} | {o_ok} | {p_ok} | {o_bad} | {p_bad} | "
                     f"{med(o_rot)} | {med(p_rot)} | {med(p_all)} | {np.median([r['seconds'] for r in g]):.1f} | {unfinished} |")
    return "\n".join(lines) + "\n"


def save(path: Path, meta: dict, done: dict):
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": list(done.values())}, indent=1, default=float))
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--peer", default="splatreg==1.5.0", help="pip requirement of the peer")
    ap.add_argument("--init", default="robust", help="the peer's coarse registrar (splatreg's init=)")
    ap.add_argument("--kinds", default="wild,negative")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--overlaps", default="0.15,0.3,0.5")
    ap.add_argument("--trained-scenes", default="snowmiku_plush,fox,mold_gold_cape")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per case")
    ap.add_argument("--venv", default=str(Path(tempfile.gettempdir()) / "photoreg-peers" / "splatreg"))
    ap.add_argument("--out", default=str(RESULTS / "wild_peers"))
    ap.add_argument("--ours", default=str(RESULTS / "wild.json"), help="photoreg's rows (wild.py's output)")
    ap.add_argument("--fresh", action="store_true", help="rerun finished cases")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    path = out.with_suffix(".json")
    stored = json.loads(path.read_text()) if path.is_file() else {"rows": [], "meta": {}}
    done = {} if args.fresh else {(r["id"], r["init"]): r for r in stored["rows"]}
    meta = stored.get("meta") or {}
    if args.report_only and not meta:
        raise SystemExit(f"peers.py: nothing to report: {path} holds no run (run without --report-only first)")
    if not args.report_only:
        try:
            py, version = install(args.peer, Path(args.venv))
        except (subprocess.CalledProcessError, OSError) as e:
            raise SystemExit(f"peers.py: could not install {args.peer} into {args.venv}: {e}")
        meta = {"spec": args.peer, "version": version, "init": args.init, "timeout": args.timeout,
                "machine": wild.machine_line(), "convention_check": convention_check(py, args.init)}
        ns = argparse.Namespace(seeds=args.seeds, overlaps=args.overlaps, kinds=args.kinds, ablations="",
                                demo_holdout=0, lowtex_seeds=0, sector_seeds=0, trained_scenes=args.trained_scenes)
        cases = [c for c in wild.build_cases(ns) if not c["cameras"]]
        for i, case in enumerate(cases):
            if (case["id"], args.init) in done:
                continue
            print(f"[peers] {i + 1}/{len(cases)} {case['id']}", file=sys.stderr, flush=True)
            row = run_case(case, py, args.init, args.timeout)
            done[(case["id"], args.init)] = row
            e = row.get("errors") or {}
            print(f"[peers]   success={row['reported_success']} rot={e.get('rot_deg', math.nan):.3f} "
                  f"scale%={e.get('scale_pct', math.nan):.3f} {row['seconds']:.0f}s {row['reason']}",
                  file=sys.stderr, flush=True)
            save(path, meta, done)
        save(path, meta, done)
    ours = {r["id"]: r for r in json.loads(Path(args.ours).read_text())["rows"]} if Path(args.ours).is_file() else {}
    rows = [r for r in done.values() if r["init"] == meta.get("init", args.init)]
    md = markdown(rows, ours, {**meta, "init": meta.get("init", args.init)})
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(md)
    os.replace(tmp, out.with_suffix(".md"))
    print(md)


if __name__ == "__main__":
    main()
