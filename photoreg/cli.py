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


def registration_transforms_for(path, models) -> list:
    """The Sim3 of each of `models` (paths, in the order given) from a registration.json, which must
    list the same number of models in the same order (by file name)."""
    files, transforms = load_registration_transforms(path)
    if len(transforms) != len(models):
        raise InputError(path, f"has {len(transforms)} models but {len(models)} were given")
    for f, p in zip(files, models):
        if f and Path(f).name != Path(p).name:
            raise InputError(path, f"lists {Path(f).name} where {Path(p).name} was given "
                                   "(give the models in registration.json's order)")
    return transforms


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
EXIT_STATUS = """exit status:
  0    success
  1    internal error (a bug: PHOTOREG_DEBUG=1 shows the traceback)
  2    bad input: a one-line message naming the file or option
  3    registration failed (confidence below --min-confidence); no fused.ply unless --force
  4    models left out of the fused model (register with three or more models)
  130  interrupted (no partial output is left behind)"""

# Examples shown at the end of each command's --help (the command's name -> lines).
EXAMPLES: dict[str, str] = {
    "info": """photoreg info model.ply
  photoreg info scene.spz --json""",
    "transform": """photoreg transform in.ply out.ply --scale 2 --rotvec 0,0,1.5708 --translate 1,0,0
  photoreg transform in.ply out.ply --matrix aligned.json   # {"matrix": 4x4, upper 3x3 = s*R}""",
    "render": """photoreg render model.ply --cameras cameras.json --index 3 -o view.png
  photoreg render model.ply --cameras sparse/0 --width 256 --depth -o depth.png""",
    "convert": """photoreg convert model.ply model.spz
  photoreg convert scene.compressed.ply scene.ply
  photoreg convert model.ply model.compressed.ply""",
    "train": """photoreg train data/room -o room.ply                  # images/ + cameras.json, transforms.json,
                                                       # sparse/0 or poses_bounds.npy
  photoreg train data/room -o room.ply --iterations 500 --width 128 --max-gaussians 10000""",
    "register": """photoreg register a.ply b.ply -o out
  photoreg register a.ply b.ply --cameras-a a/cameras.json --cameras-b b/transforms.json -o out --report
  photoreg register a.ply b.ply --cameras-a llff/poses_bounds.npy -o out
  photoreg register m1.ply m2.ply m3.ply --cameras m1.ply=c1.json -o out
  photoreg register a.ply b.ply --coarse dust3r --dust3r-repo ~/dust3r \\
      --dust3r-checkpoint ~/DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth -o out""",
    "finetune": """photoreg finetune a.ply b.ply --data data_a --data data_b --registration out/registration.json -o tuned""",
    "demo": """photoreg demo -o demo_out
  photoreg demo --models 4 --layout chain --unrelated 1 -o demo_multi""",
    "align": """photoreg align model.ply --points gcp.csv -o georef.ply
  photoreg align model.ply --points two.csv --distance 12.5 -o metric.ply""",
    "view": """photoreg view a.ply b.ply --registration out/registration.json -o view.html
  photoreg view a.ply b.ply --registration out/registration.json --cameras a/cameras.json --cameras b/cameras.json -o view.html
  photoreg view model.spz -o model.html --max-points 50000""",
}


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's line breaks; appends "(default: X)" to an option's help when it has a
    meaningful default (not None, not a store_true/false flag) and the help does not say it already."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "%(default)" in h or "default:" in h or "(default" in h:
            return h
        d = action.default
        if d is None or d is argparse.SUPPRESS or isinstance(d, bool) or action.nargs == 0:
            return h
        if isinstance(d, (list, tuple)) and not d:
            return h
        return f"{h} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (exit 2); sub-command parsers inherit it."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*a, **kw)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


# --- options generated from a configuration dataclass --------------------------------------------
def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _scalar_parser(kind, name: str):
    def parse(text: str):
        t = text.strip()
        if kind is bool:
            low = t.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"{name}: expected true or false, got {text!r}")
        try:
            v = kind(t)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a {_type_name(kind)}, got {text!r}") from None
        if isinstance(v, float) and not _finite(v):
            raise argparse.ArgumentTypeError(f"{name}: expected a finite number, got {text!r}")
        return v
    return parse


