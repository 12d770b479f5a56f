"""`photoreg register` and `photoreg demo`: argument parsing and output files, nothing else."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from ..errors import InputError, RegistrationFailed


def registration_json(files: list[str], result) -> dict:
    """One entry per input model: its file and the matrix into the first model's frame."""
    from ..geometry.sim3 import Sim3

    models = [{"file": files[0], **Sim3.identity().to_dict()}]
    models.append({"file": files[1], **(result.transform.to_dict() if result.transform is not None else
                                        {"matrix": None, "scale": None, "rotation": None, "translation": None})})
    body = result.to_dict()
    body.pop("transform")
    return {"models": models, **body}


def write_json(path: Path, doc: dict) -> None:
    from ..io.safe import atomic_write_text

    atomic_write_text(path, json.dumps(doc, indent=2, default=float) + "\n")


def _prepare_outdir(outdir, inputs, overwrite: bool, create: bool = True) -> Path:
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(outdir, "output path exists and is not a directory")
    for name in ("fused.ply", "registration.json"):
        p = outdir / name
        if p.exists() and not overwrite:
            raise InputError(p, "output exists (use --overwrite to replace it)")
        for i in inputs:
            if i and Path(i).exists() and p.exists() and p.resolve() == Path(i).resolve():
                raise InputError(p, "output would overwrite an input file")
    if create:
        outdir.mkdir(parents=True, exist_ok=True)
    return outdir


def _config(args):
    from ..rendering import gsplat_backend
    from .pipeline import RegistrationConfig

    if args.backend == "gsplat" and not gsplat_backend.available():
        raise InputError(None, "--backend gsplat needs a CUDA GPU and the gsplat package (pip install -e \".[cuda]\")")
    cfg = RegistrationConfig(progress=not args.quiet, seed=args.seed, backend=args.backend)
    if args.no_refine:
        cfg.refine = False
    if args.scale_stage:
        cfg.scale_stage = args.scale_stage
    if getattr(args, "retrieval", None):
        cfg.retrieval = args.retrieval
    if getattr(args, "dinov2_model", None):
        cfg.retrieval_options["model"] = args.dinov2_model
    if getattr(args, "coarse", None):
        cfg.coarse = args.coarse
    return cfg


def cmd_register(args) -> int:
    from ..io import read_cameras
    from .fuse import fusion_mode, fusion_summary
    from .pipeline import register

    if len(args.models) != 2 or getattr(args, "cameras", None):  # any number of models: multi_commands.py
        from .multi_commands import cmd_register_many

        return cmd_register_many(args)
    outdir = _prepare_outdir(args.output, args.models, args.overwrite, create=False)
    a, b, checks, notes = load_for_registration(args.models)
    cams_a = read_cameras(args.cameras_a) if args.cameras_a else None
    cams_b = read_cameras(args.cameras_b) if args.cameras_b else None
    mode = fusion_mode(args.fuse, (cams_a, cams_b))
    if mode == "visibility" and not (cams_a and cams_b):
        raise InputError(None, "--fuse visibility needs --cameras-a and --cameras-b (the cameras each model was built from)")
    config = _config(args)
    result = register(a, b, cams_a, cams_b, config=config)
    doc = registration_json([Path(p).name for p in args.models], result)
    doc["models"][0]["path"], doc["models"][1]["path"] = (str(Path(p).resolve()) for p in args.models)
    for entry, check in zip(doc["models"], checks):
        entry["input_check"] = check.to_dict()
    if notes:
        doc["notes"] = notes
    fused = None
    if result.success or (args.force and result.transform is not None):
        if not args.quiet:
            print(f"[photoreg] fusing ({mode}) {len(a)} + {len(b)} Gaussians", file=sys.stderr, flush=True)
        from ..geometry.sim3 import Sim3
        from .fuse import fuse

        both = [cams_a, cams_b] if cams_a and cams_b else None  # select fusion uses them when both are given
        fused = fuse([a, b], [Sim3.identity(), result.transform], mode=mode,
                     cameras=both if mode in ("select", "visibility") else None)
        doc["fusion"] = {**fusion_summary(mode, [a, b], fused), "with_cameras": both is not None}
    _write_outputs(outdir, doc, fused)
    if args.report:
        from ..report import write_report

        write_report(outdir / "report.html", a, b, result, cams_a, cams_b, config)
    _report(args, result, outdir)
    if not result.success:
        raise RegistrationFailed(f"registration failed: {result.reason}"
                                 + ("" if args.force else "; no fused.ply written (use --force to write it anyway)"))
    return 0


