"""`grains up`: run a profile under supervision.

Subscribes to: rover/health/* and ground/health/* (heartbeats feed the watchdogs).
Publishes: rover/supervisor/status (1 Hz) and answers it as a query for `grains status`.

`SupervisedGraph` (graph.py) is the reusable part (the demo runs a mission against one); `up` adds the
terminal: a live status table, Ctrl-C / SIGTERM handling.
"""
from __future__ import annotations

import logging
import signal
import sys
import threading
import time

from shared import credentials
from services.supervisor.core import render_table
from services.supervisor.graph import GraphError, SupervisedGraph

__all__ = ["GraphError", "SupervisedGraph", "up"]

log = logging.getLogger("grains.supervisor")


def up(profile: str, *, registry_path=None, rover_port=None, ground_port=None, connect=None,
       log_dir=None, extra_args=None, until=None, quiet=False, credentials_file=None) -> int:
    """Run until SIGINT/SIGTERM (or until `until()` returns True). Returns the exit code."""
    try:
        graph = SupervisedGraph(profile, registry_path=registry_path, rover_port=rover_port,
                                ground_port=ground_port, connect=connect, log_dir=log_dir,
                                extra_args=extra_args, credentials_file=credentials_file)
    except GraphError as exc:
        print(f"grains up: error: {exc}", file=sys.stderr)
        return 2
    if graph.auth and not quiet:
        print(f"[supervisor] routers admit one credential per role (access control on); other grains "
              f"commands find the operator's, or: export {credentials.ENV_VAR}={next(iter(graph.auth.values()))}",
              flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        graph.start()
    except GraphError as exc:
        print(f"grains up: error: {exc}", file=sys.stderr)
        return 2
    tty = sys.stdout.isatty() and not quiet
    last_render = 0.0
    last_states: dict[str, str] = {}
    try:
        while not stop.is_set():
            graph.poll()
            now = time.monotonic()
            if now - last_render >= 1.0:
                last_render = now
                rows = graph.sup.table()
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + render_table(rows, profile) + "\n")
                    sys.stdout.flush()
                elif not quiet:
                    for r in rows:
                        if last_states.get(r["name"]) != r["state"]:
                            print(f"[supervisor] {r['name']}: {r['state']} pid={r['pid']} "
                                  f"restarts={r['restarts']} {r['reason']}", flush=True)
                            last_states[r["name"]] = r["state"]
            if until is not None and until(graph.sup):
                break
            stop.wait(0.05)
    finally:
        took = graph.stop()
        print(f"[supervisor] stopped every process in {took:.2f} s", flush=True)
    return 0
