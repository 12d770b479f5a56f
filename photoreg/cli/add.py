"""`photoreg add MAP_DIR NEW.ply`: one more submap registered against an existing fleet map's members
(photoreg.multi.fleet.add_to_map): the old pairs are read back, not registered again."""

from __future__ import annotations

import sys
from pathlib import Path

from . import COMMAND_HELP
from ..errors import InputError


def cmd_add(args) -> int:
    from ..fusion.fuse import NEEDS_CAMERAS
    from ..io import load_model, read_cameras
    from ..io.registration_file import write_outputs
    from ..io.safe import prepare_outdir
    from ..io.validate import load_for_registration
    from ..multi.fleet import add_to_map, read_map
    from .options import warn
    from .register import (fleet_config, fleet_engine, fuse_placed, raise_for_many, registration_config,
                           report_many)

    map_dir = Path(args.map_dir)
    if not (map_dir / "registration.json").is_file():
        raise InputError(map_dir, "not a map: no registration.json here (write one with photoreg register "
                                  "--engine inprocess|ray -o MAP_DIR)")
    the_map = read_map(map_dir)  # InputError for a map that is not a fleet's
    if args.fuse in NEEDS_CAMERAS:  # refused before any work, as photoreg register does
        missing = [Path(f).name for f, c in zip(the_map["files"], the_map["cameras"]) if c is None]
        missing += [] if args.cameras else [Path(args.model).name]
        if missing:
            raise InputError(None, f"--fuse {args.fuse} needs every model's cameras (the map's members' from "
                                   f"photoreg register --cameras, the new model's from --cameras); none for "
                                   f"{', '.join(missing)}")
    outdir = Path(args.output) if args.output else map_dir
    in_place = outdir.resolve() == map_dir.resolve()
    prepare_outdir(outdir, [args.model], overwrite=True if in_place else args.overwrite)
    # the map's own registration options unless some are given here
    given = any(getattr(args, dest, None) is not None for _, dest in getattr(args, "_cfg_fields_RegistrationConfig", []))
    config = registration_config(args) if given else None
    engine = fleet_engine(args, len(the_map["files"]) + 1) or "inprocess"
    (model,), _, notes = load_for_registration([args.model])
    warn(notes)
    cameras = read_cameras(args.cameras) if args.cameras else None
    result, doc = add_to_map(map_dir, model, cameras, config, fleet_config=fleet_config(args) if args.neighbours else None,
                             engine=engine, ray_address=args.ray_address, workers=args.workers, outdir=outdir,
                             file=str(Path(args.model).resolve()))
    members = [load_model(f) for f in the_map["files"]] + [model]
    member_cams = [read_cameras(c) if c is not None else None for c in the_map["cameras"]] + [cameras]
    files = [Path(m["file"]).name for m in doc["models"]]
    fused = fuse_placed(args.fuse, result, members, member_cams, doc, progress=not args.quiet)
    if notes:
        doc["notes"] = notes
    write_outputs(outdir, doc, fused)
    fl = doc["fleet"]
    extra = (f"  added {Path(args.model).name} as model {len(files) - 1}: {fl['registrations_run']} registrations run "
             f"(the map's {len(the_map['records'])} registered pairs reused)")
    if not args.quiet and in_place:
        print(f"[photoreg] updated the map in place: {outdir}", file=sys.stderr)
    report_many(args, result, files, outdir, fused is not None, extra)
    raise_for_many(result, files)
    return 0


def add_commands(sub) -> None:
    from ..registration.config import RegistrationConfig
    from .options import add_config_options
    from .register import REGISTRATION_HELP, _REG_CHOICES, _REG_SKIP

    s = sub.add_parser("add", help=COMMAND_HELP["add"])
    s.add_argument("map_dir", help="the map: OUTDIR of photoreg register --engine inprocess|ray")
    s.add_argument("model", help="the new model file")
    s.add_argument("--cameras", help="the new model's cameras (cameras.json, transforms.json, COLMAP, LLFF)")
    s.add_argument("-o", "--output", help="write the updated map here (default: update MAP_DIR in place)")
    s.add_argument("--engine", choices=["auto", "inprocess", "ray"], default="auto",
                   help="where its registrations run (auto: in this process)")
    s.add_argument("--ray-address", metavar="HOST:PORT", help="an existing Ray cluster")
    s.add_argument("--workers", type=int, help="local Ray: worker processes")
    s.add_argument("--neighbours", type=int, help="members registered against at a time (default: the map's)")
    s.add_argument("--fuse", choices=["auto", "select", "visibility", "concat", "resolve", "distill"], default="auto",
                   help="fusion of all members (as photoreg register; visibility and distill need every "
                        "member's cameras)")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--backend", default="auto", choices=["auto", "numba", "torch", "gsplat"], help="renderer")
    s.add_argument("--overwrite", action="store_true", help="replace outputs in -o OUTDIR")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--json", action="store_true", help="print registration.json")
    add_config_options(s, RegistrationConfig, REGISTRATION_HELP, skip=_REG_SKIP, choices=_REG_CHOICES,
                       rename={"retrieval_options": "retrieval-option", "coarse_options": "coarse-option"},
                       title="registration options (default: the map's own)")
    s.set_defaults(func=cmd_add)
