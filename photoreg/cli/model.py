"""`photoreg info`, `photoreg transform`, `photoreg render`: one model at a time."""

from __future__ import annotations

from . import COMMAND_HELP
from ..errors import InputError
from .options import emit, is_finite, parse_floats, warn


def cmd_info(args) -> int:
    from ..io import load_model
    from ..io.validate import check_model
    from ..progress import StepBar
    from ..stats import format_stats, model_stats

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
    emit(args, f"{args.model}\n{text}", {"file": str(args.model), **stats})
    return 0


def cmd_transform(args) -> int:
    from ..geometry.sim3 import Sim3
    from ..io import load_model, save_model
    from ..io.registration_file import load_sim3_json
    from ..io.safe import check_output

    if args.matrix is not None and (args.scale is not None or args.rotvec is not None
                                    or args.translate is not None):
        raise InputError(None, "give either --matrix or --scale/--rotvec/--translate, not both")
    if args.matrix is not None:
        T = load_sim3_json(args.matrix)
    else:
        scale = 1.0 if args.scale is None else args.scale
        if not (is_finite(scale) and scale > 0):
            raise InputError(None, f"--scale must be a positive finite number, got {scale}")
        rotvec = parse_floats(args.rotvec, 3, "--rotvec") if args.rotvec is not None else [0.0, 0.0, 0.0]
        t = parse_floats(args.translate, 3, "--translate") if args.translate is not None else [0.0, 0.0, 0.0]
        import math

        T = Sim3.from_params(math.log(scale), rotvec, t)
    out = check_output(args.output, [args.input], args.overwrite)
    from ..geometry.transform import transform_model
    from ..io.validate import clean_model
    from ..progress import StepBar

    with StepBar(["reading", "checking", "transforming", "writing"], not args.quiet) as bar:
        model = load_model(args.input)
        bar.advance()
        model, check = clean_model(model, args.input)
        bar.advance()
        model = transform_model(model, T, inplace=True)  # in place: one copy of the model in memory
        bar.advance()
        save_model(model, out)
        bar.advance()
    warn(check.messages())
    emit(args, f"wrote {out} ({len(model)} Gaussians, {T})", {"output": str(out), **T.to_dict()})
    return 0


def cmd_render(args) -> int:
    import numpy as np
    import torch
    from PIL import Image

    from ..io import load_model, read_cameras
    from ..io.safe import check_output
    from ..rendering import gsplat_backend, render

    if args.width is not None and args.width <= 0:
        raise InputError(None, f"--width must be a positive number of pixels, got {args.width}")
    if not (is_finite(args.near) and args.near > 0):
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
    from ..io.safe import atomic_save_image

    atomic_save_image(Image.fromarray(img), out)
    emit(args, f"wrote {out} ({cam.width}x{cam.height}, camera {args.index} {cam.name!r})", {"output": str(out)})
    return 0



def add_commands(sub) -> None:
    from ..rendering import BACKENDS

    s = sub.add_parser("info", help=COMMAND_HELP["info"])
    s.add_argument("model", help="model file (.ply, .compressed.ply, .splat, .spz, .sog)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("transform", help=COMMAND_HELP["transform"])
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

    s = sub.add_parser("render", help=COMMAND_HELP["render"])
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
