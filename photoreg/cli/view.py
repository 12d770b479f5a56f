"""`photoreg view A.ply [B.ply ...] [--registration registration.json] [--cameras FILE ...] -o view.html`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import COMMAND_HELP
from ..errors import InputError


def cmd_view(args) -> int:
    from ..io.registration_file import registration_transforms_for
    from ..io.safe import check_output
    from ..geometry.sim3 import Sim3
    from ..io import load_model, read_cameras
    from ..io.safe import atomic_write_text
    from ..io.validate import clean_model
    from ..viewer import viewer_html

    if args.max_points < 1:
        raise InputError(None, f"--max-points must be at least 1, got {args.max_points}")
    out = check_output(args.output, list(args.models) + [args.registration, args.fused, *(args.cameras or [])],
                       args.overwrite)
    transforms = [Sim3.identity()] * len(args.models)
    fused_path = Path(args.fused) if args.fused else None
    if args.registration:
        transforms = registration_transforms_for(args.registration, args.models)
        guess = Path(args.registration).parent / "fused.ply"
        if fused_path is None and guess.is_file():
            fused_path = guess
    if args.cameras and len(args.cameras) > len(args.models):
        raise InputError(None, f"{len(args.cameras)} --cameras for {len(args.models)} models (one per model, in order)")
    layers, notes = [], []
    for p, T in zip(args.models, transforms):
        m, check = clean_model(load_model(p), p)
        notes += check.messages()
        layers.append((Path(p).name, T.apply_to_model(m)))
    if fused_path is not None:
        m, check = clean_model(load_model(fused_path), fused_path)
        notes += check.messages()
        layers.append((f"fused ({fused_path.name})", m))
    cams = []
    for k, f in enumerate(args.cameras or []):
        cams.append((Path(args.models[k]).name, [transforms[k].apply_to_camera(c) for c in read_cameras(f)]))
    page = viewer_html(layers, cams, title=args.title or "photoreg view: " + ", ".join(n for n, _ in layers),
                       max_points=args.max_points)
    atomic_write_text(out, page)
    for line in notes:
        print(f"photoreg: warning: {line}", file=sys.stderr)
    payload = {"output": str(out), "bytes": out.stat().st_size, "layers": [n for n, _ in layers],
               "cameras": [n for n, _ in cams]}
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(f"wrote {out} ({payload['bytes']:,} bytes; layers: {', '.join(payload['layers'])}"
              + (f"; cameras of {', '.join(payload['cameras'])}" if cams else "") + "); open it in a browser")
    return 0


def add_commands(sub) -> None:
    s = sub.add_parser("view", help=COMMAND_HELP["view"])
    s.add_argument("models", nargs="+", help="model files; with --registration, in registration.json's order")
    s.add_argument("--registration", help="registration.json of photoreg register: each model is shown moved into the "
                                          "first model's frame (and OUTDIR/fused.ply as its own layer when present)")
    s.add_argument("--fused", help="a fused model to show as its own layer (default: fused.ply beside --registration)")
    s.add_argument("--cameras", action="append", metavar="FILE",
                   help="cameras of a model (repeatable, in the models' order), drawn as frusta in the shared frame")
    s.add_argument("-o", "--output", required=True, help="HTML file to write")
    s.add_argument("--max-points", type=int, default=200_000,
                   help="at most this many splats in the page, shared among the layers (the most opaque kept)")
    s.add_argument("--title", help="page title (default: the layers' names)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="accepted for symmetry (view shows no progress)")
    s.set_defaults(func=cmd_view)
