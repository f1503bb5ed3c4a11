"""`grains demo`: the whole mission in the sim from one command (services/tools/harness/mission.py)."""
from __future__ import annotations

from pathlib import Path

from services.tools.cli.errors import CliError


def register(sub) -> None:
    p = sub.add_parser("demo", help="the whole mission in the sim: calibrate, a proximity rake, explore; a report")
    p.add_argument("--material", default="sand", help="sand | cassia_seed | cat_litter | soybean")
    p.add_argument("--planet", default="earth", help="earth | moon | mars (gravity, and the link's light delay)")
    p.add_argument("--speed", type=float, default=0.0,
                   help="sim time / wall time; 0 (default) = as fast as the slowest consumer keeps up")
    p.add_argument("--slides", type=int, default=20, help="exploration slides")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--calibration", default=None, help="skip calibrating: use this calibration file")
    p.add_argument("--port", type=int, default=None, help="rover router port (default: a free one)")
    p.add_argument("--quick", action="store_true", help="short version (CI): the deployed calibration, exploration of a 20 x 20 cm patch done at its first outline")
    p.add_argument("--warm-start", action="store_true",
                   help="calibrate for warm-started rakes: scored after 3 revolutions, 3 cm at AV 1 cm (docs/blind_stretch.md)")
    p.set_defaults(func=run)


def run(args) -> int:
    from services.tools.harness.harness import MissionError
    from services.tools.harness.mission import DemoOptions, run_demo

    if args.slides < 1:
        raise CliError("--slides must be >= 1")
    opts = DemoOptions(material=args.material, planet=args.planet, speed=args.speed, seed=args.seed,
                       slides=args.slides, quick=args.quick, out=Path(args.out),
                       calibration=Path(args.calibration) if args.calibration else None, port=args.port,
                       warm_start=args.warm_start)
    try:
        result = run_demo(opts)
    except MissionError as exc:
        raise CliError(str(exc)) from None
    return 0 if result.ok else 1
