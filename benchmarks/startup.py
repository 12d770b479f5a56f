"""Start-up time of the command line against a baseline commit: process start to exit.

    python benchmarks/startup.py                     # baseline 8c2f70e, 7 runs per command and install
    python benchmarks/startup.py --baseline 7dab60a --repeats 11

Each command runs from each install (the baseline extracted and installed as benchmarks/speed.py does,
into its own virtual environment), alternating baseline / this tree, `--repeats` times each after one
warm-up run of each; the table gives the fastest and the median wall time and the ratio of the medians.
A command that registers nothing, so the time is Python's start-up, the imports and building the
argument parser. Also reported: whether the command imported torch (sys.modules at exit). Writes
benchmarks/results/startup.md and startup.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from speed import (NEUTRAL, ROOT, RESULTS, _env, install_baseline, machine_meta, short_commit,  # noqa: E402
                   write_results)

COMMANDS = [["--help"], ["--version"], ["register", "--help"], ["info", "--help"], ["demo", "--help"]]
CLI = "from photoreg.cli import main; main()"


def run(py: str, tree: Path, argv: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([py, "-c", CLI, *argv], env=_env(tree), cwd=NEUTRAL, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{argv} failed ({r.returncode}): {r.stderr[-500:]}")
    return wall


def imports_torch(py: str, tree: Path, argv: list[str]) -> bool:
    code = ("import atexit, sys\natexit.register(lambda: print('TORCH', 'torch' in sys.modules, file=sys.stderr))\n"
            + CLI)
    r = subprocess.run([py, "-c", code, *argv], env=_env(tree), cwd=NEUTRAL, capture_output=True, text=True)
    return "TORCH True" in r.stderr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="8c2f70e")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--work", default=str(Path.home() / ".cache" / "photoreg" / "speed"))
    ap.add_argument("--out", default=str(RESULTS / "startup"))
    args = ap.parse_args(argv)
    head = short_commit()
    base_py, base_src = install_baseline(args.baseline, Path(args.work))
    installs = {args.baseline: (str(base_py), base_src), "this tree": (sys.executable, ROOT)}
    rows = []
    for cmd in COMMANDS:
        times = {k: [] for k in installs}
        for k, (py, tree) in installs.items():
            run(py, tree, cmd)  # warm-up: the file cache, not measured
        for _ in range(args.repeats):
            for k, (py, tree) in installs.items():
                times[k].append(run(py, tree, cmd))
        for k, (py, tree) in installs.items():
            rows.append({"command": "photoreg " + " ".join(cmd), "install": k, "min_s": min(times[k]),
                         "median_s": statistics.median(times[k]), "runs": times[k],
                         "imports_torch": imports_torch(py, tree, cmd)})
        print(json.dumps(rows[-2:]), flush=True)
    meta = machine_meta(head=head, baseline=args.baseline, repeats=args.repeats)
    lines = [f"# Command-line start-up: this tree ({head}) against {args.baseline}", "",
             f"`python benchmarks/startup.py` ({meta['date']}): each command from each install, alternating, "
             f"{args.repeats} runs each after a warm-up; {meta['cpus']} cores shared with other work (load average at "
             f"the end {meta['load_avg_at_end'][0]:.1f}). Ratio: baseline median / this tree's median.", "",
             "| command | install | fastest s | median s | imports torch | ratio |", "|---|---|---|---|---|---|"]
    for i in range(0, len(rows), 2):
        b, t = rows[i], rows[i + 1]
        for r in (b, t):
            ratio = f"**{b['median_s'] / t['median_s']:.1f}x**" if r is t else ""
            lines.append(f"| `{r['command']}` | {r['install']} | {r['min_s']:.2f} | {r['median_s']:.2f} | "
                         f"{'yes' if r['imports_torch'] else 'no'} | {ratio} |")
    write_results(args.out, {"meta": meta, "rows": rows}, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
