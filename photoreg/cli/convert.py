"""`photoreg convert`: model format conversion, chosen by the file extensions."""

from __future__ import annotations

import json
import os

from . import COMMAND_HELP
from ..errors import InputError

# What each output format cannot keep, to tell the user.
_LOSSES = {
    ".splat": "8-bit colour/opacity/rotation, SH degrees 1-3 and extra properties dropped",
    ".spz": "quantised (24-bit positions, 8-bit scales/colour/opacity/SH, 32-bit rotation), "
            "extra properties dropped",
    ".compressed.ply": "quantised per chunk of 256 (11-10-11-bit positions and log-scales, 8-bit colour/opacity/SH, "
                       "32-bit rotation), Morton order, extra properties dropped",
}


def _out_ext(path: str) -> str:
    from ..io import _format, MODEL_FORMATS

    _format(path)  # InputError for an unknown extension
    name = os.path.basename(path).lower()
    return next(e for e in sorted(MODEL_FORMATS, key=len, reverse=True) if name.endswith(e))


def cmd_convert(args) -> int:
    from ..io.safe import check_output
    from ..io import load_model, save_model

    ext = _out_ext(args.output)
    out = check_output(args.output, [args.input], args.overwrite)
    from ..progress import StepBar

    with StepBar(["reading", "writing"], not args.quiet) as bar:
        model = load_model(args.input)
        bar.advance()
        if ext == ".spz":
            from ..io.spz import write_spz

            write_spz(model, out, version=args.spz_version)
        else:
            if args.spz_version != 4:
                raise InputError(None, f"--spz-version is for .spz output, not {ext}")
            save_model(model, out)
        bar.advance()
    degree_out = 0 if ext == ".splat" else model.sh_degree
    payload = {"input": str(args.input), "output": str(out), "format": ext, "gaussians": len(model),
               "sh_degree_in": model.sh_degree, "sh_degree_out": degree_out,
               "bytes": os.path.getsize(out), "precision": _LOSSES.get(ext, "float32, lossless")}
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(f"wrote {out} ({len(model):,} Gaussians, SH degree {model.sh_degree}"
              + (f" -> {degree_out}" if degree_out != model.sh_degree else "")
              + f", {payload['bytes']:,} bytes; {payload['precision']})")
    return 0


def add_commands(sub) -> None:
    s = sub.add_parser("convert", help=COMMAND_HELP["convert"])
    s.add_argument("input", help="model file (.ply, .compressed.ply, .splat, .spz, .sog or a SOG meta.json)")
    s.add_argument("output", help="output model file (.ply, .compressed.ply, .splat, .spz)")
    s.add_argument("--spz-version", type=int, choices=(3, 4), default=4,
                   help=".spz output: 4 (zstd streams; what splat-transform and Niantic's library write) or 3 "
                        "(gzip, for older readers)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_convert)
