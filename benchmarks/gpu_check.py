"""The gsplat (CUDA) backend checked against the numba CPU backend, then `register` on the GPU.

    python benchmarks/gpu_check.py            # needs CUDA and gsplat==1.5.3 (pip install -e ".[cuda]")
    python benchmarks/gpu_check.py --pairs demo,100k    # skip the 1M pair

Written to finish in under 8 minutes on one H100 (the 1M pair's generation is about a minute of
CPU; gsplat's first call may JIT-compile its CUDA kernels, timed and reported separately). Without
CUDA or gsplat it says so and exits with status 0, writing nothing.

1. Agreement on random scenes (SH degree 3, float32, 3 scenes x 2 image sizes): RGB, depth
   (expected depth where alpha > 0.5) and alpha from render(backend="gsplat") against
   render(backend="numba"), and the gradients of a fixed random weighting of the three images with
   respect to means, log-scales, quaternions, opacity logits and SH. Tolerances (gsplat and this
   compositor share the 3DGS rules -- EPS2D 0.3, alpha in [1/255, 0.99], the 1e-4 transmittance stop,
   pixel centres at +0.5 -- but differ in footprint radii and float32 summation order):
   - images: mean |difference| <= 2e-3 and 99.9th percentile <= 2e-2 (RGB, alpha); depth relative
     mean <= 2e-3;
   - gradients: cosine similarity >= 0.99 and relative L2 difference <= 0.1 per parameter group.
2. `photoreg register --backend gsplat` (CLI, process start to exit) on the demo, 100k and 1m pairs of
   benchmarks/speed.py, with errors against the truth; the issue's target is the 100k pair in < 2 s
   (register()'s own total, as the CLI's start-up is the same on any backend).
Writes benchmarks/results/gpu.md and gpu.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

IMG_MEAN, IMG_P999, DEPTH_REL, GRAD_COS, GRAD_REL = 2e-3, 2e-2, 2e-3, 0.99, 0.1
GPU = "cuda"


def _random_model(n, seed, device):
    import torch

    from photoreg.model import GaussianModel

    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.5, 1.0, 0.8]) + torch.tensor([0.0, 0.0, 5.0])
    quats = torch.randn(n, 4, generator=g)
    log_scales = torch.randn(n, 3, generator=g) * 0.4 - 3.0
    opacity_logits = torch.randn(n, generator=g)
    sh = torch.randn(n, 16, 3, generator=g) * 0.3
    m = GaussianModel(means, quats, log_scales, opacity_logits, sh)
    return m.to(device=device)


def agreement(report: dict) -> bool:
    import torch

    from photoreg.camera import Camera
    from photoreg.rendering import render

    rows, ok_all = [], True
    for seed in range(3):
        for w, h in ((128, 96), (256, 192)):
            cam = Camera.look_at((0.0, -0.5, 0.0), (0.0, 0.0, 5.0), (0.0, -1.0, 0.0), fov_deg=60, width=w, height=h)
            out, grads = {}, {}
            for backend, dev in (("numba", "cpu"), ("gsplat", GPU)):
                m = _random_model(20_000, seed, dev)
                params = [m.means, m.log_scales, m.quats, m.opacity_logits, m.sh]
                for p in params:
                    p.requires_grad_(True)
                r = render(m, cam, backend=backend, near=0.01)
                g = torch.Generator().manual_seed(100 + seed)
                wts = [torch.rand(x.shape, generator=g).to(dev) for x in (r.rgb, r.depth_accumulated, r.alpha)]
                loss = (wts[0] * r.rgb).sum() + 0.1 * (wts[1] * r.depth_accumulated).sum() + (wts[2] * r.alpha).sum()
                loss.backward()
                out[backend] = [x.detach().float().cpu() for x in (r.rgb, r.depth, r.alpha)]
                grads[backend] = [p.grad.detach().float().cpu().reshape(-1) for p in params]
            row = {"seed": seed, "size": f"{w}x{h}"}
            ok = True
            for k, name in ((0, "rgb"), (2, "alpha")):
                a, b = out["numba"][k], out["gsplat"][k]
                d = (a - b).abs().reshape(-1)
                row[f"{name}_mean"], row[f"{name}_p999"] = float(d.mean()), float(torch.quantile(d[:1_000_000], 0.999))
                ok &= row[f"{name}_mean"] <= IMG_MEAN and row[f"{name}_p999"] <= IMG_P999
            solid = (out["numba"][2] > 0.5) & (out["gsplat"][2] > 0.5)
            dn, dg = out["numba"][1][solid], out["gsplat"][1][solid]
            row["depth_rel_mean"] = float(((dn - dg).abs() / dn.clamp_min(1e-6)).mean()) if solid.any() else float("nan")
            ok &= row["depth_rel_mean"] <= DEPTH_REL
            for name, gn, gg in zip(("means", "log_scales", "quats", "opacity", "sh"), grads["numba"], grads["gsplat"]):
                cos = float(torch.nn.functional.cosine_similarity(gn, gg, dim=0))
                rel = float((gn - gg).norm() / gn.norm().clamp_min(1e-12))
                row[f"grad_{name}_cos"], row[f"grad_{name}_rel"] = cos, rel
                ok &= cos >= GRAD_COS and rel <= GRAD_REL
            row["ok"] = bool(ok)
            ok_all &= ok
            rows.append(row)
            print(f"[gpu_check] agreement {row}", flush=True)
    report["agreement"] = rows
    return ok_all


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", default="demo,100k,1m")
    ap.add_argument("--work", default="/tmp/photoreg-gpu")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "gpu"))
    args = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("[gpu_check] no CUDA device: nothing measured, nothing written (the GPU path stays unmeasured)")
        return 0
    try:
        import gsplat  # noqa: F401
    except Exception as e:  # noqa: BLE001
        print(f"[gpu_check] gsplat is not importable ({e}): pip install -e '.[cuda]'; nothing written")
        return 0
    import speed  # benchmarks/speed.py: the same pairs, the same CLI runner

    report = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__, "gsplat": gsplat.__version__,
              "date": time.strftime("%Y-%m-%d %H:%M")}
    t0 = time.perf_counter()
    from photoreg.camera import Camera
    from photoreg.rendering import render

    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, 5.0), (0.0, -1.0, 0.0), width=64, height=48)
    render(_random_model(100, 0, "cuda"), cam, backend="gsplat")  # first call: gsplat may JIT-compile
    torch.cuda.synchronize()
    report["first_call_s"] = time.perf_counter() - t0
    print(f"[gpu_check] first gsplat call {report['first_call_s']:.1f} s", flush=True)
    report["agreement_ok"] = agreement(report)

    work = Path(args.work)
    pairs = speed.make_pairs([p for p in args.pairs.split(",") if p], work, sys.executable)
    report["register"] = {}
    for name, pair in pairs.items():
        rows = []
        for backend in ("gsplat", "gsplat"):  # the second run is the one kept (warm)
            r = _run_with_backend(pair, work / f"out-{name}", ["--backend", backend])
            r["errors"] = speed.errors(r.get("matrix"), pair)
            rows.append(r)
            print(f"[gpu_check] register {name}: wall {r['wall_s']:.1f} s, register() "
                  f"{r.get('timings', {}).get('total', float('nan')):.2f} s, errors {r['errors']}", flush=True)
        report["register"][name] = {"runs": rows, "sizes": json.loads((pair / "truth.json").read_text())}
    Path(args.out + ".json").write_text(json.dumps(report, indent=1))
    Path(args.out + ".md").write_text(render_md(report))
    print(render_md(report))
    return 0


def _run_with_backend(pair: Path, out: Path, extra: list) -> dict:
    import subprocess

    import speed

    cmd = [sys.executable, "-c", speed.CLI, "register", str(pair / "model_a.ply"), str(pair / "model_b.ply"),
           "-o", str(out), "--overwrite", "--quiet", *extra]
    if (pair / "cameras_a.json").exists():
        cmd += ["--cameras-a", str(pair / "cameras_a.json"), "--cameras-b", str(pair / "cameras_b.json")]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=speed._env(ROOT), capture_output=True, text=True, cwd=speed.NEUTRAL)
    row = {"wall_s": time.perf_counter() - t0, "returncode": p.returncode}
    doc = out / "registration.json"
    if doc.exists():
        reg = json.loads(doc.read_text())
        row["timings"] = reg.get("timings", {})
        row["matrix"] = reg["models"][1]["matrix"] if reg.get("models") else None
        row["success"] = reg.get("success")
    else:
        row["stderr"] = p.stderr[-2000:]
    return row


def render_md(rep: dict) -> str:
    L = [f"# gsplat backend on {rep['device']} (torch {rep['torch']}, gsplat {rep['gsplat']}, {rep['date']})", "",
         f"`python benchmarks/gpu_check.py`. First gsplat call (JIT compile if any): {rep['first_call_s']:.1f} s.", "",
         "## Agreement with the numba backend (20k random Gaussians, SH degree 3)", "",
         f"Tolerances: image mean |diff| <= {IMG_MEAN}, 99.9th percentile <= {IMG_P999}; depth relative mean <= "
         f"{DEPTH_REL}; gradients cosine >= {GRAD_COS} and relative L2 <= {GRAD_REL}. "
         f"All within: **{'yes' if rep['agreement_ok'] else 'NO'}**.", "",
         "| scene | size | RGB mean / p99.9 | alpha mean / p99.9 | depth rel | grad cos (means, scales, quats, opacity, SH) | ok |",
         "|---|---|---|---|---|---|---|"]
    for r in rep["agreement"]:
        cos = ", ".join(f"{r[f'grad_{k}_cos']:.4f}" for k in ("means", "log_scales", "quats", "opacity", "sh"))
        L.append(f"| {r['seed']} | {r['size']} | {r['rgb_mean']:.1e} / {r['rgb_p999']:.1e} | {r['alpha_mean']:.1e} / "
                 f"{r['alpha_p999']:.1e} | {r['depth_rel_mean']:.1e} | {cos} | {'yes' if r['ok'] else 'NO'} |")
    L += ["", "## `photoreg register --backend gsplat` (second of two runs)", "",
          "| pair | Gaussians A / B | process wall s | register() s | views | retrieval | refine | errors |",
          "|---|---|---|---|---|---|---|---|"]
    for name, res in rep["register"].items():
        r, sz = res["runs"][-1], res["sizes"]
        t = r.get("timings", {})
        e = r.get("errors")
        err = f"{e['rot_deg']:.3f} deg / {e['trans_pct']:.3f} % / {e['scale_pct']:.3f} %" if e else "failed"
        L.append(f"| {name} | {sz['n_a']:,} / {sz['n_b']:,} | {r['wall_s']:.1f} | {t.get('total', float('nan')):.2f} | "
                 f"{t.get('views', 0):.2f} | {t.get('retrieval', 0):.2f} | {t.get('refine', 0):.2f} | {err} |")
    r100 = rep["register"].get("100k")
    if r100:
        tot = r100["runs"][-1].get("timings", {}).get("total", float("nan"))
        L += ["", f"Target: the 100k pair in < 2 s: register() took {tot:.2f} s "
                  f"({'met' if tot < 2 else 'missed'}). The photometric refinement's forward-mode Jacobian "
                  f"(rendering/jvp.py) runs on the CPU whatever the backend."]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
