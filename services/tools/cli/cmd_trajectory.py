"""`grains trajectory`: the periodicity prior (eq. S2) of a spiral rake."""
from __future__ import annotations

import json

from services.tools.cli.errors import CliError


def register(sub) -> None:
    p = sub.add_parser("trajectory", help="period prior and speed of a spiral (paper eq. S2)")
    p.add_argument("--cr", type=float, default=0.02, help="circular radius, m")
    p.add_argument("--av", type=float, default=0.01, help="advance per revolution, m")
    p.add_argument("--mv", type=float, required=True, help="motion velocity, 0..1")
    p.add_argument("--fs", type=float, default=62.5, help="F/T sampling rate, Hz")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from shared.trajectory import period_prior

    try:
        out = period_prior(args.cr, args.av, args.mv, args.fs)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:22s} {v:.6g}")
    return 0
