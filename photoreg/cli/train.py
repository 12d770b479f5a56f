"""CLI: ``photoreg train DATA -o MODEL.ply``."""

from __future__ import annotations

import json

from . import COMMAND_HELP
from ..errors import InputError


def add_commands(sub) -> None:
    s = sub.add_parser("train", help=COMMAND_HELP["train"])
    s.add_argument("data", nargs="?", help="folder with images and cameras.json / transforms.json / a COLMAP model / "
                                           "LLFF poses_bounds.npy (+ optional SfM points)")
    s.add_argument("-o", "--output", required=True, help="model file to write (.ply, .splat, .spz)")
    s.add_argument("--images", help="image folder (overrides DATA's)")
    s.add_argument("--cameras", help="cameras.json, transforms.json, COLMAP model or poses_bounds.npy (overrides DATA's)")
    s.add_argument("--points", help="SfM points (COLMAP points3D.bin/.txt or a .ply) to start from")
    s.add_argument("--distortion", help="COLMAP cameras file with the original photos' distorted camera model "
                                        "(the images are undistorted into the cameras' pinhole model)")
    s.add_argument("--no-points", action="store_true", help="ignore SfM points found in DATA (random init)")
    s.add_argument("--iterations", type=int, default=2000, help="optimisation steps")
    s.add_argument("--width", type=int, default=200, help="training image width in pixels (0: full size)")
    s.add_argument("--max-gaussians", type=int, default=30_000, help="densification stops at this many Gaussians")
    s.add_argument("--sh-degree", type=int, default=3, choices=(0, 1, 2, 3), help="spherical-harmonic degree of the colour")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    from ..io.safe import check_output
    from ..training import TrainConfig
    from ..training.data import load_training_data
    from ..training.trainer import evaluate, train_model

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
