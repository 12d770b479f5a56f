"""How the fusion modes change the fused model's held-out images, with the true transform (so only
the fusion differs): concat (the paper's), resolve (smallest Gaussians per voxel) and visibility at
several depth margins (registration/fuse.py; how the default 0.1 was chosen: BENCHMARKS.md).

    python benchmarks/fusion.py [--scenes demo,snowmiku_plush,fox] [--out benchmarks/results/fusion]

Real scenes use the paper-table models (benchmarks/paper_table.py trains and caches them; without
the cache they are trained first) and its held-out images. Writes fusion.md and fusion.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import paper_table as pt  # noqa: E402
import torch  # noqa: E402

from photoreg.geometry.sim3 import Sim3  # noqa: E402
from photoreg.registration.fuse import fuse  # noqa: E402
from photoreg.rendering import render  # noqa: E402

MARGINS = (0.03, 0.1, 0.2)


def cases(scenes):
    from photoreg.demo.run import make_demo_pair

    for scene in scenes:
        if scene == "demo":
            for ov in (0.1, 0.3, 0.6):
                d = make_demo_pair(ov, seed=0, n_gaussians=40000, width=256)
                with torch.no_grad():
                    imgs = [render(d["scene"], c, backend="numba").rgb for c in d["cams_test"]]
                yield (f"demo {ov}", d["model_a"], d["model_b"], d["truth"], d["cams_a"], d["cams_b"], d["cams_test"],
                       imgs, None)
            continue
        params = dict(pt.REAL[scene])
        data = pt.scene_data(scene, params["width"])
        sp = pt.make_splits(data.cameras)
        test_cams = [data.cameras[i] for i in sp["test"]]
        test_imgs = [data.images[i] for i in sp["test"]]
        upper, _ = pt.trained_model(scene, "all", sp["all"], params)
        a, _ = pt.trained_model(scene, "A", sp["A"], params)
        bound = pt.image_metrics(upper, test_cams, test_imgs)["psnr"]
        for level in pt.SPLITS:
            b, _ = pt.trained_model(scene, f"B_{level}", sp[f"B_{level}"], params)
            yield (f"{scene} {level}", a, b, Sim3.identity(), [data.cameras[i] for i in sp["A"]],
                   [data.cameras[i] for i in sp[f"B_{level}"]], test_cams, test_imgs, bound)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="demo,snowmiku_plush,fox")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "fusion"))
    args = ap.parse_args(argv)
    rows = []
    for name, a, b, T, cams_a, cams_b, test_cams, test_imgs, bound in cases(args.scenes.split(",")):
        variants = [("concat", {}), ("resolve", {})] + [(f"visibility {m}", {"margin": m}) for m in MARGINS]
        row = {"case": name, "gaussians": len(a) + len(b), "upper_bound_psnr": bound}
        for label, kw in variants:
            mode = label.split()[0]
            t0 = time.perf_counter()
            fused = fuse([a, b], [Sim3.identity(), T], mode=mode,
                         cameras=[cams_a, cams_b] if mode == "visibility" else None, **kw)
            seconds = time.perf_counter() - t0
            row[label] = {**pt.image_metrics(fused, test_cams, test_imgs), "kept": len(fused), "seconds": seconds}
        print(json.dumps(row), flush=True)
        rows.append(row)
        write(args.out, rows)
    return 0


def write(out, rows):
    from photoreg.io.safe import atomic_write_text

    out = Path(out)
    labels = ["concat", "resolve"] + [f"visibility {m}" for m in MARGINS]
    lines = ["# Fusion modes with the true transform (`python benchmarks/fusion.py`)", "",
             f"Held-out PSNR (dB) / Gaussians kept, 2 CPU cores (load at the end {os.getloadavg()[0]:.1f}). "
             "Upper bound: the model trained on all training images (real scenes only).", "",
             "| case | Gaussians | upper bound | " + " | ".join(labels) + " |",
             "|---|---|---|" + "---|" * len(labels)]
    for r in rows:
        ub = "–" if r["upper_bound_psnr"] is None else f"{r['upper_bound_psnr']:.2f}"
        lines.append(f"| {r['case']} | {r['gaussians']} | {ub} | "
                     + " | ".join(f"{r[k]['psnr']:.2f} / {r[k]['kept']}" for k in labels) + " |")
    lines.append("")
    lines.append("Seconds for the visibility fusion (renders of each model from its cameras, then projections): "
                 + ", ".join(f"{r['case']} {r['visibility 0.1']['seconds']:.1f}" for r in rows) + ".")
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    atomic_write_text(out.with_suffix(".json"), json.dumps(rows, indent=1))


if __name__ == "__main__":
    sys.exit(main())
