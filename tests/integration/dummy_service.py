"""A minimal service for supervisor tests: heartbeats, and hangs (no heartbeats) on request."""
from __future__ import annotations

import sys

from shared.lifecycle import Service, run_service


class Dummy(Service):
    name = "dummy"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--name", default="dummy")


def main(argv=None) -> int:
    args_name = "dummy"
    if argv and "--name" in argv:
        args_name = argv[argv.index("--name") + 1]
    cls = type("DummyService", (Dummy,), {"name": args_name})
    return run_service(cls, argv)


if __name__ == "__main__":
    sys.exit(main())
