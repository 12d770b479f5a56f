"""A model whose geometry is itself wrong: does register() refuse it, or report a wrong success?

    python benchmarks/wrong_geometry.py             # 3 random Sim(3)s, with and without cameras

snowmiku_plush's photos split as benchmarks/paper_table.py splits them: A (its "A" photos, trained from
the capture's SfM points, paper_table's cached model) against B trained from random points (its "B_low"
photos, the same 700 iterations / 128 px, `TrainingData.points` left out: `photoreg train --no-points`).
Trained without the points, B's surfaces sit in the wrong place (the issue's case: reported a success at
6.2 deg / 27 % scale error). B is moved by a random Sim(3) (eval.pairs.random_sim3) per seed and
registered with both models' cameras and without. Any reported success is printed as such with its
errors against the truth; the right outcome is a refusal. Writes benchmarks/results/wrong_geometry.md/json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import numpy as np  # noqa: E402

import paper_table as pt  # noqa: E402
from speed import machine_meta, short_commit, write_results  # noqa: E402
from photoreg.eval.pairs import errors, random_sim3, robust_extent  # noqa: E402
from photoreg.geometry.transform import transform_model  # noqa: E402
from photoreg.io import load_model, save_model  # noqa: E402
from photoreg.registration.pipeline import RegistrationConfig, register  # noqa: E402

SCENE = "snowmiku_plush"


def random_init_model(data, indices, params):
    """B trained from random points (cached beside paper_table's models)."""
    from photoreg.training import TrainConfig, train_model

    path = pt.CACHE / f"{SCENE}_B_low_random_init_{params['iterations']}_{params['width']}.ply"
    if path.is_file():
        return load_model(path)
    d = dataclasses.replace(data.subset(indices), points=None, colors=None)
    res = train_model(d, TrainConfig(iterations=params["iterations"], max_gaussians=params["max_gaussians"], seed=0))
    print(f"[wrong_geometry] B: {res.config['init']}, {len(res.model)} Gaussians", file=sys.stderr)
    pt.CACHE.mkdir(parents=True, exist_ok=True)
    save_model(res.model, path)
    return res.model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default=str(HERE / "results" / "wrong_geometry"))
    args = ap.parse_args(argv)
    params = pt.REAL[SCENE]
    data = pt.scene_data(SCENE, params["width"])
    splits = pt.make_splits(data.cameras)
    ia, ib = splits["A"], splits["B_low"]
    a, _ = pt.trained_model(SCENE, "A", ia, params, log=lambda *x: print(*x, file=sys.stderr))
    b = random_init_model(data, ib, params)
    rows, extent = [], robust_extent(a.means)
    for seed in range(args.seeds):
        G = random_sim3(np.random.default_rng(seed), extent)  # A's frame -> B's own
        moved = transform_model(b, G)
        for cameras in (True, False):
            ca = [data.cameras[i] for i in ia] if cameras else None
            cb = [G.apply_to_camera(data.cameras[i]) for i in ib] if cameras else None
            r = register(a, moved, ca, cb, config=RegistrationConfig())
            e = errors(r.transform, G.inverse(), moved.means, extent) if r.transform is not None else None
            rows.append({"seed": seed, "cameras": cameras, "reported_success": bool(r.success),
                         "confidence": float(r.confidence), "reason": r.reason, "errors": e, "evidence": r.evidence})
            print(f"[wrong_geometry] seed {seed} cameras={cameras}: success={r.success} conf={r.confidence:.2f} "
                  f"{r.reason}", file=sys.stderr, flush=True)
    lines = [f"# A model with wrong geometry (benchmarks/wrong_geometry.py, {short_commit()})", "",
             f"{SCENE}: A ({len(ia)} photos, from the SfM points, {len(a):,} Gaussians) against B trained from random "
             f"points ({len(ib)} photos, {len(b):,} Gaussians), B moved by a random Sim(3) per seed. The right "
             "outcome is a refusal; errors are those of the transform register() returned, against the truth.", "",
             "| seed | cameras | reported success | confidence | reason | rotation deg | translation % | scale % |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = r["errors"] or {}
        lines.append(f"| {r['seed']} | {'yes' if r['cameras'] else 'no'} | {'**yes**' if r['reported_success'] else 'no'} "
                     f"| {r['confidence']:.2f} | {r['reason']} | {e.get('rot_deg', float('nan')):.2f} | "
                     f"{e.get('trans_pct', float('nan')):.2f} | {e.get('scale_pct', float('nan')):.2f} |")
    lines += ["", f"Reported successes: {sum(r['reported_success'] for r in rows)} of {len(rows)}."]
    write_results(args.out, machine_meta(commit=short_commit(), rows=rows), lines)


if __name__ == "__main__":
    main()
