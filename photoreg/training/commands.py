"""CLI: ``photoreg train DATA -o MODEL.ply`` and ``photoreg finetune FUSED.ply --data DIR ... -o OUT.ply``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import InputError


def add_commands(sub) -> None:
    s = sub.add_parser("train", help="train a 3DGS model from posed images (CPU, reduced resolution)")
    s.add_argument("data", nargs="?", help="folder with images and cameras.json / transforms.json / a COLMAP model "
                                           "(+ optional SfM points)")
    s.add_argument("-o", "--output", required=True, help="model file to write (.ply, .splat, .spz)")
    s.add_argument("--images", help="image folder (overrides DATA's)")
    s.add_argument("--cameras", help="cameras.json, transforms.json or COLMAP model (overrides DATA's)")
    s.add_argument("--points", help="SfM points (COLMAP points3D.bin/.txt or a .ply) to start from")
    s.add_argument("--distortion", help="COLMAP cameras file with the original photos' distorted camera model "
                                        "(the images are undistorted into the cameras' pinhole model)")
    s.add_argument("--no-points", action="store_true", help="ignore SfM points found in DATA (random init)")
    s.add_argument("--iterations", type=int, default=2000)
    s.add_argument("--width", type=int, default=200, help="training image width in pixels (0: full size)")
    s.add_argument("--max-gaussians", type=int, default=30_000)
    s.add_argument("--sh-degree", type=int, default=3, choices=(0, 1, 2, 3))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_train)

    f = sub.add_parser("finetune", help="fine-tune a fused model on the images every input model was built from")
    f.add_argument("model", help="the fused model (e.g. OUTDIR/fused.ply of photoreg register)")
    f.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="images + cameras of one input model, in that model's frame (a folder as for photoreg train); "
                        "once per model, in registration.json's order")
    f.add_argument("--registration", help="registration.json: moves each --data's cameras into the first model's "
                                          "frame (without it, every --data is already in that frame)")
    f.add_argument("-o", "--output", required=True, help="model file to write (.ply, .splat, .spz)")
    f.add_argument("--iterations", type=int, default=500)
    f.add_argument("--width", type=int, default=200, help="image width in pixels (0: the cameras' own width)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--overwrite", action="store_true")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.add_argument("--json", action="store_true")
    f.set_defaults(func=cmd_finetune)


def cmd_train(args) -> int:
    from ..cli import check_output
    from . import TrainConfig, train
    from .data import load_training_data
    from .trainer import evaluate, train_model

    if args.data is None and not (args.images and args.cameras):
        raise InputError(".", "give a DATA folder, or --images and --cameras")
    if args.iterations < 1:
        raise InputError("--iterations", "must be at least 1")
    if args.max_gaussians < 1:
        raise InputError("--max-gaussians", "must be at least 1")
    out = check_output(args.output, overwrite=args.overwrite)
    cams_out = out.with_name("cameras.json")
    check_output(cams_out, overwrite=args.overwrite)
    td = load_training_data(args.images, args.cameras, data=args.data, points=args.points,
                            distortion=args.distortion, width=args.width or None,
                            load_points=not args.no_points, progress=not args.quiet)
    cfg = TrainConfig(iterations=args.iterations, max_gaussians=args.max_gaussians, seed=args.seed,
                      sh_degree=args.sh_degree, progress=not args.quiet)
    result = train_model(td, cfg)
    from ..io import save_model, write_cameras_json

    save_model(result.model, out)
    write_cameras_json(result.cameras, cams_out)
    quality = evaluate(result.model, td.cameras, td.images)
    payload = {"model": str(out), "cameras": str(cams_out), "gaussians": len(result.model),
               "sh_degree": result.model.sh_degree, "iterations": args.iterations,
               "width": td.cameras[0].width, "height": td.cameras[0].height, "images": len(td),
               "init": result.config["init"], "seconds": round(result.seconds, 1),
               "train_psnr": round(quality["psnr"], 2), "train_ssim": round(quality["ssim"], 4),
               "final_loss": result.losses[-1][1], "notes": td.notes}
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(f"wrote {out} ({len(result.model)} Gaussians, SH degree {result.model.sh_degree}) and {cams_out} "
              f"(cameras at the training resolution {td.cameras[0].width}x{td.cameras[0].height})")
        print(f"{len(td)} images, {args.iterations} iterations in {result.seconds:.1f} s; "
              f"training-view PSNR {quality['psnr']:.2f} dB, SSIM {quality['ssim']:.3f}; init: {result.config['init']}")
    return 0


def cmd_finetune(args) -> int:
    from ..cli import check_output, load_registration_transforms
    from ..io import load_model, save_model, write_cameras_json
    from ..io.validate import clean_model
    from .data import load_training_data
    from .finetune import combine_data, finetune
    from .trainer import evaluate

    if args.iterations < 1:
        raise InputError("--iterations", "must be at least 1")
    if args.width < 0:
        raise InputError("--width", "must be 0 (the cameras' own width) or positive")
    out = check_output(args.output, inputs=[args.model], overwrite=args.overwrite)
    cams_out = out.with_name("cameras.json")
    check_output(cams_out, inputs=[Path(d) / "cameras.json" for d in args.data], overwrite=args.overwrite)
    transforms = load_registration_transforms(args.registration) if args.registration else None
    if transforms is not None and len(transforms) != len(args.data):
        raise InputError(args.registration, f"has {len(transforms)} models but {len(args.data)} --data folders were given "
                                            "(one per model, in the same order)")
    for d in args.data:
        if not Path(d).is_dir():
            raise InputError(d, "not a folder")
    model, _ = clean_model(load_model(args.model), args.model, min_gaussians=1)
    datasets = [load_training_data(data=d, width=args.width or None, load_points=False, progress=not args.quiet)
                for d in args.data]
    data = combine_data(datasets, transforms)
    before = evaluate(model, data.cameras, data.images)
    result = finetune(model, datasets, transforms, iterations=args.iterations, seed=args.seed,
                      progress=not args.quiet)
    after = evaluate(result.model, data.cameras, data.images)
    save_model(result.model, out)
    write_cameras_json(data.cameras, cams_out)
    payload = {"model": str(out), "cameras": str(cams_out), "gaussians": len(result.model), "images": len(data),
               "iterations": args.iterations, "seconds": round(result.seconds, 1),
               "train_psnr_before": round(before["psnr"], 2), "train_psnr_after": round(after["psnr"], 2)}
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(f"wrote {out} ({len(result.model)} Gaussians) and {cams_out} (all {len(data)} cameras in the first "
              f"model's frame)")
        print(f"{args.iterations} iterations in {result.seconds:.1f} s; PSNR on these images "
              f"{before['psnr']:.2f} -> {after['psnr']:.2f} dB")
    return 0
