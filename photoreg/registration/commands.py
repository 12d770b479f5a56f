"""`photoreg register` and `photoreg demo`: argument parsing and output files, nothing else."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from ..errors import InputError, RegistrationFailed


def registration_json(files: list[str], result, force: bool = False) -> dict:
    """One entry per input model: its file and the matrix into the first model's frame. A failed
    registration's estimate is not a matrix to reuse: it is kept as "rejected_estimate" (and as the
    matrix only with --force, which fuses with it)."""
    from ..geometry.sim3 import Sim3

    models = [{"file": files[0], **Sim3.identity().to_dict()}]
    usable = result.transform is not None and (result.success or force)
    models.append({"file": files[1], **(result.transform.to_dict() if usable else
                                        {"matrix": None, "scale": None, "rotation": None, "translation": None})})
    body = result.to_dict()
    body.pop("transform")
    if result.transform is not None and not result.success:
        body["rejected_estimate"] = result.transform.to_dict()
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


# Help for every RegistrationConfig / MultiConfig field that has a command-line option; the options
# themselves are generated from the dataclasses (cli.add_config_options), so a field added there
# appears by itself (with a generic help until it gets a line here).
REGISTRATION_HELP = {
    "retrieval": "view matching across the models: SIFT match counts (no weights) or DINOv2 embeddings "
                 "(--dinov2-model)",
    "retrieval_options": "extra option of the retrieval backend (photoreg/registration/retrieval.py)",
    "coarse": "coarse Sim(3): SIFT keypoints on rendered views with rendered depth (no weights), or the "
              "paper's DUSt3R/MASt3R (needs --dust3r-repo and --dust3r-checkpoint)",
    "coarse_options": "extra option of the coarse backend (photoreg/registration/coarse.py), e.g. min_conf=3",
    "generators": "Sim(3) hypothesis generators, comma-separated, all verified by one render-agreement test: "
                  "keypoints (SIFT on rendered views), features3d (3D descriptors of the Gaussians, no views), "
                  "axes (principal axes and extent, for featureless or symmetric models)",
    "verify_width": "render width of the hypothesis verifier",
    "verify_views": "viewpoints per hypothesis in the verifier (half the first model's, half the second's moved by it)",
    "same_surface_tol": "refinement compares only pixels whose two rendered depths agree within this relative "
                        "tolerance (0: every pixel both render)",
    "top_k": "cross-model view pairs kept from retrieval for the coarse step",
    "n_views": "viewpoints rendered per model when it came without cameras",
    "match_width": "render width in pixels for matching",
    "scale_stage": "depth-ratio scale: report it (check), use it in place of the coarse scale (on), or skip it (off)",
    "refine": "photometric refinement through the differentiable renderer",
    "refine_widths": "render widths of the coarse-to-fine refinement levels",
    "refine_iters": "refinement iterations per level",
    "refine_views": "common views rendered per refinement iteration",
    "depth_weight": "weight of the relative-depth residual in refinement (0: colour only, as the paper)",
    "min_confidence": "confidence below which registration counts as failed (exit 3)",
    "max_gaussians": "larger models are estimated on their most visible Gaussians (0: all)",
}
MULTI_HELP = {
    "min_view_matches": "three or more models, sift: verified matches of a model pair's best view pair to register it",
    "min_similarity": "three or more models, dinov2: cosine similarity of the best view pair to register it",
    "max_pairs_per_model": "three or more models: register at most this many best-scoring pairs per model "
                           "(none: all promising pairs)",
    "try_all_pairs_up_to": "with at most this many models every pair is registered, promising or not",
    "optimize": "three or more models: global pose-graph optimisation (off: the spanning tree's poses)",
    "sigmas": "pose graph: expected edge error in translation (fraction of extent), rotation (rad), log-scale",
    "huber": "pose graph: Huber threshold on the whitened edge residual",
    "max_edge_rotation_deg": "pose graph: an edge that disagrees with the optimised poses by more than this "
                             "rotation (deg) is dropped",
    "max_edge_scale": "pose graph: ... or by more than this relative scale",
    "max_edge_translation": "pose graph: ... or by more than this translation (fraction of the first model's extent)",
    "joint_refine": "three or more models: the photometric step over all overlaps after the pose graph",
    "joint_sweeps": "three or more models: sweeps of the gauss-seidel joint refinement",
}
_REG_CHOICES = {"retrieval": ["sift", "dinov2"], "coarse": ["keypoints", "dust3r"],
                "scale_stage": ["check", "on", "off"]}
_MULTI_CHOICES = {"joint_refine": ["photometric", "gauss-seidel", "off"]}
# Fields with a hand-written option elsewhere (shared by commands that have no RegistrationConfig).
_REG_SKIP = ("progress", "seed", "backend")


def _dust3r_options(args) -> dict:
    """--dust3r-* as coarse options, checked before any work starts (InputError, exit 2)."""
    import os

    given = {k: getattr(args, "dust3r_" + k, None) for k in ("repo", "checkpoint", "model_kind")}
    given = {k: v for k, v in given.items() if v is not None}
    coarse = getattr(args, "cfg_RegistrationConfig_coarse", None)
    if coarse != "dust3r":
        if given:
            raise InputError(None, "--dust3r-" + next(iter(given)).replace("_", "-") + " needs --coarse dust3r")
        return {}
    repo, ckpt = given.get("repo"), given.get("checkpoint")
    if not repo:
        raise InputError(None, "--coarse dust3r needs --dust3r-repo DIR (a git checkout of naver/dust3r or "
                               "naver/mast3r; they are not on PyPI) and --dust3r-checkpoint FILE")
    if not os.path.isdir(repo):
        raise InputError(repo, "--dust3r-repo: not a directory")
    if not any(os.path.isfile(os.path.join(repo, *sub, "dust3r", "inference.py")) for sub in ((), ("dust3r",))):
        raise InputError(repo, "--dust3r-repo: no dust3r/inference.py here or in its dust3r/ submodule (clone "
                               "naver/dust3r, or naver/mast3r with --recursive)")
    if given.get("model_kind") == "mast3r" and not os.path.isdir(os.path.join(repo, "mast3r")):
        raise InputError(repo, "--dust3r-model-kind mast3r: no mast3r/ package in this checkout")
    if not ckpt:
        raise InputError(None, "--coarse dust3r needs --dust3r-checkpoint FILE (e.g. "
                               "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth)")
    if not os.path.exists(ckpt):
        raise InputError(ckpt, "--dust3r-checkpoint: file not found")
    if os.path.isfile(ckpt):
        try:
            with open(ckpt, "rb"):
                pass
        except OSError as e:
            raise InputError(ckpt, f"--dust3r-checkpoint: cannot read it ({e.strerror})") from None
    return given


def _config(args):
    from ..cli import config_from_args
    from ..rendering import gsplat_backend
    from .pipeline import RegistrationConfig

    if args.backend == "gsplat" and not gsplat_backend.available():
        raise InputError(None, "--backend gsplat needs a CUDA GPU and the gsplat package (pip install -e \".[cuda]\")")
    dust3r = _dust3r_options(args)
    cfg = config_from_args(RegistrationConfig, args, progress=not args.quiet, seed=args.seed, backend=args.backend)
    if getattr(args, "dinov2_model", None):
        cfg.retrieval_options["model"] = args.dinov2_model
    if dust3r:
        cfg.coarse_options = {**cfg.coarse_options, **dust3r}
    from .pipeline import GENERATORS

    unknown = [g for g in cfg.generators if g not in GENERATORS]
    if unknown:
        raise InputError(None, f"--generators: unknown {', '.join(unknown)} (choose from {', '.join(GENERATORS)})")
    for name in ("top_k", "n_views", "match_width", "refine_iters", "refine_views", "verify_width", "verify_views"):
        if getattr(cfg, name) < 1:
            raise InputError(None, f"--{name.replace('_', '-')} must be at least 1, got {getattr(cfg, name)}")
    if any(w < 8 for w in cfg.refine_widths):
        raise InputError(None, f"--refine-widths must be widths of at least 8 pixels, got {cfg.refine_widths}")
    if cfg.depth_weight < 0 or cfg.max_gaussians < 0:
        raise InputError(None, "--depth-weight and --max-gaussians must not be negative")
    if not 0 <= cfg.min_confidence <= 1:
        raise InputError(None, f"--min-confidence must be in [0, 1], got {cfg.min_confidence}")
    return cfg


def _multi_config(args):
    from ..cli import config_from_args
    from .multi import MultiConfig

    mc = config_from_args(MultiConfig, args)
    if mc.max_pairs_per_model is not None and mc.max_pairs_per_model < 1:
        raise InputError(None, f"--max-pairs-per-model must be at least 1 (or none), got {mc.max_pairs_per_model}")
    if len(mc.sigmas) != 3 or min(mc.sigmas) <= 0:
        raise InputError(None, f"--sigmas must be three positive numbers, got {mc.sigmas}")
    return mc


def cmd_register(args) -> int:
    from ..io import read_cameras
    from .fuse import fusion_mode, fusion_summary
    from .pipeline import register

    if len(args.models) != 2 or getattr(args, "cameras", None):  # any number of models: multi_commands.py
        from .multi_commands import cmd_register_many

        return cmd_register_many(args)
    config = _config(args)  # option errors (e.g. --coarse dust3r without its checkout) before any work
    outdir = _prepare_outdir(args.output, args.models, args.overwrite, create=False)
    a, b, checks, notes = load_for_registration(args.models)
    cams_a = read_cameras(args.cameras_a) if args.cameras_a else None
    cams_b = read_cameras(args.cameras_b) if args.cameras_b else None
    points = None
    if getattr(args, "points", None):
        from ..geometry.commands import read_point_pairs

        src, dst, w = read_point_pairs(args.points)
        if dst is None or len(src) < 3:
            raise InputError(args.points, "register --points needs three or more pairs x,y,z (second model) -> "
                                          "X,Y,Z (first model)")
        points = (src, dst, w)
    mode = fusion_mode(args.fuse, (cams_a, cams_b))
    if mode == "visibility" and not (cams_a and cams_b):
        raise InputError(None, "--fuse visibility needs --cameras-a and --cameras-b (the cameras each model was built from)")
    result = register(a, b, cams_a, cams_b, config=config, points=points)
    doc = registration_json([Path(p).name for p in args.models], result, force=args.force)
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
    from ..cli import registration_transforms_for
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
        transforms = registration_transforms_for(args.registration, args.models)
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
    config = _config(args)
    outdir = _prepare_outdir(args.output, [], args.overwrite)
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


def _common(s, multi: bool = True):
    from ..cli import add_config_options
    from .multi import MultiConfig
    from .pipeline import RegistrationConfig

    s.add_argument("-o", "--output", required=True, help="output directory")
    s.add_argument("--seed", type=int, default=0, help="random seed (views, RANSAC); the same seed gives the same result")
    s.add_argument("--backend", default="auto", choices=["auto", "numba", "torch", "gsplat"],
                   help="renderer: auto picks gsplat on a CUDA GPU, else numba")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")
    add_config_options(s, RegistrationConfig, REGISTRATION_HELP, skip=_REG_SKIP, choices=_REG_CHOICES,
                       rename={"retrieval_options": "retrieval-option", "coarse_options": "coarse-option"},
                       title="registration options (RegistrationConfig)")
    g = s.add_argument_group("DUSt3R / MASt3R (--coarse dust3r; checked before any work starts)")
    g.add_argument("--dust3r-repo", metavar="DIR", help="git checkout of naver/dust3r or naver/mast3r "
                                                       "(not on PyPI; CC BY-NC-SA)")
    g.add_argument("--dust3r-checkpoint", metavar="FILE", help="model checkpoint, e.g. "
                                                              "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth")
    g.add_argument("--dust3r-model-kind", choices=["dust3r", "mast3r"],
                   help="network kind (default: guessed from the checkpoint's file name)")
    if multi:
        add_config_options(s, MultiConfig, MULTI_HELP, choices=_MULTI_CHOICES,
                           title="three or more models (MultiConfig)")


def add_commands(sub) -> None:
    from .multi_commands import add_demo_options, add_register_options

    s = sub.add_parser("register", help="register model B (and more) into model A's frame and fuse them")
    s.add_argument("models", nargs="+", help="model files; the first defines the output frame")
    s.add_argument("--cameras-a", help="cameras of the first model (cameras.json, transforms.json, COLMAP, "
                                       "LLFF poses_bounds.npy)")
    s.add_argument("--cameras-b", help="cameras of the second model")
    s.add_argument("--points", metavar="FILE.csv",
                   help="known point pairs, a point of the second model -> the same point in the first "
                        "(x,y,z,X,Y,Z[,weight] per line, as `photoreg align` reads): one more hypothesis, "
                        "verified like the others (two models only)")
    s.add_argument("--fuse", choices=["auto", "select", "visibility", "concat", "resolve"], default="auto",
                   help="visibility (auto with both models' cameras): drop the Gaussians the other model's cameras "
                        "contradict; concat (auto without cameras): stack both models; select: keep, per region, "
                        "the Gaussians of the model whose own renders explain it (at both models' cameras when "
                        "given, else at chosen viewpoints); resolve: per voxel, keep the model with the smaller "
                        "Gaussians")
    s.add_argument("--force", action="store_true", help="write fused.ply even if registration failed")
    s.add_argument("--report", action="store_true", help="also write OUTDIR/report.html (renders, plots, timings)")
    s.add_argument("--dinov2-model", help="local directory or hub id of a DINOv2 model (for --retrieval dinov2)")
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
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")
    s.set_defaults(func=cmd_finetune)

    s = sub.add_parser("demo", help="built-in demonstration on a procedural room with a known transform")
    s.add_argument("--overlap", type=float, default=0.5, help="fraction of the room both models see, in [0.05, 0.9]")
    s.add_argument("--gaussians", type=int, default=40_000, help="Gaussians in the generated scene")
    add_demo_options(s)
    _common(s)
    s.set_defaults(func=cmd_demo)