def cmd_finetune(args) -> int:
    from ..cli import load_registration_transforms
    from ..geometry.sim3 import Sim3
    from ..io import write_cameras_json
    from ..training.data import load_training_data
    from ..training.trainer import evaluate
    from .finetune import FinetuneConfig, combine_data, finetune
    from .fuse import fuse, fusion_summary

    if args.iterations < 1:
        raise InputError("--iterations", "must be at least 1")
    if args.width < 0:
        raise InputError("--width", "must be 0 (the cameras' own width) or positive")
    if len(args.models) != len(args.data):
        raise InputError(None, f"{len(args.models)} models but {len(args.data)} --data folders (one per model, "
                               "in the same order)")
    transforms = [Sim3.identity()] * len(args.models)
    if args.registration:
        files, transforms = load_registration_transforms(args.registration)
        if len(transforms) != len(args.models):
            raise InputError(args.registration, f"has {len(transforms)} models but {len(args.models)} were given")
        for f, p in zip(files, args.models):
            if f and Path(f).name != Path(p).name:
                raise InputError(args.registration, f"lists {Path(f).name} where {Path(p).name} was given "
                                                    "(give the models in registration.json's order)")
    for d in args.data:
        if not Path(d).is_dir():
            raise InputError(d, "not a folder")
    outdir = _prepare_outdir(args.output, list(args.models) + ([args.registration] if args.registration else []),
                             args.overwrite, create=False)
    cams_path = outdir / "cameras.json"
    if cams_path.exists() and not args.overwrite:
        raise InputError(cams_path, "output exists (use --overwrite to replace it)")
    models, checks, notes = load_models(args.models)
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
    _write_outputs(outdir, doc, result.model)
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


def load_for_registration(paths):
    """Load and validate the two models of `photoreg register`: (model_a, model_b, checks, notes)."""
    models, checks, notes = load_models(paths)
    return models[0], models[1], checks, notes


def load_models(paths):
    """Load and validate models for registration: (models, checks, notes).

    Non-finite and degenerate Gaussians are dropped (counted, and reported on stderr); a model
    with fewer than MIN_REGISTER_GAUSSIANS usable Gaussians is an InputError naming its file.
    """
    from ..io import load_model
    from ..io.validate import MIN_REGISTER_GAUSSIANS, clean_model, sh_degree_note

    models, checks, notes = [], [], []
    for p in paths:
        model, check = clean_model(load_model(p), p, min_gaussians=MIN_REGISTER_GAUSSIANS)
        models.append(model)
        checks.append(check)
        notes += check.messages()
    note = sh_degree_note(paths, models)
    if note:
        notes.append(note)
    for line in notes:
        print(f"photoreg: warning: {line}", file=sys.stderr)
    return models, checks, notes


def _write_outputs(outdir: Path, doc: dict, fused) -> None:
    """registration.json (and fused.ply) written together: both temporary files are complete
    before either is renamed into place, so an interruption or a full disk leaves the previous
    state (no new files, or the old ones). A fused.ply left from an earlier run (only possible
    with --overwrite) is removed when this run writes none: it would not match registration.json."""
    from ..io.ply import write_ply
    from ..io.safe import atomic_path

    outdir.mkdir(parents=True, exist_ok=True)
    fused_path = outdir / "fused.ply"
    json_path = outdir / "registration.json"
    with contextlib.ExitStack() as stack:
        tmp_fused = stack.enter_context(atomic_path(fused_path)) if fused is not None else None
        tmp_json = stack.enter_context(atomic_path(json_path))
        for final, tmp, write in ((fused_path, tmp_fused, lambda t: write_ply(fused, t)),
                                  (json_path, tmp_json, lambda t: write_json(t, doc))):
            if tmp is None:
                continue
            try:
                write(tmp)
            except InputError as e:  # name the output, not its temporary file
                if e.path != str(tmp):
                    raise
                raise InputError(final, e.problem) from None
    if fused is None and fused_path.is_file():
        fused_path.unlink()


def _report(args, result, outdir, extra: str = ""):
    if args.json:
        print(json.dumps(json.loads((outdir / "registration.json").read_text()), indent=2))
        return
    T = result.transform
    lines = [f"{'registered' if result.success else 'FAILED'}: confidence {result.confidence:.2f} ({result.reason})"]
    if T is not None:
        lines.append(f"  transform B -> A: {T}")
        lines.append(f"  overlap {result.overlap_fraction:.2f}, photometric residual {result.photometric_residual:.4f}, "
                     f"coarse inliers {result.stages['coarse']['n_inliers']}")
    lines.append("  timings: " + ", ".join(f"{k} {v:.1f}s" for k, v in result.timings.items()))
    if extra:
        lines.append(extra)
    wrote = [n for n in ("fused.ply", "report.html") if (outdir / n).exists()]
    lines.append(f"  wrote {outdir}/registration.json" + "".join(f", {n}" for n in wrote))
    print("\n".join(lines))


