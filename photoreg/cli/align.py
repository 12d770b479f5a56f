"""`photoreg align MODEL --points FILE.csv -o OUT`: a model placed by known point pairs (e.g. surveyed
ground control points) or scaled by one known distance.

The CSV (comma-separated; blank lines and lines starting with '#' skipped; an optional header row, any
row whose first cell is not a number):

    x,y,z,X,Y,Z[,weight]   one pair per row: a point in the model's frame (x y z) and where it belongs
                           in the target frame (X Y Z); weight (default 1, >= 0) scales its influence
    x,y,z                  with --distance D: exactly two model points, D their true distance
                           (target columns, if present, are not used)

Three or more pairs fit the Sim(3) target = s R model + t by weighted Umeyama (RANSAC first from five
pairs on); two points and a distance give the pure scale D / |p1 - p0| about the origin."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from . import COMMAND_HELP
from ..errors import InputError


def cmd_align(args) -> int:
    from ..io import load_model, save_model
    from ..io.point_pairs import read_point_pairs
    from ..io.safe import atomic_write_text, check_output
    from ..io.validate import clean_model
    from ..geometry.sim3 import fit_sim3_points
    from ..geometry.transform import transform_model

    if args.distance is not None and not (math.isfinite(args.distance) and args.distance > 0):
        raise InputError(None, f"--distance must be a positive finite number, got {args.distance}")
    if args.threshold is not None and not (math.isfinite(args.threshold) and args.threshold > 0):
        raise InputError(None, f"--threshold must be a positive finite distance, got {args.threshold}")
    src, dst, w = read_point_pairs(args.points, distance=args.distance is not None)
    if args.distance is not None and len(src) != 2:
        raise InputError(args.points, f"--distance needs exactly two model points, the file has {len(src)} rows")
    out = check_output(args.output, [args.model, args.points], args.overwrite)
    matrix_out = Path(args.matrix_out) if args.matrix_out else out.with_name(out.name.split(".")[0] + ".align.json")
    check_output(matrix_out, [args.model, args.points, out], args.overwrite)
    if matrix_out.resolve() == out.resolve():
        raise InputError(matrix_out, "the matrix file and the model output are the same file")
    try:
        fit = fit_sim3_points(src, None if args.distance is not None else dst, w, distance=args.distance,
                              ransac=False if args.no_ransac else None, threshold=args.threshold, seed=args.seed)
    except ValueError as e:
        raise InputError(args.points, str(e)) from None
    T = fit.transform
    model, check = clean_model(load_model(args.model), args.model)
    model = transform_model(model, T, inplace=True)
    pairs = []
    for i in range(len(src)):
        entry = {"index": i, "model": src[i].tolist(), "weight": float(w[i]), "residual": float(fit.residuals[i]),
                 "inlier": bool(fit.inliers[i])}
        if dst is not None and args.distance is None:
            entry["target"] = dst[i].tolist()
        pairs.append(entry)
    doc = {**T.to_dict(), "method": fit.method, "rms": fit.rms, "threshold": fit.threshold,
           "model": str(Path(args.model).resolve()), "points": str(Path(args.points).resolve()),
           "distance": args.distance, "pairs": pairs}
    save_model(model, out)
    atomic_write_text(matrix_out, json.dumps(doc, indent=2) + "\n")
    for line in check.messages():
        print(f"photoreg: warning: {line}", file=sys.stderr)
    if args.json:
        print(json.dumps({**doc, "output": str(out), "matrix_file": str(matrix_out)}, indent=2))
        return 0
    lines = [f"fitted {T} to {len(src)} {'points and a distance' if fit.method == 'distance' else 'pairs'} "
             f"({fit.method}; rms residual {fit.rms:.6g}"
             + (f", inlier threshold {fit.threshold:.6g}" if fit.threshold else "") + ")"]
    for p in pairs:
        flag = "" if p["inlier"] else "  OUTLIER (not used)"
        lines.append(f"  pair {p['index']}: residual {p['residual']:.6g}{flag}")
    lines.append(f"wrote {out} ({len(model)} Gaussians) and {matrix_out} (photoreg transform --matrix reads it)")
    print("\n".join(lines))
    return 0


def add_commands(sub) -> None:
    s = sub.add_parser("align", help=COMMAND_HELP["align"],
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    s.add_argument("model", help="model file to place (.ply, .compressed.ply, .splat, .spz)")
    s.add_argument("--points", required=True, metavar="FILE.csv",
                   help="point pairs x,y,z,X,Y,Z[,weight] (model -> target), or with --distance two model points x,y,z")
    s.add_argument("-o", "--output", required=True, help="transformed model to write")
    s.add_argument("--distance", type=float, help="the true distance between the two model points (metric scale only)")
    s.add_argument("--matrix-out", metavar="FILE.json",
                   help="where to write the 4x4 matrix and per-pair residuals (default: OUTPUT's name with "
                        ".align.json)")
    s.add_argument("--threshold", type=float, help="RANSAC inlier distance in target units (default: 2.5 x the least-"
                                                   "median-of-squares scale of minimal 3-pair fits)")
    s.add_argument("--no-ransac", action="store_true", help="use every pair even when there are five or more")
    s.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="accepted for symmetry (align shows no progress)")
    s.set_defaults(func=cmd_align)
