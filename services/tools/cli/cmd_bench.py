"""`grains bench NAME [options] [--json]`: benchmarks. They report figures; they never assert.

Each bench is a function `bench_x(args) -> dict` in some module, registered below as
"module:function". The module may define `bench_x_arguments(parser)` to add options. Modules are
imported only when their bench runs (sklearn, zenoh and friends are slow to import).
"""
from __future__ import annotations

import argparse
import importlib
import json

BENCHES: dict[str, str] = {
    "sensor": "services.tools.bench.sensor:bench_sensor",
    "stop": "services.tools.bench.stop:bench_stop",
    "bus": "services.tools.bench.bus:bench_bus",
    "gp": "services.tools.bench.gp:bench_gp",
    "logger": "services.tools.bench.logger:bench_logger",
    "link": "services.tools.bench.link:bench_link",
    "explore": "services.tools.bench.explore:bench_explore",
    "proximity": "services.tools.bench.proximity:bench_proximity",
    "graph": "services.tools.bench.graph:bench_graph",
    "faults": "services.tools.bench.faults:bench_faults",
    "falsealarm": "services.tools.bench.falsealarm:bench_falsealarm",
}


# `--quick` of a bench that has no such option of its own: the CI size (tests/smoke/test_benches.py
# runs every bench so; a bench no test runs can break unnoticed).
QUICK_ARGS: dict[str, list[str]] = {
    "sensor": ["--rate", "100", "--seconds", "1"],
    "stop": ["--stops", "5"],
    "bus": ["--trips", "200", "--stream-hz", "200", "--stream-s", "1"],
    "gp": ["--windows", "300", "--n", "1", "--horizon", "200", "--fast-window", "500", "--sklearn-window", "300"],
    "logger": ["--core-messages", "2000", "--rates", "500", "--step-s", "1"],
    "link": ["--n", "40", "--real-n", "0"],
    "falsealarm": ["--rakes", "1", "--length", "0.08"],
}


def register(sub) -> None:
    p = sub.add_parser("bench", help=f"benchmarks: {', '.join(sorted(BENCHES))}")
    p.add_argument("name", choices=sorted(BENCHES))
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=run)


def run(args) -> int:
    module_name, func_name = BENCHES[args.name].split(":")
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"grains bench {args.name}")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    add_args = getattr(module, f"{func_name}_arguments", None)
    if add_args is not None:
        add_args(parser)
    rest = list(args.rest)
    if args.name in QUICK_ARGS:
        parser.add_argument("--quick", action="store_true", help=f"CI size: {' '.join(QUICK_ARGS[args.name])}")
        if "--quick" in rest:           # the preset first: options given on the command line win
            rest = QUICK_ARGS[args.name] + [a for a in rest if a != "--quick"]
    bench_args = parser.parse_args(rest)
    result = getattr(module, func_name)(bench_args)
    if bench_args.json:
        print(json.dumps(result, indent=1, default=float))
    else:
        for k, v in result.items():
            print(f"{k:32s} {v}")
    return 0
