"""`grains dem-trace`: one DEM (LIGGGHTS) rake through a granular bed -> the project's force CSV.

    grains dem-trace --csv OUT.csv[.gz] [--grain-d 0.007] [--cr 0.02] [--av 0.01] [--mv 0.1]
                     [--revolutions 5] [--depth 0.035] [--object-along 0.08 [--object-offset 0.01]]
                     [--seed 1] [--deck-only DIR] [--keep DIR] [--json]

Scene and time scaling: services/tools/dem/deck.py. --deck-only writes the deck and meshes without
running LIGGGHTS (`liggghts -in in.rake` in that directory runs it). The validation set of issue 16
is made with `python -m services.tools.dem.dataset`; the detector on it: services/tools/dem/judge.py.
"""
from __future__ import annotations

import json


def _cli_error():
    from services.tools.cli.errors import CliError
    return CliError


def register(sub) -> None:
    p = sub.add_parser("dem-trace", help="DEM (LIGGGHTS) rake: write a force CSV for calibrate/detect")
    p.add_argument("--csv", default=None, help="output CSV (.gz to compress); required unless --deck-only")
    p.add_argument("--grain-d", type=float, default=0.007, help="mean grain diameter, m (default 0.007)")
    p.add_argument("--cr", type=float, default=0.02, help="circular radius, m")
    p.add_argument("--av", type=float, default=0.01, help="advance per revolution, m")
    p.add_argument("--mv", type=float, default=0.1, help="motion velocity of the CSV's probe time (0, 1]")
    p.add_argument("--revolutions", type=float, default=5.0, help="rake length in revolutions")
    p.add_argument("--depth", type=float, default=0.035, help="probe tip below the surface, m")
    p.add_argument("--object-along", type=float, default=None,
                   help="a 2.5 cm vertical cylinder: its centre this far along the axis from the start, m")
    p.add_argument("--object-offset", type=float, default=0.0, help="its lateral offset from the centre line, m")
    p.add_argument("--dem-speed", type=float, default=0.5, help="probe path speed inside the DEM, m/s")
    p.add_argument("--dt", type=float, default=2e-4, help="DEM time step, s")
    p.add_argument("--youngs", type=float, default=None,
                   help="grain Young's modulus, Pa (default 5e6 (d/7mm)^2 (1e-4/dt)^2, as the DEM set)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--deck-only", default=None, metavar="DIR", help="write the deck into DIR, do not run it")
    p.add_argument("--keep", default=None, metavar="DIR", help="run in DIR and keep its files (log, forces)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


def scene_from_args(args):
    from services.tools.dem.deck import DemObject, DemScene

    youngs = args.youngs if args.youngs is not None else 5e6 * (args.grain_d / 0.007) ** 2 * (1e-4 / args.dt) ** 2
    obj = DemObject(along_m=args.object_along, offset_m=args.object_offset) if args.object_along is not None else None
    return DemScene(grain_d_m=args.grain_d, cr=args.cr, av=args.av, mv=args.mv, revolutions=args.revolutions,
                    depth_m=args.depth, obj=obj, seed=args.seed, dem_speed_m_s=args.dem_speed, dt_s=args.dt,
                    youngs_pa=youngs)


def run(args) -> int:
    import numpy as np

    from services.tools.dem.deck import deck_hash, write
    from services.tools.dem.run import DemError, run_scene

    CliError = _cli_error()
    try:
        scene = scene_from_args(args)
        scene.validate()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.deck_only:
        path = write(scene, args.deck_only)
        print(f"wrote {path} ({scene.n_grains()} grains, {scene.spiral_steps} spiral steps); "
              f"run it with: cd {args.deck_only} && nice -n 10 liggghts -in in.rake")
        return 0
    if not args.csv:
        raise CliError("--csv OUT is required (or --deck-only DIR)")
    try:
        tr = run_scene(scene, workdir=args.keep, keep=bool(args.keep))
    except DemError as exc:
        raise CliError(str(exc)) from None
    tr.to_csv(args.csv)
    hit = np.flatnonzero(tr.contact)
    out = {"csv": args.csv, "samples": len(tr), "duration_s": float(tr.t_s[-1]),
           "mean_f_xy_N": float(np.mean(tr.f_xy_N)), "contact_index": int(hit[0]) if len(hit) else None,
           "surface_z_m": tr.surface_z_m, "wall_s": tr.wall_s, "cpu_s": tr.cpu_s, "deck_sha256_16": deck_hash(scene),
           "scene": scene.to_dict()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{len(tr)} samples ({tr.t_s[-1]:.1f} s of probe time) -> {args.csv}; mean |F_xy| "
              f"{out['mean_f_xy_N']:.2f} N; contact at sample {out['contact_index']}; "
              f"LIGGGHTS {tr.wall_s:.0f} s wall, {tr.cpu_s:.0f} s CPU")
    return 0
