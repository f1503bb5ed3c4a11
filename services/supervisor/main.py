"""`grains up`: run a profile under supervision.

Subscribes to: rover/health/* and ground/health/* (heartbeats feed the watchdogs).
Publishes: rover/supervisor/status (1 Hz) and answers it as a query for `grains status`.
"""
from __future__ import annotations

import logging
import shutil
import signal
import sys
import tempfile
import threading
import time

from shared import credentials
from shared import topics as T
from shared.bus import ZenohBus
from shared.messages import ProcessStatus, SupervisorStatus
from shared.process_registry import load_registry
from shared.zenoh_config import client_config
from services.supervisor.core import Supervisor, render_table

log = logging.getLogger("grains.supervisor")


def _auth_files(prof, run_dir: str, connect, explicit) -> dict[str, str]:
    """segment -> credentials file, for a profile with `auth = true` (shared/credentials.py).
    An external rover router (--connect) gets credentials only if some are configured."""
    if not prof.auth:
        return {}
    path = str(credentials.resolve_for_profile(prof.name, run_dir, explicit))
    files = {seg: path for seg in prof.routers}
    if connect and credentials.find(explicit) is None:
        files.pop("rover", None)
    return files


def up(profile: str, *, registry_path=None, rover_port=None, ground_port=None, connect=None,
       log_dir=None, extra_args=None, until=None, quiet=False, credentials_file=None) -> int:
    """Run until SIGINT/SIGTERM (or until `until()` returns True). Returns the exit code."""
    registry = load_registry(registry_path) if registry_path else load_registry()
    own_run_dir = None if log_dir else tempfile.mkdtemp(prefix="grains-run-")
    run_dir = log_dir or own_run_dir
    try:
        auth = _auth_files(registry.profiles[profile], run_dir, connect, credentials_file)
    except credentials.CredentialsError as exc:
        print(f"grains up: error: {exc}", file=sys.stderr)
        return 2
    sup = Supervisor(registry, profile, rover_port=rover_port, ground_port=ground_port, connect=connect,
                     log_dir=log_dir, extra_args=extra_args, credentials=auth, run_dir=run_dir)
    if auth and not quiet:
        print(f"[supervisor] routers require credentials; other grains commands: "
              f"export {credentials.ENV_VAR}={next(iter(auth.values()))}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        sup.start()
    except RuntimeError as exc:
        print(f"grains up: error: {exc}", file=sys.stderr)
        sup.stop()
        return 2
    buses = []
    segments = {"rover": ("heartbeat", "rover"), "ground": ("ground_heartbeat", "ground")}
    for seg, (hb_topic, _) in segments.items():
        if seg == "rover" or seg in sup.profile.routers:
            if seg == "ground" and seg not in sup.profile.routers:
                continue
            if seg == "rover" and "rover" not in sup.profile.routers and not connect:
                continue
            creds = credentials.load(auth[seg]) if seg in auth else None
            bus = ZenohBus("supervisor", client_config(sup.endpoint_for(seg), credentials=creds))
            bus.subscribe(hb_topic, lambda hb, _k: sup.on_heartbeat(hb.service))
            buses.append(bus)
    status_pub = None
    if buses and buses[0]:
        rover_bus = buses[0]

        def snapshot() -> SupervisorStatus:
            return SupervisorStatus(profile=profile, processes=[ProcessStatus(**r) for r in sup.table()])
        status_pub = rover_bus.publisher("supervisor_status")
        rover_bus.queryable(T.topic("supervisor_status").key(),
                            lambda _p: snapshot().model_dump_json().encode())
    tty = sys.stdout.isatty() and not quiet
    last_render = 0.0
    last_states: dict[str, str] = {}
    try:
        while not stop.is_set():
            sup.poll()
            now = time.monotonic()
            if now - last_render >= 1.0:
                last_render = now
                rows = sup.table()
                if status_pub is not None:
                    status_pub.put(SupervisorStatus(profile=profile, processes=[ProcessStatus(**r) for r in rows]))
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + render_table(rows, profile) + "\n")
                    sys.stdout.flush()
                elif not quiet:
                    for r in rows:
                        if last_states.get(r["name"]) != r["state"]:
                            print(f"[supervisor] {r['name']}: {r['state']} pid={r['pid']} "
                                  f"restarts={r['restarts']} {r['reason']}", flush=True)
                            last_states[r["name"]] = r["state"]
            if until is not None and until(sup):
                break
            stop.wait(0.05)
    finally:
        for bus in buses:
            bus.close()
        took = sup.stop()
        if own_run_dir:
            shutil.rmtree(own_run_dir, ignore_errors=True)
        print(f"[supervisor] stopped every process in {took:.2f} s", flush=True)
    return 0
