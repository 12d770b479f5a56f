"""`photoreg finetune`: the fused model and the transforms optimised on the images the models were built from."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import COMMAND_HELP
from ..errors import InputError
from .register import _load_models


def cmd_finetune(args) -> int:
    from ..io.registration_file import registration_transforms_for, write_outputs
    from ..io.safe import prepare_outdir
    from ..geometry.sim3 import Sim3
    from ..io import write_cameras_json
    from ..training.data import load_training_data
    from ..training.trainer import evaluate
    from ..training.finetune import FinetuneConfig, combine_data, finetune
    from ..fusion.fuse import fuse, fusion_summary

    if args.iterations < 1:
        raise InputError("--iterations", "must be at least 1")
    if args.width < 0:
        raise InputError("--width", "must be 0 (the cameras' own width) or positive")
    if len(args.models) != len(args.data):
        raise InputError(None, f"{len(args.models)} models but {len(args.data)} --data folders (one per model, "
                               "in the same order)")
    transforms = [Sim3.identity()] * len(args.models)
    if args.registration:
        transforms = registration_transforms_for(args.registration, args.models)
    for d in args.data:
        if not Path(d).is_dir():
            raise InputError(d, "not a folder")
    outdir = prepare_outdir(args.output, list(args.models) + ([args.registration] if args.registration else []),
                             args.overwrite, create=False)
    cams_path = outdir / "cameras.json"
    if cams_path.exists() and not args.overwrite:
        raise InputError(cams_path, "output exists (use --overwrite to replace it)")
    models, checks, notes = _load_models(args.models)
    datasets = [load_training_data(data=d, width=args.width or None, load_points=False, progress=not args.quiet)
                for d in args.data]
    for d, data in zip(args.data, datasets):
        if len(data) == 0:
            raise InputError(d, "no images with cameras in this folder")
    cfg = FinetuneConfig(iterations=args.iterations, refine_transforms=not args.fixed_transforms, seed=args.seed,
                         transform_iterations=max(0, args.transform_iterations),
                         progress=not args.quiet)
    result = finetune(models, transforms, datasets, config=cfg)

    def image_psnr(model, Ts):
        data = combine_data(datasets, Ts)
        return evaluate(model, data.cameras, data.images)["psnr"]

    before = image_psnr(fuse(models, transforms, mode="visibility", cameras=[d.cameras for d in datasets]),
                        transforms)
    after = image_psnr(result.model, result.transforms)
    doc = {"models": [{"file": Path(p).name, "path": str(Path(p).resolve()), **T.to_dict(), "input_check": c.to_dict()}
                      for p, T, c in zip(args.models, result.transforms, checks)],
           "finetune": {**result.to_dict(), "images": sum(len(d) for d in datasets), "psnr_images_before": before,
                        "psnr_images_after": after, "data": [str(Path(d).resolve()) for d in args.data],
                        "registration": str(Path(args.registration).resolve()) if args.registration else None},
           "fusion": fusion_summary("visibility", models, result.model)}
    if notes:
        doc["notes"] = notes
    write_outputs(outdir, doc, result.model)
    write_cameras_json(combine_data(datasets, result.transforms).cameras, cams_path)
    ch = doc["finetune"]["transform_change"]
    for k in range(1, len(models)):  # the fine-tune corrects; a large move means the registration (or data) was off
        if ch[k]["rotation_deg"] > 2 or ch[k]["scale_rel"] > 0.02 or ch[k]["translation_frac"] > 0.02:
            print(f"photoreg: warning: the fine-tune moved {Path(args.models[k]).name}'s transform by "
                  f"{ch[k]['rotation_deg']:.2f} deg, scale {100 * ch[k]['scale_rel']:.1f} %: check that each --data "
                  "folder holds that model's images and that the registration had succeeded", file=sys.stderr)
    if args.json:
        print(json.dumps(doc, indent=2, default=float))
    else:
        lines = [f"fine-tuned {len(models)} models on {doc['finetune']['images']} images, {args.iterations} iterations "
                 f"in {result.seconds:.1f} s; PSNR on those images {before:.2f} -> {after:.2f} dB"]
        for k in range(1, len(models)):
            lines.append(f"  {Path(args.models[k]).name}: transform moved by {ch[k]['rotation_deg']:.3f} deg, "
                         f"{100 * ch[k]['translation_frac']:.3f} % of the extent, scale {100 * ch[k]['scale_rel']:.3f} %")
        lines.append(f"  wrote {outdir}/fused.ply ({len(result.model)} Gaussians), registration.json, cameras.json")
        print("\n".join(lines))
    return 0


def add_commands(sub) -> None:
    s = sub.add_parser("finetune", help=COMMAND_HELP["finetune"])
    s.add_argument("models", nargs="+", help="the input models of photoreg register, in the same order")
    s.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="images + cameras of one model, in that model's frame (a folder as for photoreg train); "
                        "once per model, in the same order")
    s.add_argument("--registration", help="registration.json of photoreg register: each model's transform into the "
                                          "first model's frame (without it, the models are already in one frame)")
    s.add_argument("-o", "--output", required=True, help="output directory (fused.ply, registration.json, cameras.json)")
    s.add_argument("--iterations", type=int, default=500, help="steps of the Gaussians (phase 2)")
    s.add_argument("--transform-iterations", type=int, default=150,
                   help="steps of the transforms alone before that (phase 1; 0: none)")
    s.add_argument("--width", type=int, default=200, help="image width in pixels (0: the cameras' own width)")
    s.add_argument("--fixed-transforms", action="store_true", help="keep the transforms, fine-tune only the Gaussians")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")
    s.set_defaults(func=cmd_finetune)
