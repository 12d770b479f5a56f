"""Fusion with the true transform (so only the fusion differs), per held-out view, and the
fine-tune's drift from the truth.

    python benchmarks/fusion.py [--scenes demo,snowmiku_plush,fox,mold_gold_cape] [--finetune N] [--out benchmarks/results/fusion]
    python benchmarks/fusion.py --add distill      # one more column on the rows already in fusion.json

Columns: A alone, B alone (placed by the truth), concat (the paper's fusion, the default without
cameras), visibility (the default with cameras for larger pairs and more models), select (fusion/select.py,
with both models' cameras: the default for a pair of at most 100k Gaussians in all), distill (fusion/distill.py:
select's Gaussians fitted to each model's own renders at its own cameras, `--fuse distill`), select without
cameras (viewpoints chosen as registration chooses them),
select + colour harmonisation (fusion/harmonise.py), and the upper bound (one model trained
on all training images) when benchmarks/paper_table.py has it cached (else n/a; the demo has none:
its references are renders of the full scene). Per-view PSNR of every column is in the JSON.

Diagnosis per row: the views where concat / visibility fall below the better single model, the
number of Gaussians of each model the other's cameras see through (free-space floaters, the
visibility rule's test), the per-channel colour affine between the two models' renders on the
overlap (exposure / white balance), and images of the two worst views of visibility fusion against
the better single model (benchmarks/results/fusion_diag/: truth | better single | concat | visibility
| select | |visibility - truth| x4).

Fine-tune drift (--finetune N > 0): training/finetune.py started from the truth, and from the
truth moved by a fixed error (1 deg, 1 %, 0.5 % of the extent: the size of the registrations'
errors in the paper table) as a stand-in for a registration; rotation / scale / translation error
after. Phase 2 of the fine-tune (the Gaussians) cannot move a transform, so the drift is measured
with N transform steps and 0 Gaussian steps.

Real scenes use the paper-table models (cached by benchmarks/paper_table.py; a row whose models are
not cached is skipped and named, never trained here). Writes fusion.md and fusion.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import paper_table as pt  # noqa: E402
from notes import write_keeping_notes  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from photoreg.eval.metrics import psnr, transform_errors  # noqa: E402
from photoreg.geometry.rotation import rotvec_to_matrix  # noqa: E402
from photoreg.geometry.sim3 import Sim3  # noqa: E402
from photoreg.model import GaussianModel  # noqa: E402
from photoreg.fusion.fuse import fuse  # noqa: E402
from photoreg.fusion.visibility import surface_votes, visibility_keep  # noqa: E402,F401
from photoreg.rendering import render  # noqa: E402
from photoreg.training.data import TrainingData  # noqa: E402

HERE = Path(__file__).resolve().parent
COLUMNS = ["A", "B", "concat", "visibility", "select", "distill", "select_no_cameras", "select_harmonised"]
FUSIONS = {"concat": lambda cams: dict(mode="concat"), "visibility": lambda cams: dict(mode="visibility", cameras=cams),
           "select": lambda cams: dict(mode="select", cameras=cams), "distill": lambda cams: dict(mode="distill", cameras=cams),
           "select_no_cameras": lambda cams: dict(mode="select")}
LIMIT_DB = 0.5  # the per-view tolerance against the better single model
# fusion.md's hand-written notes follow this line; write() keeps them
NOTES_MARK = "<!-- generated above by benchmarks/fusion.py; the notes below are kept when it rewrites this file -->\n"


def cached_model(scene, part, indices, params):
    """The paper-table model if it is cached, else None (this benchmark trains nothing)."""
    import hashlib

    h = hashlib.sha1(json.dumps([scene, part, list(map(int, indices)), params], sort_keys=True).encode()).hexdigest()[:10]
    path = pt.CACHE / f"{scene}_{part}_{h}.ply"
    if path.is_file() and path.with_suffix(".json").is_file():
        return pt.load_model(path)
    return None


def cases(scenes, log):
    from photoreg.demo.run import make_demo_pair

    for scene in scenes:
        if scene == "demo":
            for ov in (0.1, 0.3, 0.6):
                d = make_demo_pair(ov, seed=0, n_gaussians=40000, width=256)
                with torch.no_grad():
                    imgs = [render(d["scene"], c, backend="numba").rgb for c in d["cams_test"]]
                    train = [[render(d["scene"], c, backend="numba").rgb for c in cams]
                             for cams in (d["cams_a"], [d["truth"].apply_to_camera(c) for c in d["cams_b"]])]
                datasets = (TrainingData(d["cams_a"], train[0]), TrainingData(d["cams_b"], train[1]))
                yield dict(case=f"demo {ov}", a=d["model_a"], b=d["model_b"], truth=d["truth"], cams_a=d["cams_a"],
                           cams_b=d["cams_b"], test_cams=d["cams_test"], test_imgs=imgs, upper=None,
                           datasets=datasets, extent=float(d["meta"]["extent"]))
            continue
        params = dict(pt.REAL[scene])
        data = pt.scene_data(scene, params["width"])
        sp = pt.make_splits(data.cameras)
        test_cams = [data.cameras[i] for i in sp["test"]]
        test_imgs = [data.images[i] for i in sp["test"]]
        upper = cached_model(scene, "all", sp["all"], params)
        a = cached_model(scene, "A", sp["A"], params)
        pts = torch.stack([c.center for c in data.cameras])
        cam_extent = float((pts.max(0).values - pts.min(0).values).norm())
        for level in pt.SPLITS:
            b = cached_model(scene, f"B_{level}", sp[f"B_{level}"], params)
            if a is None or b is None:
                log(f"[{scene} {level}] models not cached ({params['iterations']} iterations): row not run")
                continue
            # B in its own frame, as in the paper table (a random Sim(3)); the truth maps it back
            from photoreg.demo.scene import random_sim3

            s, R, t = random_sim3(1000 + list(pt.SPLITS).index(level), extent=cam_extent)
            G = Sim3(torch.tensor(s, dtype=torch.float64), R, t)
            cams_b = [G.apply_to_camera(data.cameras[i]) for i in sp[f"B_{level}"]]
            datasets = (data.subset(sp["A"]), TrainingData(cams_b, [data.images[i] for i in sp[f"B_{level}"]]))
            yield dict(case=f"{scene} {level}", a=a, b=G.apply_to_model(b), truth=G.inverse(),
                       cams_a=[data.cameras[i] for i in sp["A"]], cams_b=cams_b, test_cams=test_cams,
                       test_imgs=test_imgs, upper=upper, datasets=datasets, extent=cam_extent)


@torch.no_grad()
def per_view(model, cams, imgs):
    return [psnr(render(model, c, backend="numba").rgb, i) for c, i in zip(cams, imgs)]


def diagnose(c, fused: dict, views: dict, out_dir: Path) -> dict:
    """Where the fusions lose against the better single model (see the module docstring)."""
    from photoreg.io.safe import atomic_save_image
    from photoreg.fusion.harmonise import fit_colour_affine

    better = "A" if np.mean(views["A"]) >= np.mean(views["B"]) else "B"
    ref = np.array(views[better])
    out = {"better_single": better}
    for k in ("concat", "visibility"):
        gap = np.array(views[k]) - ref
        out[f"{k}_views_below_better_by_0.5dB"] = [int(i) for i in np.flatnonzero(gap < -LIMIT_DB)]
        out[f"{k}_worst_gap_db"] = float(gap.min())
    a, b = fused["A"], fused["B"]
    cams_b = [c["truth"].apply_to_camera(x) for x in c["cams_b"]]
    # free-space floaters: Gaussians of one model the other's cameras see through (its depth tests)
    floaters = {}
    for name, own, other_cams in (("B_in_A_free_space", b, c["cams_a"]), ("A_in_B_free_space", a, cams_b)):
        from photoreg.fusion.visibility import VISIBILITY_MARGIN

        other = a if own is b else b
        surf = []
        for cam in other_cams[::max(1, len(other_cams) // 16)]:
            cam = cam.resized(min(128, cam.width))
            r = render(other, cam, backend="numba")
            surf.append((cam, r.depth.double(), r.alpha.double()))
        mu = own.means.double()
        size = torch.exp(own.log_scales.double()).max(1).values
        _, _, front, seen = surface_votes(mu, size, surf, VISIBILITY_MARGIN)
        floaters[name] = {"count": int(((front >= 1) & (front >= 0.05 * seen)).sum()), "of": len(own)}
    out["free_space_gaussians"] = floaters
    col = fit_colour_affine(b, a, (c["cams_a"] + cams_b)[::4])
    out["colour_affine_B_to_A"] = col
    # images of the two worst views of visibility fusion against the better single model
    gap = np.array(views["visibility"]) - ref
    worst = [int(i) for i in np.argsort(gap)[:2]]
    out["images"] = []
    for i in worst:
        cam, img = c["test_cams"][i], c["test_imgs"][i]
        tiles = [img]
        for k in (better, "concat", "visibility", "select"):
            tiles.append(render(fused[k], cam, backend="numba").rgb.clamp(0, 1))
        tiles.append(((tiles[3] - img).abs() * 4).clamp(0, 1))
        strip = torch.cat([t.float() for t in tiles], 1)
        name = f"{c['case'].replace(' ', '_')}_view{i:02d}.png"
        from PIL import Image

        atomic_save_image(Image.fromarray((strip.numpy() * 255).round().astype(np.uint8)), out_dir / name)
        out["images"].append({"file": name, "view": i, "visibility_minus_better_db": float(gap[i])})
    return out


def finetune_drift(c, iterations: int) -> dict:
    from photoreg.training.finetune import FinetuneConfig, finetune

    truth = c["truth"]
    f64 = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    centre = truth.apply(c["b"].means.double()).mean(0)
    err = Sim3(f64(1.01), rotvec_to_matrix(f64([0.0, math.radians(1.0), 0.0])), f64([0.0, 0.0, 0.0]))
    C = Sim3(f64(1.0), torch.eye(3, dtype=torch.float64), centre)
    shift = Sim3(f64(1.0), torch.eye(3, dtype=torch.float64), f64([0.005 * c["extent"], 0.0, 0.0]))
    moved = shift @ C @ err @ C.inverse() @ truth
    out = {}
    for label, start in (("from_truth", truth), ("from_perturbed", moved)):
        t0 = time.perf_counter()
        res = finetune([c["a"], c["b"]], [None, start], list(c["datasets"]),
                       config=FinetuneConfig(iterations=0, transform_iterations=iterations))
        e0 = transform_errors(start, truth, c["b"].means, c["extent"])
        e1 = transform_errors(res.transforms[1], truth, c["b"].means, c["extent"])
        out[label] = {"start": e0, "end": e1, "seconds": time.perf_counter() - t0,
                      "phase1": res.config.get("phase1")}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="demo,snowmiku_plush,fox,mold_gold_cape")
    ap.add_argument("--finetune", type=int, default=150, metavar="N", help="transform steps of the drift check (0: off)")
    ap.add_argument("--out", default=str(HERE / "results" / "fusion"))
    ap.add_argument("--add", default="", metavar="COLUMNS",
                    help="compute only these fusion columns (e.g. distill) and add them to the rows already in "
                         "--out's JSON, which are otherwise left as they are")
    args = ap.parse_args(argv)
    if args.add:
        return add_columns(args)
    diag_dir = Path(args.out).parent / "fusion_diag"
    diag_dir.mkdir(parents=True, exist_ok=True)
    rows, skipped = [], []

    def log(msg):
        print(msg, flush=True)
        if "not run" in msg:
            skipped.append(msg)

    from photoreg.fusion.harmonise import apply_colour_affine, fit_colour_affine

    for c in cases(args.scenes.split(","), log):
        I, T = Sim3.identity(), c["truth"]
        b_placed = T.apply_to_model(c["b"])
        cams = [c["cams_a"], c["cams_b"]]
        fused, seconds, infos = {"A": c["a"], "B": b_placed}, {}, {}
        for label, kw in FUSIONS.items():
            t0 = time.perf_counter()
            infos[label] = {}
            fused[label] = fuse([c["a"], c["b"]], [I, T], info=infos[label], **kw(cams))
            seconds[label] = time.perf_counter() - t0
        cams_b = [T.apply_to_camera(x) for x in c["cams_b"]]
        col = fit_colour_affine(b_placed, c["a"], (c["cams_a"] + cams_b)[::4])
        if col is not None:  # the same selection, B's colours mapped onto A's on the overlap
            ka, kb = infos["select"]["keep"]
            hb = apply_colour_affine(b_placed, col["gain"], col["offset"])
            fused["select_harmonised"] = GaussianModel.concatenate([c["a"].subset(ka), hb.subset(kb)])
        views = {k: per_view(m, c["test_cams"], c["test_imgs"]) for k, m in fused.items()}
        upper = per_view(c["upper"], c["test_cams"], c["test_imgs"]) if c["upper"] is not None else None
        better = "A" if np.mean(views["A"]) >= np.mean(views["B"]) else "B"
        row = {"case": c["case"], "gaussians": [len(c["a"]), len(c["b"])],
               "psnr": {k: float(np.mean(v)) for k, v in views.items()},
               "upper_bound_psnr": float(np.mean(upper)) if upper is not None else None,
               "per_view": {**views, **({"upper_bound": upper} if upper is not None else {})},
               "better_single": better,
               "worst_gap_to_better_db": {k: float(np.min(np.array(v) - np.array(views[better])))
                                          for k, v in views.items()},
               "kept": {k: len(m) for k, m in fused.items()}, "seconds": seconds,
               "select_info": {k: {kk: vv for kk, vv in infos[k].items() if kk not in ("keep", "logits", "weights")}
                               for k in ("select", "select_no_cameras")}}
        row["diagnosis"] = diagnose(c, fused, views, diag_dir)
        if args.finetune and (c["case"].split()[0] != "demo" or c["case"] == "demo 0.3"):
            row["finetune_drift"] = finetune_drift(c, args.finetune)
        print(json.dumps({k: row[k] for k in ("case", "psnr", "worst_gap_to_better_db")}), flush=True)
        rows.append(row)
        write(args.out, rows, skipped)
    write(args.out, rows, skipped)
    return 0


def add_columns(args) -> int:
    """--add: the named fusion columns for every row already in the JSON (same cases, same models)."""
    labels = [x for x in args.add.split(",") if x]
    unknown = [x for x in labels if x not in FUSIONS]
    if unknown:
        raise SystemExit(f"--add: unknown column(s) {', '.join(unknown)} (one of {', '.join(FUSIONS)})")
    path = Path(args.out).with_suffix(".json")
    rows = json.loads(path.read_text())
    by_case = {r["case"]: r for r in rows}
    for c in cases(args.scenes.split(","), print):
        r = by_case.get(c["case"])
        if r is None:
            print(f"[{c['case']}] not in {path}: run without --add first", flush=True)
            continue
        cams = [c["cams_a"], c["cams_b"]]
        for label in labels:
            t0 = time.perf_counter()
            fused = fuse([c["a"], c["b"]], [Sim3.identity(), c["truth"]], **FUSIONS[label](cams))
            r["seconds"][label] = time.perf_counter() - t0
            v = per_view(fused, c["test_cams"], c["test_imgs"])
            r["per_view"][label], r["psnr"][label] = v, float(np.mean(v))
            r["kept"][label] = len(fused)
            r["worst_gap_to_better_db"][label] = float(np.min(np.array(v) - np.array(r["per_view"][r["better_single"]])))
            print(json.dumps({"case": r["case"], label: r["psnr"][label],
                              "worst gap": r["worst_gap_to_better_db"][label]}), flush=True)
        write(args.out, rows, [])
    return 0


def _f(x, fmt=".2f"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def write(out, rows, skipped):
    from photoreg.io.safe import atomic_write_text

    out = Path(out)
    lines = ["# Fusion with the true transform (`python benchmarks/fusion.py`)", "",
             f"Mean held-out PSNR (dB), 2 CPU cores (load at the end {os.getloadavg()[0]:.1f}). "
             "The defaults (`--fuse auto`, fuse.fusion_mode): select (fusion/select.py) for a pair with both "
             "models' cameras (visibility above 100k Gaussians in all, or for more models), concat without. "
             "Upper bound: one model trained on all training images "
             "(paper_table.py; n/a where it is not cached or, for the demo, not defined). Worst gap: the lowest per-view PSNR "
             "difference to the better single model (the issue asks for > -0.5 dB).", "",
             "| case | A | B | concat | visibility | select | distill | select, no cameras | select + colour | upper bound | "
             "worst gap: visibility / select / distill / no cameras |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, g = r["psnr"], r["worst_gap_to_better_db"]
        lines.append(f"| {r['case']} | " + " | ".join(_f(p.get(k)) for k in COLUMNS) + f" | {_f(r['upper_bound_psnr'])} | "
                     f"{_f(g['visibility'])} / {_f(g['select'])} / {_f(g.get('distill'))} / {_f(g['select_no_cameras'])} |")
    lines += ["", "## Diagnosis", ""]
    for r in rows:
        d = r["diagnosis"]
        col = d.get("colour_affine_B_to_A")
        lines.append(f"- {r['case']}: better single model {d['better_single']}; views > 0.5 dB below it: concat "
                     f"{d['concat_views_below_better_by_0.5dB']}, visibility {d['visibility_views_below_better_by_0.5dB']}; "
                     f"free-space Gaussians {json.dumps(d['free_space_gaussians'])}; colour affine B->A "
                     + ("n/a" if col is None else f"gain {[round(x, 3) for x in col['gain']]}, offset "
                        f"{[round(x, 3) for x in col['offset']]} (L1 {col['l1_before']:.4f} -> {col['l1_after']:.4f})")
                     + "; images " + ", ".join(i["file"] for i in d["images"]))
    if any("finetune_drift" in r for r in rows):
        lines += ["", "## Fine-tune drift (transform phase only; rotation deg / scale % / translation % of extent)", "",
                  "| case | from truth: end | perturbed: start | perturbed: end | chosen checkpoint (truth / perturbed) |",
                  "|---|---|---|---|---|"]
        for r in rows:
            if "finetune_drift" not in r:
                continue
            ft = r["finetune_drift"]
            fmt = lambda e: f"{e['rotation_deg']:.3f} / {100 * e['scale_rel']:.3f} / {100 * e['translation_frac']:.3f}"  # noqa: E731
            lines.append(f"| {r['case']} | {fmt(ft['from_truth']['end'])} | {fmt(ft['from_perturbed']['start'])} | "
                         f"{fmt(ft['from_perturbed']['end'])} | {ft['from_truth']['phase1']['chosen_step']} / "
                         f"{ft['from_perturbed']['phase1']['chosen_step']} |")
    if skipped:
        lines += ["", "Not run: " + "; ".join(skipped)]
    md = out.with_suffix(".md")
    write_keeping_notes(md, "\n".join(lines) + "\n", NOTES_MARK)
    atomic_write_text(out.with_suffix(".json"), json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    sys.exit(main())