def _option_value(text: str):
    """KEY=VALUE's value: a JSON number, true/false/null, list or object when it parses as one, else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _key_value(name: str):
    def parse(text: str):
        key, eq, value = text.partition("=")
        if not eq or not key.strip():
            raise argparse.ArgumentTypeError(f"{name}: expected KEY=VALUE, got {text!r}")
        return key.strip(), _option_value(value)
    return parse


def add_config_options(parser, cls, helps: dict, *, skip=(), rename=None, choices=None, title=None):
    """One command-line option per field of dataclass `cls` (generated: new fields appear by
    themselves). Each option defaults to None (= keep the dataclass's default, shown in the help);
    `config_from_args` builds the object. bool -> --name/--no-name, tuple -> comma-separated
    values, dict -> repeatable KEY=VALUE, X | None -> also "none". A field without an entry in
    `helps` still gets an option, with a generic help naming its type."""
    import dataclasses
    import typing

    rename = rename or {}
    choices = choices or {}
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(title or f"{cls.__name__} options") if title is not False else parser
    specs = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        tp = hints.get(f.name, str)
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        flag = "--" + rename.get(f.name, f.name.replace("_", "-"))
        dest = "cfg_" + cls.__name__ + "_" + f.name
        h = helps.get(f.name, f"{f.name} ({_type_name(tp)}) of {cls.__name__}")
        args = typing.get_args(tp)
        optional = type(None) in args
        base = [a for a in args if a is not type(None)] if args and typing.get_origin(tp) is not tuple else []
        kind = base[0] if len(base) == 1 else tp
        if f.name in choices:
            ch = list(choices[f.name])
            group.add_argument(flag, dest=dest, choices=ch, default=None,
                               help=f"{h} (default: {_show(default)})")
        elif kind is bool:
            group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                               help=f"{h} (default: {'on' if default else 'off'})")
        elif kind is dict or typing.get_origin(kind) is dict:
            group.add_argument(flag.rstrip("s") if flag.endswith("options") else flag, dest=dest,
                               action="append", type=_key_value(flag), metavar="KEY=VALUE", default=None,
                               help=f"{h}; repeatable, VALUE read as JSON when it is (default: none)")
        elif kind is tuple or typing.get_origin(kind) is tuple:
            elem = type(default[0]) if default else float
            group.add_argument(flag, dest=dest, type=_tuple_parser(elem, flag), default=None,
                               metavar=",".join([elem.__name__.upper()] * max(len(default or ()), 1)),
                               help=f"{h}; comma-separated (default: {_show(default)})")
        elif kind in (int, float, str):
            parse = _scalar_parser(kind, flag)
            if optional:
                inner = parse
                parse = lambda t, inner=inner: None if t.strip().lower() == "none" else inner(t)  # noqa: E731
            group.add_argument(flag, dest=dest, type=parse, default=None,
                               metavar=kind.__name__.upper() + ("|none" if optional else ""),
                               help=f"{h} (default: {_show(default)})")
        else:  # a type this generator does not know: a JSON value
            group.add_argument(flag, dest=dest, type=_option_value, default=None, metavar="JSON",
                               help=f"{h} (JSON; default: {_show(default)})")
        specs.append((f.name, dest))
    parser.set_defaults(**{"_cfg_fields_" + cls.__name__: specs})
    return specs


def _tuple_parser(elem, name: str):
    scalar = _scalar_parser(elem, name)

    def parse(text: str):
        vals = [scalar(v) for v in text.split(",") if v.strip()]
        if not vals:
            raise argparse.ArgumentTypeError(f"{name}: expected comma-separated values, got {text!r}")
        return tuple(vals)
    return parse


def _show(v) -> str:
    if isinstance(v, tuple):
        return ",".join(map(str, v)) if v else "none"
    if isinstance(v, bool):
        return "on" if v else "off"
    if v is None or v == {}:
        return "none"
    return str(v)


def config_from_args(cls, args, **overrides):
    """The dataclass `cls` with the fields given on the command line (add_config_options) set,
    after `overrides`; dict fields are updated key by key."""
    cfg = cls(**overrides)
    for name, dest in getattr(args, "_cfg_fields_" + cls.__name__, []):
        v = getattr(args, dest, None)
        if v is None:
            continue
        if isinstance(getattr(cfg, name), dict):
            d = dict(getattr(cfg, name))
            d.update(dict(v))
            v = d
        setattr(cfg, name, v)
    return cfg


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
    s.add_argument("model", help="model file (.ply, .compressed.ply, .splat, .spz)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("transform", help="apply a similarity transform x' = S R x + T to a model")
    s.add_argument("input", help="model file to read")
    s.add_argument("output", help="model file to write (format from its extension)")
    s.add_argument("--scale", type=float, help="uniform scale S (default: 1)")
    s.add_argument("--rotvec", help="rotation vector RX,RY,RZ in radians (default: 0,0,0)")
    s.add_argument("--translate", help="translation TX,TY,TZ (default: 0,0,0)")
    s.add_argument("--matrix", help='JSON file with a 4x4 "matrix" (upper 3x3 = s*R), e.g. registration.json\'s '
                                    'or photoreg align\'s; instead of --scale/--rotvec/--translate')
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_transform)

    s = sub.add_parser("render", help="render a model from one of its cameras")
    s.add_argument("model", help="model file")
    s.add_argument("--cameras", required=True, help="cameras.json, transforms.json, a COLMAP sparse model or "
                                                    "LLFF poses_bounds.npy")
    s.add_argument("--index", type=int, default=0, help="which camera of the file (0-based)")
    s.add_argument("-o", "--output", required=True, help="output image (.png)")
    s.add_argument("--depth", action="store_true", help="write a depth image instead of colour")
    s.add_argument("--width", type=int, help="render at this width (intrinsics scaled)")
    s.add_argument("--backend", default="auto", choices=BACKENDS, help="renderer")
    s.add_argument("--near", type=float, default=0.01, help="near plane distance (model units)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="accepted for symmetry: one render shows no progress")
    s.set_defaults(func=cmd_render)

    for register in _extra_commands():
        register(sub)
    p.epilog = "run 'photoreg COMMAND --help' for a command's options and examples\n\n" + EXIT_STATUS
    for name, sp in sub.choices.items():
        ex = EXAMPLES.get(name)
        sp.epilog = (f"examples:\n  {ex}\n\n" if ex else "") + EXIT_STATUS
    return p


def _extra_commands():
    """Commands defined next to the features they drive (registration, demo)."""
    from .io.commands import add_commands as add_io_commands  # convert

    from .training.commands import add_commands as add_train_commands  # train

    from .geometry.commands import add_commands as add_align_commands  # align

    from .view_commands import add_commands as add_view_commands  # view

    cmds = [add_io_commands, add_train_commands, add_align_commands, add_view_commands]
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
