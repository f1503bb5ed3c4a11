"""`grains`: the one command-line entry point.

Each sub-command lives in its own module under services/tools/cli/ and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int`.
Modules import their heavy dependencies (sklearn, zenoh, matplotlib) inside the handler so that
`grains --help` and quick commands stay fast.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from services.tools.cli.errors import CliError
from shared.procs import install_stack_dumps

# One service process per core: BLAS threads would only fight each other on a 2-core rover computer.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

COMMAND_MODULES = [
    "services.tools.cli.cmd_trajectory",
    "services.tools.cli.cmd_sim_trace",
    "services.tools.cli.cmd_up",
    "services.tools.cli.cmd_demo",
    "services.tools.cli.cmd_ground",
    "services.tools.cli.cmd_topic",
    "services.tools.cli.cmd_bench",
    "services.tools.cli.cmd_detect",
    "services.tools.cli.cmd_bag",
    "services.tools.cli.cmd_rake",
    "services.tools.cli.cmd_explore",
    "services.tools.cli.cmd_foxglove",
    "services.tools.dem.cmd_dem_trace",
    "services.tools.cli.cmd_credentials",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="grains", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    install_stack_dumps()       # before the imports: a hang or a crash while importing leaves a stack
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"grains {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    # Run through the package module so `CliError` is one class, not a __main__ copy.
    from services.tools.cli.main import main as _main
    sys.exit(_main())
