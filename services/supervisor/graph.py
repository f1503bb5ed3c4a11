"""`SupervisedGraph`: a profile's processes under a Supervisor (core.py), plus the buses that feed its
watchdogs and publish rover/supervisor/status (1 Hz, also answered as a query for `grains status`).
`grains up` (main.py) runs one with a terminal; the demo harness and `grains explore` run missions
against one.
"""
from __future__ import annotations

import shutil
import tempfile
import threading
import time

from shared import credentials
from shared import topics as T
from shared.bus import ZenohBus
from shared.messages import ProcessStatus, SupervisorStatus
from shared.process_registry import load_registry
from shared.zenoh_config import client_config
from services.supervisor.core import Supervisor


class GraphError(RuntimeError):
    """The graph could not start (port in use, missing credentials, a router that died)."""


def _auth_dirs(prof, connect, explicit) -> dict[str, str]:
    """segment -> credentials directory, for a profile with `auth = true` (shared/credentials.py).
    An external rover router (--connect) gets credentials only if some are configured."""
    if not prof.auth:
        return {}
    path = str(credentials.resolve_for_profile(prof.name, explicit))
    dirs = {seg: path for seg in prof.routers}
    if connect and credentials.find(explicit) is None:
        dirs.pop("rover", None)
    return dirs


class SupervisedGraph:
    """A profile's processes under a Supervisor, plus the buses that feed its watchdogs."""

    def __init__(self, profile: str, *, registry_path=None, rover_port=None, ground_port=None, connect=None,
                 log_dir=None, extra_args=None, credentials_file=None):
        self.profile = profile
        self.registry = load_registry(registry_path) if registry_path else load_registry()
        self._own_run_dir = None if log_dir else tempfile.mkdtemp(prefix="grains-run-")
        self.run_dir = log_dir or self._own_run_dir
        try:
            self.auth = _auth_dirs(self.registry.profiles[profile], connect, credentials_file)
            self.sup = Supervisor(self.registry, profile, rover_port=rover_port, ground_port=ground_port,
                                  connect=connect, log_dir=log_dir, extra_args=extra_args, credentials=self.auth,
                                  run_dir=self.run_dir)
        except (credentials.CredentialsError, RuntimeError) as exc:
            raise GraphError(str(exc)) from None
        self.connect = connect
        self.buses: list[ZenohBus] = []
        self._status_pub = None
        self._last_status = 0.0

    def credentials_for(self, segment: str, role: str = credentials.CLIENT_ROLE):
        """What a session of `role` presents to the `segment` router (the demo harness, tools and
        tests driving the graph are the operator)."""
        if segment not in self.auth:
            return None
        return credentials.load(credentials.role_file(self.auth[segment], role))

    def start(self) -> None:
        try:
            self.sup.start()
        except RuntimeError as exc:
            self.sup.stop()
            raise GraphError(str(exc)) from None
        routers = self.sup.profile.routers
        for seg, hb_topic in (("rover", "heartbeat"), ("ground", "ground_heartbeat")):
            if seg not in routers and not (seg == "rover" and self.connect):
                continue
            bus = ZenohBus("supervisor", client_config(self.sup.endpoint_for(seg),
                                                       credentials=self.credentials_for(seg, "supervisor")))
            bus.subscribe(hb_topic, lambda hb, _k: self.sup.on_heartbeat(hb.service))
            bus.liveliness_token(T.session_liveliness_key("supervisor", seg))   # `grains status`: roles connected
            self.buses.append(bus)
        if self.buses:
            rover_bus = self.buses[0]
            self._status_pub = rover_bus.publisher("supervisor_status")
            rover_bus.queryable(T.topic("supervisor_status").key(),
                                lambda _p: self.snapshot().model_dump_json().encode())

    def snapshot(self) -> SupervisorStatus:
        return SupervisorStatus(profile=self.profile, processes=[ProcessStatus(**r) for r in self.sup.table()])

    def poll(self) -> None:
        """One supervision step; publishes the status once a second."""
        self.sup.poll()
        now = time.monotonic()
        if self._status_pub is not None and now - self._last_status >= 1.0:
            self._last_status = now
            self._status_pub.put(self.snapshot())

    def supervise_in_background(self, stop: threading.Event, period_s: float = 0.05) -> threading.Thread:
        def loop():
            while not stop.wait(period_s):
                self.poll()
        th = threading.Thread(target=loop, name="supervise", daemon=True)
        th.start()
        return th

    def stop(self) -> float:
        for bus in self.buses:
            bus.close()
        self.buses = []
        took = self.sup.stop()
        if self._own_run_dir:
            shutil.rmtree(self._own_run_dir, ignore_errors=True)
        return took
