"""Command-line interface: parse, call the Python API, print, exit. One module per command group
(COMMAND_MODULES, each with add_commands(subparsers)); nothing outside this package imports it.

Exit status: 0 ok, 1 internal error, 2 bad input, 3 registration failed, 4 models left out,
130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys

from ..errors import PhotoregError
from .options import Parser, join_negative_values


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
  photoreg register submaps/*.ply --engine ray --workers 2 -o map     # a fleet: resumable, rerun to resume
  photoreg register a.ply b.ply --coarse dust3r --dust3r-repo ~/dust3r \\
      --dust3r-checkpoint ~/DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth -o out""",
    "add": """photoreg register s0.ply s1.ply ... s15.ply --cameras s0.ply=c0.json ... --engine ray -o map
  photoreg add map s16.ply --cameras c16.json               # updates map/ in place
  photoreg add map s16.ply -o map2 --engine ray --ray-address 10.0.0.5:6379""",
    "finetune": """photoreg finetune a.ply b.ply --data data_a --data data_b --registration out/registration.json -o tuned""",
    "demo": """photoreg demo -o demo_out
  photoreg demo --models 4 --layout chain --unrelated 1 -o demo_multi""",
    "align": """photoreg align model.ply --points gcp.csv -o georef.ply
  photoreg align model.ply --points two.csv --distance 12.5 -o metric.ply""",
    "view": """photoreg view a.ply b.ply --registration out/registration.json -o view.html
  photoreg view a.ply b.ply --registration out/registration.json --cameras a/cameras.json --cameras b/cameras.json -o view.html
  photoreg view model.spz -o model.html --max-points 50000""",
}



# Every command: its module (each with add_commands(subparsers)) and its one-line help, here so that
# `photoreg --help` lists the commands without importing them (their options import torch: 2-3 s).
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("model", "summarise a model file"),
    "transform": ("model", "apply a similarity transform x' = S R x + T to a model"),
    "render": ("model", "render a model from one of its cameras"),
    "convert": ("convert", "convert a model between .ply, .compressed.ply, .splat and .spz (and from .sog)"),
    "train": ("train", "train a 3DGS model from posed images (CPU, reduced resolution)"),
    "align": ("align", "place a model by known point pairs (ground control points) or scale it by a known distance"),
    "view": ("view", "write a self-contained HTML viewer of models, their fusion and their cameras"),
    "register": ("register", "register model B (and more) into model A's frame and fuse them"),
    "add": ("add", "register one more model against an existing map (a photoreg register --engine output) and "
                   "update its pose graph, fused.ply and registration.json"),
    "finetune": ("finetune", "fine-tune registered models and their transforms on the images they were built "
                             "from, and write the fused model"),
    "demo": ("demo", "built-in demonstration on a procedural room with a known transform"),
}
COMMAND_HELP = {name: h for name, (_, h) in COMMANDS.items()}
COMMAND_MODULES = tuple(dict.fromkeys(m for m, _ in COMMANDS.values()))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or (`command` given) with only that command's module's options built and
    the others listed by name and help ("" : none built, for `photoreg --help`)."""
    import importlib

    p = Parser(prog="photoreg", description="Register and fuse 3D Gaussian Splatting models.")
    p.add_argument("--version", action="version", version=f"photoreg {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    wanted = COMMAND_MODULES if command is None else (COMMANDS[command][0],) if command in COMMANDS else ()
    for module in COMMAND_MODULES:
        if module in wanted:
            importlib.import_module(f".{module}", __name__).add_commands(sub)
        else:
            for name, (m, h) in COMMANDS.items():
                if m == module:
                    sub.add_parser(name, help=h)
    p.epilog = "run 'photoreg COMMAND --help' for a command's options and examples\n\n" + EXIT_STATUS
    for name, sp in sub.choices.items():
        ex = EXAMPLES.get(name)
        sp.epilog = (f"examples:\n  {ex}\n\n" if ex else "") + EXIT_STATUS
    return p


def _version() -> str:
    from .. import __version__

    return __version__


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else "")
    args = parser.parse_args(join_negative_values(argv))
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
