"""A minimal service for supervisor tests. `--stall-after S` stops its heartbeats after S seconds
(the process stays alive), so the watchdog has something to catch."""
from __future__ import annotations

import sys
import time

from shared.lifecycle import Service, run_service


class Dummy(Service):
    name = "dummy"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--stall-after", type=float, default=0.0)

    def heartbeat(self):
        if self.args.stall_after and time.monotonic() - self.started_mono > self.args.stall_after:
            raise RuntimeError("stalled on purpose")
        return super().heartbeat()


def main(argv=None) -> int:
    return run_service(Dummy, argv)


if __name__ == "__main__":
    sys.exit(main())
