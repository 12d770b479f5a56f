"""`photoreg demo`: the built-in procedural room, two models (or --models N) under known transforms."""

from __future__ import annotations

from . import COMMAND_HELP
from ..errors import InputError, RegistrationFailed
from .register import add_registration_options, multi_config, raise_for_many, registration_config, report_many, report_pair


def cmd_demo(args) -> int:
    from ..demo.run import run_demo, write_demo_outputs
    from ..io.safe import prepare_outdir

    if getattr(args, "models", None) is not None:  # demo with N models
        return _demo_many(args)
    if not 0.05 <= args.overlap <= 0.9:
        raise InputError(None, f"--overlap must be in [0.05, 0.9], got {args.overlap}")
    config = registration_config(args)
    outdir = prepare_outdir(args.output, [], args.overwrite)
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
                      f"both models stacked, without the fusion rule: {e['psnr_concat']:.2f} dB)")
    report_pair(args, out["result"], outdir, extra)
    if not out["result"].success:
        raise RegistrationFailed(f"demo registration failed: {out['result'].reason}")
    return 0


def _demo_many(args) -> int:
    from ..demo.multi import run_demo_many
    from ..io import save_model, write_cameras_json
    from ..io.registration_file import write_json
    from ..io.safe import prepare_outdir

    n = args.models
    if not 2 <= n <= 12:
        raise InputError(None, f"--models must be between 2 and 12, got {n}")
    config, mc = registration_config(args), multi_config(args)
    outdir = prepare_outdir(args.output, [], args.overwrite)
    out = run_demo_many(n, args.layout, args.seed, config=config, multi_config=mc, n_gaussians=args.gaussians,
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
    raise_for_many(result, files)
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


def add_commands(sub) -> None:
    s = sub.add_parser("demo", help=COMMAND_HELP["demo"])
    s.add_argument("--overlap", type=float, default=0.5, help="fraction of the room both models see, in [0.05, 0.9]")
    s.add_argument("--gaussians", type=int, default=40_000, help="Gaussians in the generated scene")
    s.add_argument("--models", type=int, help="number of partial models (default: the two-model demo)")
    s.add_argument("--layout", choices=["ring", "chain"], default="ring",
                   help="with --models: camera arcs in a ring around the room or an open chain")
    s.add_argument("--unrelated", type=int, default=0,
                   help="with --models: add this many models of an unrelated room (must be left out)")
    add_registration_options(s)
    s.set_defaults(func=cmd_demo)
