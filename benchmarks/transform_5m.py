"""Peak memory of loading, transforming and saving a 5M-Gaussian degree-3 PLY (issue: within ~2x the file).

    python benchmarks/transform_5m.py                  # 5,000,000 Gaussians, files in a temp dir under /tmp
    python benchmarks/transform_5m.py --n 1000000 --keep

The PLY (62 float32 properties per Gaussian: x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2
rot_0..3, 248 bytes each) is generated in chunks outside the repository. Each measurement runs in a
fresh Python process, which reports its peak resident memory (VmHWM from /proc/self/status) and its
resident memory after the imports (torch alone is a few hundred MB), so the figure attributable to
the model is peak - baseline:

* api: ``load_model`` -> ``Sim3.apply_to_model`` -> ``save_model`` (the functional path; input and
  output both alive);
* api_inplace: ``load_model`` -> ``transform_model(..., inplace=True)`` -> ``save_model``;
* cli: ``photoreg transform IN OUT --scale --rotvec --translate`` (in-process ``cli.main`` in the
  fresh interpreter).

Writes benchmarks/results/transform_5m.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PROPS = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(45)]
         + ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])


def generate(path: Path, n: int, chunk: int = 500_000) -> None:
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {p}" for p in PROPS] + ["end_header"]
    rng = np.random.default_rng(0)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode())
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            block = np.empty((m, len(PROPS)), dtype="<f4")
            block[:, 0:3] = rng.normal(0, 5, (m, 3))
            block[:, 3:6] = 0
            block[:, 6:9] = rng.normal(0, 1, (m, 3))
            block[:, 9:54] = rng.normal(0, 0.2, (m, 45))
            block[:, 54] = rng.normal(0, 2, m)
            block[:, 55:58] = rng.normal(-4, 0.5, (m, 3))
            q = rng.normal(0, 1, (m, 4))
            block[:, 58:62] = q / np.linalg.norm(q, axis=1, keepdims=True)
            fh.write(block.tobytes())


_PRELUDE = textwrap.dedent("""
    import sys, time
    def status(key):
        for line in open('/proc/self/status'):
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    import torch, numpy, photoreg, photoreg.cli, photoreg.io
    from photoreg.geometry.sim3 import Sim3
    from photoreg.geometry.transform import transform_model
    from photoreg.io import load_model, save_model
    base = status('VmRSS:')
    T = Sim3.from_params(0.7, [0.3, -1.2, 2.0], [1.0, 2.0, 3.0])
    src, dst = sys.argv[1], sys.argv[2]
    t0 = time.perf_counter()
""")
_STEPS = {
    "api": "save_model(T.apply_to_model(load_model(src)), dst)",
    "api_inplace": "save_model(transform_model(load_model(src), T, inplace=True), dst)",
    "cli": "rc = photoreg.cli.main(['transform', src, dst, '--scale', '2.0137527', '--rotvec', '0.3,-1.2,2.0', "
           "'--translate', '1,2,3'])\nassert rc == 0, rc",
}
_EPILOGUE = "\nprint(base, status('VmHWM:'), time.perf_counter() - t0)\n"


def measure(step: str, src: Path, dst: Path) -> dict:
    if dst.exists():
        dst.unlink()
    code = _PRELUDE + _STEPS[step] + _EPILOGUE
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code, str(src), str(dst)], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        return {"step": step, "error": (out.stderr or out.stdout).strip().splitlines()[-1]}
    base, peak, wall = out.stdout.split()[-3:]
    return {"step": step, "baseline": int(base), "peak": int(peak), "wall_s": float(wall),
            "output_bytes": dst.stat().st_size}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5_000_000)
    ap.add_argument("--steps", default=",".join(_STEPS))
    ap.add_argument("--keep", action="store_true", help="keep the generated files")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "transform_5m.md"))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="photoreg_5m_", dir="/tmp"))
    src, dst = tmp / "in.ply", tmp / "out.ply"
    t0 = time.perf_counter()
    generate(src, args.n)
    size = src.stat().st_size
    print(f"generated {args.n:,} Gaussians, {size / 2**20:.0f} MiB in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    try:
        for step in args.steps.split(","):
            r = measure(step, src, dst)
            rows.append(r)
            print(r, flush=True)
    finally:
        if not args.keep:
            for p in (src, dst):
                p.unlink(missing_ok=True)
            tmp.rmdir()
    mib = lambda b: f"{b / 2**20:,.0f}"  # noqa: E731
    lines = [
        "# Peak memory: load + transform + save of a large degree-3 PLY",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared), CPU only. "
        f"{args.n:,} Gaussians, SH degree 3, 62 float32 properties: file {mib(size)} MiB. Each row is a fresh "
        "process; 'baseline' is its resident memory after importing torch and photoreg, 'peak' is VmHWM; "
        "'model peak' = peak - baseline, the part the model's data needs.",
        "",
        "| path | baseline (MiB) | peak (MiB) | model peak (MiB) | model peak / file size | time (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['step']} | error: {r['error']} | | | | |")
            continue
        lines.append(f"| {r['step']} | {mib(r['baseline'])} | {mib(r['peak'])} | {mib(r['peak'] - r['baseline'])} | "
                     f"{(r['peak'] - r['baseline']) / size:.2f} | {r['wall_s']:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
