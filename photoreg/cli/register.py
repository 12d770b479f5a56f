"""`photoreg register M1 M2 [M3 ...]`: argument parsing, output files and messages, nothing else.

Two models go to photoreg.register (one pair), three or more to photoreg.register_many (the graph).
The option groups and their checks here are shared with `photoreg demo`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import COMMAND_HELP
from ..errors import InputError, ModelsLeftOut, RegistrationFailed
from .options import warn


# Help for every RegistrationConfig / MultiConfig field that has a command-line option; the options
# themselves are generated from the dataclasses (options.add_config_options), so a field added there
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
    "chirality_below": "below this confidence B's mirror image is registered too; if it fits as well as B the "
                       "registration fails (0: never)",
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


def registration_config(args):
    from .options import config_from_args
    from ..rendering import gsplat_backend
    from ..registration.config import RegistrationConfig

    if args.backend == "gsplat" and not gsplat_backend.available():
        raise InputError(None, "--backend gsplat needs a CUDA GPU and the gsplat package (pip install -e \".[cuda]\")")
    dust3r = _dust3r_options(args)
    cfg = config_from_args(RegistrationConfig, args, progress=not args.quiet, seed=args.seed, backend=args.backend)
    if getattr(args, "dinov2_model", None):
        cfg.retrieval_options["model"] = args.dinov2_model
    if dust3r:
        cfg.coarse_options = {**cfg.coarse_options, **dust3r}
    from ..registration.config import GENERATORS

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


def multi_config(args):
    from .options import config_from_args
    from ..multi.config import MultiConfig

    mc = config_from_args(MultiConfig, args)
    if mc.max_pairs_per_model is not None and mc.max_pairs_per_model < 1:
        raise InputError(None, f"--max-pairs-per-model must be at least 1 (or none), got {mc.max_pairs_per_model}")
    if len(mc.sigmas) != 3 or min(mc.sigmas) <= 0:
        raise InputError(None, f"--sigmas must be three positive numbers, got {mc.sigmas}")
    return mc


def parse_camera_map(specs, models: list[str]) -> list[str | None]:
    """--cameras MODEL=FILE (repeatable): MODEL is a model argument as given, its file name, or its
    file name without the extension. Returns the camera file per model (None where not given)."""
    out: list[str | None] = [None] * len(models)
    for spec in specs or []:
        hits = []
        for key in (lambda p: p, lambda p: Path(p).name, lambda p: Path(p).stem):
            hits = [k for k, p in enumerate(models) if spec.startswith(key(p) + "=")]
            if hits:
                break
        if not hits:
            raise InputError(None, f"--cameras {spec!r}: expected MODEL=FILE with MODEL one of the model "
                                   f"arguments (or its file name), e.g. --cameras {Path(models[0]).name}=cameras.json")
        if len(hits) > 1:
            raise InputError(None, f"--cameras {spec!r}: matches several models ({', '.join(models[k] for k in hits)}); "
                                   "give the model's path as on the command line")
        k = hits[0]
        key = next(f(models[k]) for f in (lambda p: p, lambda p: Path(p).name, lambda p: Path(p).stem)
                   if spec.startswith(f(models[k]) + "="))
        if out[k] is not None:
            raise InputError(None, f"--cameras given twice for {models[k]}")
        out[k] = spec[len(key) + 1:]
        if not out[k]:
            raise InputError(None, f"--cameras {spec!r}: no camera file after '='")
    return out


def _load_models(paths):
    from ..io.validate import load_for_registration

    models, checks, notes = load_for_registration(paths)
    warn(notes)
    return models, checks, notes


def cmd_register(args) -> int:
    from ..io.safe import prepare_outdir

    paths = list(args.models)
    if len(paths) < 2:
        raise InputError(None, f"register needs at least two models, got {len(paths)}")
    cam_files = parse_camera_map(getattr(args, "cameras", None), paths)
    for k, opt in ((0, "cameras_a"), (1, "cameras_b")):
        given = getattr(args, opt, None)
        if given:
            if cam_files[k] is not None and cam_files[k] != given:
                raise InputError(None, f"cameras for {paths[k]} given twice (--{opt.replace('_', '-')} and --cameras)")
            cam_files[k] = given
    if len(paths) > 2 and getattr(args, "points", None):
        raise InputError(None, "--points is for two models")
    from ..fusion.fuse import NEEDS_CAMERAS

    if args.fuse in NEEDS_CAMERAS and not all(cam_files):
        missing = ", ".join(p for p, f in zip(paths, cam_files) if not f)
        raise InputError(None, f"--fuse {args.fuse} needs every model's cameras (--cameras MODEL=FILE, or "
                               f"--cameras-a/--cameras-b for two); none for {missing}")
    config = registration_config(args)  # option errors (e.g. --coarse dust3r without its checkout) before any work
    engine = fleet_engine(args, len(paths))
    if len(paths) == 2 and engine is None:
        outdir = prepare_outdir(args.output, paths, args.overwrite, create=False)
        return _register_pair(args, paths, cam_files, config, outdir)
    mc = multi_config(args)
    if engine is not None:
        return _register_fleet(args, paths, cam_files, config, mc, engine)
    outdir = prepare_outdir(args.output, paths, args.overwrite)
    return _register_models(args, paths, cam_files, config, mc, outdir)


# With more models than this, `--engine auto` registers each only with its retrieval neighbours
# (photoreg.multi.fleet) instead of every promising pair (photoreg.multi.graph).
FLEET_FROM = 9


def fleet_engine(args, n_models: int) -> str | None:
    """The fleet engine the options ask for ("inprocess" or "ray"), or None for the all-pairs graph."""
    engine = getattr(args, "engine", "auto") or "auto"
    if getattr(args, "ray_address", None) and engine == "auto":
        engine = "ray"
    if engine == "auto":
        engine = "inprocess" if n_models >= FLEET_FROM or getattr(args, "neighbours", None) else None
    if engine is not None and n_models < 2:
        raise InputError(None, "a fleet needs at least two models")
    if getattr(args, "ray_address", None) and engine != "ray":
        raise InputError(None, "--ray-address needs --engine ray")
    if getattr(args, "workers", None) is not None and args.workers < 1:
        raise InputError(None, f"--workers must be at least 1, got {args.workers}")
    if getattr(args, "neighbours", None) is not None and args.neighbours < 1:
        raise InputError(None, f"--neighbours must be at least 1, got {args.neighbours}")
    return engine


def fleet_config(args):
    from ..multi.fleet import FleetConfig

    fc = FleetConfig(seed=args.seed)
    if getattr(args, "neighbours", None):
        fc.neighbours = args.neighbours
    return fc


def _register_fleet(args, paths, cam_files, config, mc, engine) -> int:
    """Resumable: an OUTDIR with pairs/ from an earlier run of the same command keeps its finished pairs
    (each pair file carries a fingerprint of both models, their cameras and the options)."""
    from ..io import read_cameras
    from ..io.registration_file import write_outputs
    from ..io.safe import prepare_outdir
    from ..multi.fleet import register_fleet

    resuming = (Path(args.output) / "pairs").is_dir()
    outdir = prepare_outdir(args.output, paths, args.overwrite or resuming)
    if resuming and not args.quiet:
        n_done = len(list((outdir / "pairs").glob("*.json")))
        print(f"[photoreg] resuming in {outdir}: {n_done} pair results found (kept where the inputs match)",
              file=sys.stderr, flush=True)
    models, _, notes = _load_models(paths)
    cameras = [read_cameras(f) if f else None for f in cam_files]
    files = [str(Path(p).resolve()) for p in paths]
    result = register_fleet(models, cameras, config, mc, fleet_config(args), engine=engine,
                            ray_address=getattr(args, "ray_address", None), workers=getattr(args, "workers", None),
                            outdir=outdir, files=files)
    doc = result.to_dict(files)
    if notes:
        doc["notes"] = notes
    fused = fuse_placed(args.fuse, result, models, cameras, doc, progress=not args.quiet)
    write_outputs(outdir, doc, fused)
    fl = doc["fleet"]
    extra = (f"  fleet: engine {fl.get('engine', engine)} ({fl.get('workers', 1)} workers), {fl['pairs_attempted']} pairs attempted "
             f"({fl['pairs_succeeded']} succeeded, {fl['pairs_resumed']} from an earlier run) of "
             f"{len(paths) * (len(paths) - 1) // 2} model pairs")
    report_many(args, result, [Path(p).name for p in paths], outdir, fused is not None, extra)
    raise_for_many(result, [Path(p).name for p in paths])
    return 0


def _register_pair(args, paths, cam_files, config, outdir) -> int:
    from ..fusion.fuse import fusion_mode, fusion_summary
    from ..io import read_cameras
    from ..io.registration_file import registration_json, write_outputs
    from ..registration.pipeline import register

    (a, b), checks, notes = _load_models(paths)
    cams_a, cams_b = (read_cameras(f) if f else None for f in cam_files)
    points = None
    if getattr(args, "points", None):
        from ..io.point_pairs import read_point_pairs

        src, dst, w = read_point_pairs(args.points)
        if dst is None or len(src) < 3:
            raise InputError(args.points, "register --points needs three or more pairs x,y,z (second model) -> "
                                          "X,Y,Z (first model)")
        points = (src, dst, w)
    mode = fusion_mode(args.fuse, (cams_a, cams_b), (len(a), len(b)))
    result = register(a, b, cams_a, cams_b, config=config, points=points)
    doc = registration_json([Path(p).name for p in paths], result, force=args.force)
    doc["models"][0]["path"], doc["models"][1]["path"] = (str(Path(p).resolve()) for p in paths)
    for entry, check in zip(doc["models"], checks):
        entry["input_check"] = check.to_dict()
    if notes:
        doc["notes"] = notes
    fused = None
    if result.success or (args.force and result.transform is not None):
        if not args.quiet:
            print(f"[photoreg] fusing ({mode}) {len(a)} + {len(b)} Gaussians", file=sys.stderr, flush=True)
        from ..geometry.sim3 import Sim3
        from ..fusion.fuse import fuse

        both = [cams_a, cams_b] if cams_a and cams_b else None  # select fusion uses them when both are given
        fused = fuse([a, b], [Sim3.identity(), result.transform], mode=mode,
                     cameras=both if mode in ("select", "visibility", "distill") else None, progress=not args.quiet)
        doc["fusion"] = {**fusion_summary(mode, [a, b], fused), "with_cameras": both is not None}
    write_outputs(outdir, doc, fused)
    if args.report:
        from ..report import write_report

        write_report(outdir / "report.html", a, b, result, cams_a, cams_b, config)
    report_pair(args, result, outdir)
    if not result.success:
        raise RegistrationFailed(f"registration failed: {result.reason}"
                                 + ("" if args.force else "; no fused.ply written (use --force to write it anyway)"))
    return 0


def _register_models(args, paths, cam_files, config, mc, outdir) -> int:
    from ..io import read_cameras
    from ..io.registration_file import write_outputs
    from ..multi.graph import register_many

    models, _, notes = _load_models(paths)
    cameras = [read_cameras(f) if f else None for f in cam_files]
    result = register_many(models, cameras, config=config, multi_config=mc)
    files = [Path(p).name for p in paths]
    doc = result.to_dict(files)
    for entry, p, cf in zip(doc["models"], paths, cam_files):
        entry["path"] = str(Path(p).resolve())
        entry["cameras"] = cf
    if notes:
        doc["notes"] = notes
    fused = fuse_placed(args.fuse, result, models, cameras, doc, progress=not args.quiet)
    write_outputs(outdir, doc, fused)
    report_many(args, result, files, outdir, fused is not None)
    raise_for_many(result, files)
    return 0


def fuse_placed(fuse: str, result, models, cameras, doc: dict, progress: bool = False):
    """The fused model of the placed models (None when fewer than two are placed); doc gets its "fusion"."""
    from ..fusion.fuse import fusion_mode, fusion_summary

    if result.n_placed < 2:
        return None
    placed = [k for k, T in enumerate(result.transforms) if T is not None]
    mode = fusion_mode(fuse, [cameras[k] for k in placed], [len(models[k]) for k in placed])
    fused = result.fuse(models, mode=mode, cameras=cameras, progress=progress)
    doc["fusion"] = fusion_summary(mode, [models[k] for k in placed], fused)
    return fused


def raise_for_many(result, files):
    if result.n_placed < 2:
        raise RegistrationFailed(f"no model could be registered to the first model ({files[0]}); no fused.ply written")
    if result.left_out:
        names = ", ".join(f"{files[k]} ({result.reasons.get(k, 'not connected')})" for k in result.left_out)
        raise ModelsLeftOut(f"{len(result.left_out)} of {len(files)} models left out of fused.ply: {names}",
                            result.left_out)


def report_many(args, result, files, outdir, wrote_fused, extra: str = ""):
    if args.json:
        print(json.dumps(json.loads((outdir / "registration.json").read_text()), indent=2))
        return
    lines = [f"placed {result.n_placed} of {len(files)} models in the frame of {files[0]}"]
    for k, T in enumerate(result.transforms):
        lines.append(f"  {files[k]}: {T}" if T is not None else f"  {files[k]}: LEFT OUT ({result.reasons.get(k, '')})")
    reg = [e for e in result.edges]
    lines.append(f"  pairs registered: {len(reg)} of {len(result.candidates)} model pairs "
                 f"({sum(e['success'] for e in reg)} succeeded): "
                 + ", ".join(f"{e['i']}-{e['j']} {e['confidence']:.2f}" for e in reg))
    if result.graph is not None:
        lc = result.graph.loop_closure()
        if lc["n_loops"]:
            t, g = lc["tree"], lc["global"]
            lines.append(f"  worst loop-closure error over {lc['n_loops']} loop(s), spanning tree -> global: rotation "
                         f"{t['rotation_deg']:.3f} -> {g['rotation_deg']:.3f} deg, translation "
                         f"{100 * t['translation_frac']:.3f} -> {100 * g['translation_frac']:.3f} %, scale "
                         f"{100 * t['scale_rel']:.3f} -> {100 * g['scale_rel']:.3f} %")
        else:
            lines.append("  no loops in the graph: the spanning tree is the solution")
    lines.append("  timings: " + ", ".join(f"{k} {v:.1f}s" for k, v in result.timings.items() if k != "n_pairs_registered"))
    if extra:
        lines.append(extra)
    lines.append(f"  wrote {outdir}/registration.json" + (" and fused.ply" if wrote_fused else ""))
    print("\n".join(lines))


def report_pair(args, result, outdir, extra: str = ""):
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


def add_fleet_options(s) -> None:
    g = s.add_argument_group("a fleet of models (photoreg.multi.fleet: retrieval neighbours, resumable, on Ray)")
    g.add_argument("--engine", choices=["auto", "inprocess", "ray"], default="auto",
                   help=f"where the pairwise registrations run: auto = every promising pair in this process "
                        f"below {FLEET_FROM} models, the fleet in this process from {FLEET_FROM} on; inprocess / ray: "
                        "the fleet (each model with its --neighbours most similar, resumable in OUTDIR/pairs) here or "
                        "as Ray tasks (pip install 'photoreg[ray]')")
    g.add_argument("--ray-address", metavar="HOST:PORT", help="an existing Ray cluster (default: a local Ray on "
                                                              "this machine's cores)")
    g.add_argument("--workers", type=int, help="local Ray: worker processes (default: the CPU count)")
    g.add_argument("--neighbours", type=int, help="fleet: each model registered with this many most similar "
                                                  "models (default 3; grown only for models left unconnected)")


def add_registration_options(s, multi: bool = True):
    from .options import add_config_options
    from ..multi.config import MultiConfig
    from ..registration.config import RegistrationConfig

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
    s = sub.add_parser("register", help=COMMAND_HELP["register"])
    s.add_argument("models", nargs="+", help="model files; the first defines the output frame")
    s.add_argument("--cameras-a", help="cameras of the first model (cameras.json, transforms.json, COLMAP, "
                                       "LLFF poses_bounds.npy)")
    s.add_argument("--cameras-b", help="cameras of the second model")
    s.add_argument("--points", metavar="FILE.csv",
                   help="known point pairs, a point of the second model -> the same point in the first "
                        "(x,y,z,X,Y,Z[,weight] per line, as `photoreg align` reads): one more hypothesis, "
                        "verified like the others (two models only)")
    s.add_argument("--fuse", choices=["auto", "select", "visibility", "concat", "resolve", "distill"], default="auto",
                   help="select (auto for two models with cameras, up to 100k Gaussians in all): keep, per "
                        "region, the Gaussians of the model whose own renders explain it (at both models' cameras "
                        "when given, else at chosen viewpoints); visibility (auto with cameras otherwise): drop "
                        "the Gaussians the other model's cameras contradict; concat (auto without cameras): stack "
                        "both models; resolve: per voxel, keep the model with the smaller Gaussians; distill "
                        "(every model's cameras needed; a short training run, tens of seconds to minutes): "
                        "select's Gaussians optimised to reproduce each model's own renders at its cameras")
    s.add_argument("--force", action="store_true", help="write fused.ply even if registration failed")
    s.add_argument("--report", action="store_true", help="also write OUTDIR/report.html (renders, plots, timings)")
    s.add_argument("--dinov2-model", help="local directory or hub id of a DINOv2 model (for --retrieval dinov2)")
    s.add_argument("--cameras", action="append", metavar="MODEL=FILE",
                   help="cameras of one model (repeatable), MODEL as given or its file name")
    add_fleet_options(s)
    add_registration_options(s)
    s.set_defaults(func=cmd_register)