def cmd_demo(args) -> int:
    from ..demo.run import run_demo, write_demo_outputs

    if getattr(args, "models", None) is not None:  # demo with N models: multi_commands.py
        from .multi_commands import cmd_demo_many

        return cmd_demo_many(args)
    if not 0.05 <= args.overlap <= 0.9:
        raise InputError(None, f"--overlap must be in [0.05, 0.9], got {args.overlap}")
    outdir = _prepare_outdir(args.output, [], args.overwrite)
    config = _config(args)
    out = run_demo(args.overlap, args.seed, config=config, n_gaussians=args.gaussians)
    doc = write_demo_outputs(out, outdir, args.overlap, args.seed)
    e = doc["demo"]["errors"]
    from ..report import write_report

    d = out["data"]
    write_report(outdir / "report.html", d["model_a"], d["model_b"], out["result"], d["cams_a"], d["cams_b"], config,
                 title=f"photoreg demo (overlap {args.overlap}, seed {args.seed})", extra=_demo_errors_for_report(e))
    extra = ""
    if "final" in e:
        f, c = e["final"], e.get("coarse", {})
        extra = (f"  errors vs truth (coarse -> final): rotation {c.get('rotation_deg', float('nan')):.3f} -> "
                 f"{f['rotation_deg']:.3f} deg, translation {100 * c.get('translation_frac', float('nan')):.3f} -> "
                 f"{100 * f['translation_frac']:.3f} % of extent, scale {100 * c.get('scale_rel', float('nan')):.3f} -> "
                 f"{100 * f['scale_rel']:.3f} %")
        if "psnr_fused" in e:
            extra += (f"\n  held-out PSNR of the fused model: {e['psnr_fused']:.2f} dB "
                      f"(with the true transform: {e['psnr_fused_with_true_transform']:.2f} dB; "
                      f"both models stacked, without visibility fusion: {e['psnr_concat']:.2f} dB)")
    _report(args, out["result"], outdir, extra)
    if not out["result"].success:
        raise RegistrationFailed(f"demo registration failed: {out['result'].reason}")
    return 0


def _demo_errors_for_report(e: dict) -> dict:
    out = {}
    for stage in ("coarse", "final"):
        if stage in e:
            f = e[stage]
            out[f"error vs truth ({stage})"] = (f"rotation {f['rotation_deg']:.3f} deg, translation "
                                                f"{100 * f['translation_frac']:.3f} % of extent, scale {100 * f['scale_rel']:.3f} %")
    if "psnr_fused" in e:
        out["held-out PSNR"] = (f"{e['psnr_fused']:.2f} dB (true transform: {e['psnr_fused_with_true_transform']:.2f} dB)")
    return out


def _common(s):
    s.add_argument("-o", "--output", required=True, help="output directory")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-refine", action="store_true", help="skip photometric refinement")
    s.add_argument("--scale-stage", choices=["check", "on", "off"],
                   help="depth-ratio scale: report it (check, default), use it (on), or skip it")
    s.add_argument("--backend", default="auto", choices=["auto", "numba", "torch", "gsplat"], help="renderer")
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")


def add_commands(sub) -> None:
    from .multi_commands import add_demo_options, add_register_options

    s = sub.add_parser("register", help="register model B (and more) into model A's frame and fuse them")
    s.add_argument("models", nargs="+", help="model files; the first defines the output frame")
    s.add_argument("--cameras-a", help="cameras of the first model (cameras.json, transforms.json, COLMAP)")
    s.add_argument("--cameras-b", help="cameras of the second model")
    s.add_argument("--fuse", choices=["auto", "select", "visibility", "concat", "resolve"], default="auto",
                   help="select (auto): keep, per region, the Gaussians of the model whose own renders explain it "
                        "(at both models' cameras when given, else at chosen viewpoints); visibility: drop the "
                        "Gaussians the other model's cameras contradict (needs both models' cameras); concat: stack "
                        "both models; resolve: per voxel, keep the model with the smaller Gaussians")
    s.add_argument("--force", action="store_true", help="write fused.ply even if registration failed")
    s.add_argument("--report", action="store_true", help="also write OUTDIR/report.html (renders, plots, timings)")
    s.add_argument("--retrieval", choices=["sift", "dinov2"])
    s.add_argument("--dinov2-model", help="local directory or hub id of a DINOv2 model (for --retrieval dinov2)")
    s.add_argument("--coarse", choices=["keypoints", "dust3r"])
    add_register_options(s)
    _common(s)
    s.set_defaults(func=cmd_register)

    s = sub.add_parser("finetune", help="fine-tune registered models and their transforms on the images they were "
                                        "built from, and write the fused model")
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
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")
    s.set_defaults(func=cmd_finetune)

    s = sub.add_parser("demo", help="built-in demonstration on a procedural room with a known transform")
    s.add_argument("--overlap", type=float, default=0.5)
    s.add_argument("--gaussians", type=int, default=40_000, help="Gaussians in the generated scene")
    add_demo_options(s)
    _common(s)
    s.set_defaults(func=cmd_demo)
