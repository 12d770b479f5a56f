"""Demo accuracy and stage ablation: errors against the known Sim(3) over seeds and overlaps.

    python benchmarks/demo_accuracy.py                      # 10 seeds x overlaps 0.3, 0.5, all variants
    python benchmarks/demo_accuracy.py --seeds 3 --variants full

Writes benchmarks/results/demo_accuracy.md (the table) and demo_accuracy.json (every run).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from photoreg.demo.run import run_demo
from photoreg.registration.pipeline import RegistrationConfig

VARIANTS = {
    "full": dict(),
    "no_refine": dict(refine=False),
    "scale_on": dict(scale_stage="on"),
    "colour_only_refine": dict(depth_weight=0.0),
}
LIMITS = {"rotation_deg": 0.2, "translation_frac": 0.005, "scale_rel": 0.005}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--overlaps", default="0.3,0.5")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--ablation-seeds", type=int, default=5, help="seeds for the variants other than 'full'")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "demo_accuracy"))
    args = ap.parse_args()
    overlaps = [float(x) for x in args.overlaps.split(",")]
    variants = args.variants.split(",")
    runs = []
    for variant in variants:
        for overlap in overlaps:
            for seed in range(args.seeds if variant == "full" else min(args.seeds, args.ablation_seeds)):
                cfg = RegistrationConfig(**VARIANTS[variant])
                t0 = time.perf_counter()
                out = run_demo(overlap, seed, config=cfg)
                wall = time.perf_counter() - t0
                r = out["result"]
                e = out["errors"]
                row = {"variant": variant, "overlap": overlap, "seed": seed, "success": r.success,
                       "confidence": r.confidence, "wall_s": wall, "registration_s": r.timings.get("total"),
                       "final": e.get("final"), "coarse": e.get("coarse"), "psnr_fused": e.get("psnr_fused"),
                       "psnr_true": e.get("psnr_fused_with_true_transform")}
                ok = r.success and e.get("final") and all(e["final"][k] < v for k, v in LIMITS.items())
                row["within_limits"] = bool(ok)
                runs.append(row)
                f = e.get("final") or {}
                print(f"{variant:20s} overlap {overlap:.1f} seed {seed}: success={r.success} "
                      f"rot {f.get('rotation_deg', float('nan')):.3f} deg, trans {100 * f.get('translation_frac', float('nan')):.3f} %, "
                      f"scale {100 * f.get('scale_rel', float('nan')):.3f} %, {wall:.1f} s", flush=True)
    table = summarize(runs, variants, overlaps)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps(runs, indent=1))


def _stat(vals):
    vals = [v for v in vals if v is not None]
    if not vals:
        return "n/a"
    return f"{statistics.mean(vals):.3f} / {max(vals):.3f}"


def summarize(runs, variants, overlaps) -> str:
    lines = [
        "# Demo accuracy and stage ablation",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, CPU only. "
        "Each run: `photoreg demo` scene (40k Gaussians), two partial models (independent noise, drops, floaters), "
        "B under a random Sim(3) (scale log-uniform in [0.2, 5], uniform rotation), registered with the cameras of each model.",
        "",
        "Errors are mean / max over seeds; translation is the error at B's centroid as a % of the scene's bounding-box "
        "diagonal; 'within limits' counts runs with rotation < 0.2 deg, translation < 0.5 %, scale < 0.5 % and success.",
        "",
        "| variant | overlap | runs | success | within limits | rotation (deg) coarse | rotation (deg) final | "
        "translation (%) coarse | translation (%) final | scale (%) coarse | scale (%) final | PSNR fused / true-T (dB) | time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in variants:
        for o in overlaps:
            rs = [r for r in runs if r["variant"] == v and r["overlap"] == o]
            if not rs:
                continue
            g = lambda stage, k, mul=1.0: [r[stage][k] * mul if r[stage] else None for r in rs]  # noqa: E731
            psnr = [r["psnr_fused"] for r in rs if r["psnr_fused"] is not None]
            psnr_t = [r["psnr_true"] for r in rs if r["psnr_true"] is not None]
            lines.append(
                f"| {v} | {o:.1f} | {len(rs)} | {sum(r['success'] for r in rs)} | {sum(r['within_limits'] for r in rs)} | "
                f"{_stat(g('coarse', 'rotation_deg'))} | {_stat(g('final', 'rotation_deg'))} | "
                f"{_stat(g('coarse', 'translation_frac', 100))} | {_stat(g('final', 'translation_frac', 100))} | "
                f"{_stat(g('coarse', 'scale_rel', 100))} | {_stat(g('final', 'scale_rel', 100))} | "
                f"{statistics.mean(psnr) if psnr else float('nan'):.2f} / {statistics.mean(psnr_t) if psnr_t else float('nan'):.2f} | "
                f"{statistics.mean(r['wall_s'] for r in rs):.1f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
