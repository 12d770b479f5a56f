"""Failure detection: confidence on overlapping demo pairs against pairs that must not register.

    python benchmarks/confidence.py                 # 20 positive + 20 negative pairs (about 40 registrations)
    python benchmarks/confidence.py --positives 4 --negatives 4

Positive pairs: `make_demo_pair` over seeds 100.. (not the seeds the tests and demo_accuracy use, so the
threshold was not chosen on them) and overlaps cycling through 0.3, 0.4, 0.5, 0.6, registered with
each model's cameras.  Negative pairs: `make_negative_pair`, cycling through unrelated rooms / disjoint
parts of one room, each with and without cameras (without cameras registration picks viewpoints from
the geometry, as `photoreg register` does for a bare .ply).  Every pair goes through
`photoreg.register()` with the default configuration (threshold `min_confidence` = 0.5).

A positive counts as a success only when register() reports success; its error against the known
transform is reported too, so a "success" with a wrong transform would show.  Any negative reported
as a success, and any positive that fails, is listed with its seed, overlap/kind, confidence and
evidence.

Writes benchmarks/results/confidence.md and confidence.json (every run, rewritten after each run).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from photoreg.demo.run import make_demo_pair, make_negative_pair
from photoreg.eval.metrics import transform_errors
from photoreg.registration.pipeline import RegistrationConfig, register

OVERLAPS = (0.3, 0.4, 0.5, 0.6)
NEGATIVE_KINDS = (("unrelated", True), ("unrelated", False), ("disjoint", True), ("disjoint", False))
# a positive whose transform is off by more than this is a wrong answer, whatever register() says
WRONG = {"rotation_deg": 2.0, "translation_frac": 0.02, "scale_rel": 0.02}


def _run_one(kind: str, seed: int, overlap: float | None, with_cameras: bool) -> dict:
    t0 = time.perf_counter()
    if kind == "overlap":
        d = make_demo_pair(overlap, seed)
    else:
        d = make_negative_pair(kind, seed)
    gen = time.perf_counter() - t0
    ca, cb = (d["cams_a"], d["cams_b"]) if with_cameras else (None, None)
    t0 = time.perf_counter()
    r = register(d["model_a"], d["model_b"], ca, cb, config=RegistrationConfig())
    wall = time.perf_counter() - t0
    row = {"set": "positive" if kind == "overlap" else "negative", "kind": kind, "seed": seed,
           "overlap": overlap, "with_cameras": with_cameras, "success": bool(r.success),
           "confidence": float(r.confidence), "reason": r.reason, "evidence": r.evidence,
           "generation_s": gen, "registration_s": wall, "errors": None}
    if kind == "overlap" and r.transform is not None:
        row["errors"] = transform_errors(r.transform, d["truth"], d["model_b"].means, float(d["meta"]["extent"]))
        row["wrong_transform"] = any(row["errors"][k] > v for k, v in WRONG.items())
    return row


def _histogram(values: list[float], lo=0.0, hi=1.0, bins=10, width=40) -> list[str]:
    counts = [0] * bins
    for v in values:
        counts[min(bins - 1, max(0, int((v - lo) / (hi - lo) * bins)))] += 1
    top = max(counts) if counts and max(counts) else 1
    lines = []
    for i, c in enumerate(counts):
        a, b = lo + (hi - lo) * i / bins, lo + (hi - lo) * (i + 1) / bins
        lines.append(f"[{a:.1f}, {b:.1f}{']' if i == bins - 1 else ')'} {c:3d} {'#' * round(width * c / top)}")
    return lines


def summarize(runs: list[dict], threshold: float) -> str:
    pos = [r for r in runs if r["set"] == "positive"]
    neg = [r for r in runs if r["set"] == "negative"]
    lines = [
        "# Failure detection: confidence on overlapping and non-overlapping pairs",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, CPU only, "
        "shared with other jobs. Default `RegistrationConfig` (hypotheses from SIFT keypoints, features3d and "
        f"axes, one verifier, photometric refinement), threshold min_confidence = {threshold}. Demo scenes of 40k Gaussians; B under a random "
        "Sim(3) (scale log-uniform in [0.2, 5]).",
        "",
        "Positives: `make_demo_pair(overlap, seed)`, seeds 100.. (unseen by the tests and by the threshold choice), "
        f"overlaps cycling {', '.join(map(str, OVERLAPS))}, with cameras. Negatives: `make_negative_pair(kind, seed)`, "
        "seeds 200.., kinds cycling unrelated/disjoint x with/without cameras.",
        "",
        "| set | pairs | reported success | confidence min | median | max |",
        "|---|---|---|---|---|---|",
    ]
    for name, rs in (("overlapping (positive)", pos), ("unrelated / disjoint (negative)", neg)):
        c = [r["confidence"] for r in rs]
        if c:
            lines.append(f"| {name} | {len(rs)} | {sum(r['success'] for r in rs)} | {min(c):.3f} | "
                         f"{statistics.median(c):.3f} | {max(c):.3f} |")
    wrong = [r for r in pos if r.get("wrong_transform")]
    if pos:
        errs = [r["errors"] for r in pos if r["errors"]]
        if errs:
            lines += ["", f"Positive errors against the truth (max over {len(errs)}): rotation "
                      f"{max(e['rotation_deg'] for e in errs):.3f} deg, translation "
                      f"{100 * max(e['translation_frac'] for e in errs):.3f} % of the extent, scale "
                      f"{100 * max(e['scale_rel'] for e in errs):.3f} %; {len(wrong)} beyond "
                      f"{WRONG['rotation_deg']} deg / {100 * WRONG['translation_frac']:.0f} % / "
                      f"{100 * WRONG['scale_rel']:.0f} %."]
    for name, rs in (("positive", pos), ("negative", neg)):
        if rs:
            lines += ["", f"Confidence histogram, {name} pairs:", "", "```"]
            lines += _histogram([r["confidence"] for r in rs])
            lines += ["```"]
    bad = [r for r in pos if not r["success"] or r.get("wrong_transform")] + [r for r in neg if r["success"]]
    lines += ["", "## Misclassified pairs", ""]
    if not bad:
        lines.append("None.")
    for r in bad:
        what = (f"overlap {r['overlap']}" if r["set"] == "positive" else
                f"{r['kind']}, {'with' if r['with_cameras'] else 'without'} cameras")
        ev = ", ".join(f"{k} {v:.3g}" for k, v in r["evidence"].items())
        lines.append(f"- {r['set']} seed {r['seed']} ({what}): success={r['success']}, confidence "
                     f"{r['confidence']:.3f}, reason: {r['reason']}; evidence: {ev}"
                     + (f"; errors {r['errors']}" if r["errors"] else ""))
    lines += ["", "## Every run", "", "| set | seed | overlap / kind | cameras | success | confidence | weakest / reason | "
              "inliers | inlier ratio | overlap frac | residual ratio | coarse-refined deg | time (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        e = r["evidence"]
        what = r["overlap"] if r["set"] == "positive" else r["kind"]
        g = lambda k: f"{e[k]:.3g}" if k in e else "-"  # noqa: E731
        lines.append(f"| {r['set']} | {r['seed']} | {what} | {'yes' if r['with_cameras'] else 'no'} | {r['success']} | "
                     f"{r['confidence']:.3f} | {r['reason']} | {g('n_inliers')} | {g('inlier_ratio')} | "
                     f"{g('overlap_fraction')} | {g('residual_ratio')} | {g('coarse_refined_deg')} | "
                     f"{r['registration_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positives", type=int, default=20)
    ap.add_argument("--negatives", type=int, default=20)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "confidence"))
    ap.add_argument("--resume", action="store_true", help="keep the runs already in OUT.json, run only the rest")
    args = ap.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jobs = []
    for i in range(max(args.positives, args.negatives)):  # interleave, so a partial run has both sets
        if i < args.positives:
            jobs.append(("overlap", 100 + i, OVERLAPS[i % len(OVERLAPS)], True))
        if i < args.negatives:
            kind, cams = NEGATIVE_KINDS[i % len(NEGATIVE_KINDS)]
            jobs.append((kind, 200 + i, None, cams))
    runs = []
    if args.resume and out.with_suffix(".json").exists():
        runs = json.loads(out.with_suffix(".json").read_text())
    done = {(r["kind"], r["seed"], r["overlap"], r["with_cameras"]) for r in runs}
    threshold = RegistrationConfig().min_confidence
    for job in jobs:
        if job in done:
            continue
        row = _run_one(*job)
        runs.append(row)
        print(f"{row['set']:8s} seed {row['seed']} {job[0]} {job[2] or ''} cams={job[3]}: success={row['success']} "
              f"confidence {row['confidence']:.3f} ({row['reason']}) {row['registration_s']:.0f} s", flush=True)
        out.with_suffix(".json").write_text(json.dumps(runs, indent=1))
        out.with_suffix(".md").write_text(summarize(runs, threshold))
    print(summarize(runs, threshold))


if __name__ == "__main__":
    main()
