"""`photoreg register M1 ... Mn` (three or more models, or --cameras M=FILE) and `photoreg demo --models N`.

Two models without --cameras go through commands.cmd_register unchanged."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError, ModelsLeftOut, RegistrationFailed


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
    from ..io import load_model

    try:  # the input validation of `photoreg register`, where present
        from ..io.validate import MIN_REGISTER_GAUSSIANS, clean_model
    except ImportError:  # pragma: no cover
        return [load_model(p) for p in paths], []
    import sys

    models, notes = [], []
    for p in paths:
        model, check = clean_model(load_model(p), p, min_gaussians=MIN_REGISTER_GAUSSIANS)
        models.append(model)
        notes += check.messages()
    for line in notes:
        print(f"photoreg: warning: {line}", file=sys.stderr)
    return models, notes


def cmd_register_many(args) -> int:
    from ..io import read_cameras, save_model
    from .commands import _config, _multi_config, _prepare_outdir, cmd_register, write_json
    from .multi import register_many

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
    if len(paths) == 2:  # the two-model command, exactly as before
        args.cameras_a, args.cameras_b, args.cameras = cam_files[0], cam_files[1], None
        return cmd_register(args)
    if args.fuse == "visibility" and not all(cam_files):
        missing = ", ".join(p for p, f in zip(paths, cam_files) if not f)
        raise InputError(None, f"--fuse visibility needs every model's cameras (--cameras MODEL=FILE); none for {missing}")
    config, multi_config = _config(args), _multi_config(args)
    outdir = _prepare_outdir(args.output, paths, args.overwrite)
    models, notes = _load_models(paths)
    cameras = [read_cameras(f) if f else None for f in cam_files]
    result = register_many(models, cameras, config=config, multi_config=multi_config)
    files = [Path(p).name for p in paths]
    doc = result.to_dict(files)
    for entry, p, cf in zip(doc["models"], paths, cam_files):
        entry["path"] = str(Path(p).resolve())
        entry["cameras"] = cf
    if notes:
        doc["notes"] = notes
    fused = None
    if result.n_placed >= 2:
        from .fuse import fusion_mode, fusion_summary

        placed = [k for k, T in enumerate(result.transforms) if T is not None]
        mode = fusion_mode(args.fuse, [cameras[k] for k in placed])
        fused = result.fuse(models, mode=mode, cameras=cameras)
        doc["fusion"] = fusion_summary(mode, [models[k] for k in placed], fused)
    write_json(outdir / "registration.json", doc)
    wrote_fused = False
    if fused is not None:
        save_model(fused, outdir / "fused.ply")
        wrote_fused = True
    elif (outdir / "fused.ply").is_file():  # left from an earlier run (--overwrite): it would not match
        (outdir / "fused.ply").unlink()
    report_many(args, result, files, outdir, wrote_fused)
    _raise_for(result, files)
    return 0


def _raise_for(result, files):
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


def cmd_demo_many(args) -> int:
    from ..demo.multi import run_demo_many
    from ..io import save_model, write_cameras_json
    from .commands import _config, _multi_config, _prepare_outdir, write_json

    n = args.models
    if not 2 <= n <= 12:
        raise InputError(None, f"--models must be between 2 and 12, got {n}")
    config, multi_config = _config(args), _multi_config(args)
    outdir = _prepare_outdir(args.output, [], args.overwrite)
    out = run_demo_many(n, args.layout, args.seed, config=config, multi_config=multi_config, n_gaussians=args.gaussians,
                        unrelated=args.unrelated)
    d, result = out["data"], out["result"]
    files = [f"model_{k:02d}.ply" for k in range(len(d["models"]))]
    for k, (m, cams) in enumerate(zip(d["models"], d["cameras"])):
        save_model(m, outdir / files[k])
        write_cameras_json(cams, outdir / f"cameras_{k:02d}.json")
    doc = result.to_dict(files)
    for entry, truth in zip(doc["models"], d["truths"]):
        entry["truth"] = truth.to_dict()["matrix"] if truth is not None else None
        entry["unrelated_scene"] = truth is None
    doc["demo"] = {"models": n, "layout": args.layout, "seed": args.seed, "unrelated": args.unrelated,
                   "overlap_iou": d["overlap"], "errors": out["errors"], "generation_s": out["generation_s"]}
    write_json(outdir / "registration.json", doc)
    wrote_fused = out["fused"] is not None
    if wrote_fused:
        save_model(out["fused"], outdir / "fused.ply")
    rows = [m for m in out["errors"]["models"] if "final" in m]
    extra = ""
    if rows:
        worst = {k: max(m["final"][k] for m in rows) for k in ("rotation_deg", "translation_frac", "scale_rel")}
        worst_t = {k: max(m["tree"][k] for m in rows if "tree" in m) for k in worst}
        extra = (f"  worst error vs truth over the placed models (spanning tree -> global): rotation "
                 f"{worst_t['rotation_deg']:.3f} -> {worst['rotation_deg']:.3f} deg, translation "
                 f"{100 * worst_t['translation_frac']:.3f} -> {100 * worst['translation_frac']:.3f} % of extent, "
                 f"scale {100 * worst_t['scale_rel']:.3f} -> {100 * worst['scale_rel']:.3f} %")
    report_many(args, result, files, outdir, wrote_fused, extra)
    _raise_for(result, files)
    return 0


def add_register_options(s) -> None:
    s.add_argument("--cameras", action="append", metavar="MODEL=FILE",
                   help="cameras of one model (repeatable), MODEL as given or its file name")


def add_demo_options(s) -> None:
    s.add_argument("--models", type=int, help="number of partial models (default: the two-model demo)")
    s.add_argument("--layout", choices=["ring", "chain"], default="ring",
                   help="with --models: camera arcs in a ring around the room or an open chain")
    s.add_argument("--unrelated", type=int, default=0,
                   help="with --models: add this many models of an unrelated room (must be left out)")
