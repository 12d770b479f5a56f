"""Command-line interface: parse, call the Python API, print, exit.

Exit status: 0 ok, 1 internal error, 2 bad input, 3 registration failed, 4 models left out,
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from .errors import InputError, PhotoregError


# --- small helpers -------------------------------------------------------------
def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(None, f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(map(_finite, vals)):
        raise InputError(None, f"{what} must be {n} comma-separated finite numbers, got {text!r}")
    return vals


def _finite(v: float) -> bool:
    return v == v and abs(v) != float("inf")


def check_output(path, inputs=(), overwrite: bool = False) -> Path:
    """Refuse to write over an input, or over an existing file without --overwrite."""
    path = Path(path)
    for p in inputs:
        if p is not None and Path(p).exists() and path.exists() and os.path.samefile(path, p):
            raise InputError(path, "output would overwrite an input file")
    if path.exists() and not overwrite:
        raise InputError(path, "output exists (use --overwrite to replace it)")
    if path.parent and not path.parent.exists():
        raise InputError(path, f"output directory {path.parent} does not exist")
    return path


def _sim3_from_json(path, where: str, value, prefix: str = ""):
    """A Sim3 from a JSON 4x4 "matrix" value (finite numbers, upper 3x3 = s*R), else an InputError."""
    from .geometry.sim3 import Sim3

    from .io.cameras import _matrix

    M = _matrix(path, where, value, "matrix", (4, 4))
    try:
        return Sim3.from_matrix(M)
    except (ValueError, TypeError, OverflowError) as e:
        raise InputError(path, f'{prefix}"matrix" is not a valid similarity transform: {e}') from None


def _load_sim3_json(path):
    from .io.cameras import _load_json

    data = _load_json(path)  # InputError for a missing, unreadable, non-UTF-8 or malformed file
    if not isinstance(data, dict) or "matrix" not in data:
        raise InputError(path, 'expected a JSON object with a 4x4 "matrix"')
    return _sim3_from_json(path, "transform", data["matrix"])


def load_registration_transforms(path) -> tuple[list, list]:
    """(file names, Sim3 into the first model's frame), one per model, from a registration.json
    (`photoreg register`)."""
    from .io.cameras import _load_json

    data = _load_json(path)
    models = data.get("models") if isinstance(data, dict) else None
    if not isinstance(models, list) or not models or not all(isinstance(m, dict) for m in models):
        raise InputError(path, 'expected a registration.json with a "models" list (written by photoreg register)')
    files, transforms = [], []
    for i, m in enumerate(models):
        if m.get("matrix") is None:
            raise InputError(path, f"model {i} ({m.get('file', '?')}) has no transform: it was not registered")
        files.append(m.get("file"))
        transforms.append(_sim3_from_json(path, f"model {i}", m["matrix"], prefix=f"model {i}: "))
    return files, transforms


def _print(args, text: str, payload=None):
    if getattr(args, "json", False):
        print(json.dumps(payload if payload is not None else {"message": text}, indent=2))
    else:
        print(text)


# --- commands --------------------------------------------------------------------
def _warn(lines) -> None:
    for line in lines:
        print(f"photoreg: warning: {line}", file=sys.stderr)


def cmd_info(args) -> int:
    from .io import load_model
    from .io.validate import check_model
    from .progress import StepBar
    from .stats import format_stats, model_stats

    with StepBar(["reading", "statistics"], not args.quiet) as bar:
        model = load_model(args.model)
        bar.advance()
        stats = model_stats(model)
        check = check_model(model, args.model)
        bar.advance()
    stats["validation"] = check.to_dict()
    text = format_stats(stats)
    if check.dropped:
        text += f"\nWould be dropped  {check.dropped:,} ({check.drop_summary()}) by transform/register"
    _print(args, f"{args.model}\n{text}", {"file": str(args.model), **stats})
    return 0


def cmd_transform(args) -> int:
    from .geometry.sim3 import Sim3
    from .io import load_model, save_model

    if args.matrix is not None and (args.scale is not None or args.rotvec is not None
                                    or args.translate is not None):
        raise InputError(None, "give either --matrix or --scale/--rotvec/--translate, not both")
    if args.matrix is not None:
        T = _load_sim3_json(args.matrix)
    else:
        scale = 1.0 if args.scale is None else args.scale
        if not (_finite(scale) and scale > 0):
            raise InputError(None, f"--scale must be a positive finite number, got {scale}")
        rotvec = _floats(args.rotvec, 3, "--rotvec") if args.rotvec is not None else [0.0, 0.0, 0.0]
        t = _floats(args.translate, 3, "--translate") if args.translate is not None else [0.0, 0.0, 0.0]
        import math

        T = Sim3.from_params(math.log(scale), rotvec, t)
    out = check_output(args.output, [args.input], args.overwrite)
    from .geometry.transform import transform_model
    from .io.validate import clean_model
    from .progress import StepBar

    with StepBar(["reading", "checking", "transforming", "writing"], not args.quiet) as bar:
        model = load_model(args.input)
        bar.advance()
        model, check = clean_model(model, args.input)
        bar.advance()
        model = transform_model(model, T, inplace=True)  # in place: one copy of the model in memory
        bar.advance()
        save_model(model, out)
        bar.advance()
    _warn(check.messages())
    _print(args, f"wrote {out} ({len(model)} Gaussians, {T})", {"output": str(out), **T.to_dict()})
    return 0


def cmd_render(args) -> int:
    import numpy as np
    import torch
    from PIL import Image

    from .io import load_model, read_cameras
    from .rendering import gsplat_backend, render

    if args.width is not None and args.width <= 0:
        raise InputError(None, f"--width must be a positive number of pixels, got {args.width}")
    if not (_finite(args.near) and args.near > 0):
        raise InputError(None, f"--near must be a positive finite distance, got {args.near}")
    if args.backend == "gsplat" and not gsplat_backend.available():
        raise InputError(None, "--backend gsplat needs a CUDA GPU and the gsplat package "
                               "(pip install -e '.[cuda]')")
    cams = read_cameras(args.cameras)
    if not 0 <= args.index < len(cams):
        raise InputError(args.cameras, f"camera index {args.index} out of range (file has {len(cams)} cameras)")
    out = check_output(args.output, [args.model, args.cameras], args.overwrite)
    model = load_model(args.model)
    cam = cams[args.index]
    if args.width is not None:
        cam = cam.resized(args.width)
    with torch.no_grad():
        r = render(model, cam, backend=args.backend, near=args.near)
    if args.depth:
        d = r.depth.numpy()
        valid = r.alpha.numpy() > 0.5
        lo, hi = (np.percentile(d[valid], [1, 99]) if valid.any() else (0.0, 1.0))
        img = np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1)
        img = (np.where(valid, 1 - img, 0) * 255).astype(np.uint8)
    else:
        img = (r.rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    from .io.safe import atomic_save_image

    atomic_save_image(Image.fromarray(img), out)
    _print(args, f"wrote {out} ({cam.width}x{cam.height}, camera {args.index} {cam.name!r})", {"output": str(out)})
    return 0


# --- parser ------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (exit 2); sub-command parsers inherit it."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


# Options whose value may start with '-' (a negative number or a list such as -0.3,1,2), which
# argparse would otherwise take for an option: `--rotvec -0.3,1,2` -> `--rotvec=-0.3,1,2`.
_NUMERIC_OPTIONS = {"--scale", "--rotvec", "--translate", "--near", "--width", "--index"}
_NEGATIVE_VALUE = re.compile(r"-(\d|\.\d|inf|nan)", re.IGNORECASE)


def _join_negative_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            return out + argv[i:]
        if (a in _NUMERIC_OPTIONS and i + 1 < len(argv)
                and _NEGATIVE_VALUE.match(argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    from .rendering import BACKENDS

    p = _Parser(prog="photoreg", description="Register and fuse 3D Gaussian Splatting models.")
    p.add_argument("--version", action="version", version=f"photoreg {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("info", help="summarise a model file")
    s.add_argument("model")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("transform", help="apply a similarity transform x' = S R x + T to a model")
    s.add_argument("input")
    s.add_argument("output")
    s.add_argument("--scale", type=float)
    s.add_argument("--rotvec", help="rotation vector RX,RY,RZ in radians")
    s.add_argument("--translate", help="translation TX,TY,TZ")
    s.add_argument("--matrix", help='JSON file with a 4x4 "matrix" (upper 3x3 = s*R)')
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--json", action="store_true")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_transform)

    s = sub.add_parser("render", help="render a model from one of its cameras")
    s.add_argument("model")
    s.add_argument("--cameras", required=True, help="cameras.json, transforms.json or a COLMAP sparse model")
    s.add_argument("--index", type=int, default=0)
    s.add_argument("-o", "--output", required=True, help="output image (.png)")
    s.add_argument("--depth", action="store_true", help="write a depth image instead of colour")
    s.add_argument("--width", type=int, help="render at this width (intrinsics scaled)")
    s.add_argument("--backend", default="auto", choices=BACKENDS)
    s.add_argument("--near", type=float, default=0.01)
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--json", action="store_true")
    s.add_argument("--quiet", action="store_true", help="accepted for symmetry: one render shows no progress")
    s.set_defaults(func=cmd_render)

    for register in _extra_commands():
        register(sub)
    return p


def _extra_commands():
    """Commands defined next to the features they drive (registration, demo)."""
    from .io.commands import add_commands as add_io_commands  # convert

    from .training.commands import add_commands as add_train_commands  # train

    cmds = [add_io_commands, add_train_commands]
    try:
        from .registration.commands import add_commands

        cmds.append(add_commands)
    except ImportError:
        pass
    return cmds


def _version() -> str:
    from . import __version__

    return __version__


def main(argv=None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(_join_negative_values(argv))
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except PhotoregError as e:
        print(f"photoreg: error: {e}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:  # e.g. `photoreg info x.ply --json | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("photoreg: interrupted; no partial output was left behind", file=sys.stderr)
        return 130
    except Exception as e:  # never a traceback for the user; PHOTOREG_DEBUG=1 shows it
        if os.environ.get("PHOTOREG_DEBUG"):
            raise
        print(f"photoreg: internal error: {type(e).__name__}: {e} (set PHOTOREG_DEBUG=1 for details)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
