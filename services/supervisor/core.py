"""The supervisor core: start a profile's processes, restart them, watch them, stop them all.

Processes are separate OS processes started with subprocess (fork+exec: nothing runs in the child
before exec, so the supervisor's own zenoh session is never inherited). Each child gets
GRAINS_PARENT_PID and stops by itself if the supervisor vanishes (shared/lifecycle.py), so even a
SIGKILLed supervisor leaves no orphans behind.

Policy per process (deploy/processes.toml): restart always / on-failure / never, exponential
backoff, a restart limit within a window, and a heartbeat watchdog in wall time. Shutdown sends
SIGINT to every service, waits, SIGKILLs what is left, then stops the routers the same way.
The bus is injected: `on_heartbeat(name)` is called by the shell for every heartbeat received.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field

from shared.process_registry import ProcessSpec, Registry, REPO_ROOT
from shared.credentials import DICTIONARY
from shared.procs import grains_cmd, handles_signal, port_open
from shared.zenoh_config import SIM_CAN_PORT_OFFSET
from shared.topics import ROLES
from shared.zenoh_config import endpoint

log = logging.getLogger("grains.supervisor")

STOP_SERVICES_S = 3.0   # SIGINT -> SIGKILL for services
STOP_ROUTERS_S = 2.0    # then the same for routers (services + routers stay within 5 s)
DUMP_WAIT_S = 0.2       # a watchdog's SIGUSR1 (stack dump to the log) -> SIGINT


@dataclass
class Managed:
    spec: ProcessSpec | None          # None for routers
    name: str
    argv: list[str]
    is_router: bool = False
    port: int | None = None
    proc: subprocess.Popen | None = None
    state: str = "pending"            # pending | starting | running | backoff | failed | stopped
    restarts: int = 0
    restart_times: list[float] = field(default_factory=list)
    next_start: float = 0.0
    started_at: float = 0.0
    last_heartbeat: float | None = None
    last_exit: int | None = None
    reason: str = ""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc and self.proc.poll() is None else None


def _fill(arg: str, placeholders: dict[str, str]) -> str:
    """Registry args may name `{ground_endpoint}`, `{ground_credentials}`, `{run_dir}`, ... (no str.format:
    other braces in an argument stay as they are)."""
    for name, value in placeholders.items():
        arg = arg.replace("{" + name + "}", value)
    return arg


class Supervisor:
    def __init__(self, registry: Registry, profile: str, *, rover_port: int | None = None,
                 ground_port: int | None = None, connect: str | None = None,
                 extra_args: dict[str, list[str]] | None = None, log_dir: str | None = None,
                 credentials: dict[str, str] | None = None, run_dir: str = ""):
        self.registry = registry
        self.profile = registry.profiles[profile]
        self.ports = {
            "rover": rover_port or registry.routers["rover"].port,
            "ground": ground_port or registry.routers["ground"].port,
        }
        self.external_rover = connect
        self.log_dir = log_dir
        self.lock = threading.RLock()
        self.children: list[Managed] = []
        env_extra = extra_args or {}
        # segment -> credentials directory (shared/credentials.py): its router gets the dictionary and
        # the role rules (shared/acl.py), each of its processes presents its own role's file
        self.credentials = {seg: path for seg, path in (credentials or {}).items() if path}
        base = {"rover_endpoint": self.endpoint_for("rover"), "ground_endpoint": self.endpoint_for("ground"),
                "run_dir": run_dir,
                # the simulated F/T sensor's CAN hub sits beside the rover router's port, so
                # two graphs on different --port never share a sensor bus
                "sim_can_channel": endpoint(self.ports["rover"] + SIM_CAN_PORT_OFFSET)}
        for rname in self.profile.routers:
            if rname == "rover" and connect:
                continue
            auth = (["--dictionary-file", os.path.join(self.credentials[rname], DICTIONARY), "--acl"]
                    if rname in self.credentials else [])
            self.children.append(Managed(None, f"router_{rname}", grains_cmd(
                "router", "--port", str(self.ports[rname]), "--name", rname, *auth), is_router=True,
                port=self.ports[rname]))
        for spec in registry.for_profile(profile):
            ep = self.endpoint_for(spec.segment)
            own = {seg: self.role_credentials(seg, spec.name) for seg in self.credentials}
            placeholders = {**base, "rover_credentials": own.get("rover", ""), "ground_credentials": own.get("ground", "")}
            auth = ["--credentials", own[spec.segment]] if spec.segment in own else []
            own_args = [_fill(a, placeholders) for a in spec.args_for(profile)]
            argv = grains_cmd("service", "--registry", str(registry.path), spec.name, "--connect", ep, "--clock", self.profile.clock,
                              "--profile", profile, *auth, *own_args, *env_extra.get(spec.name, []))
            self.children.append(Managed(spec, spec.name, argv))

    def role_credentials(self, segment: str, role: str) -> str:
        """The credentials file `role` presents to the `segment` router (every process has its own)."""
        if role not in ROLES:
            raise RuntimeError(f"process {role!r} has no role in shared/topics.py ROLES: its router "
                               f"would let it do nothing")
        return os.path.join(self.credentials[segment], role)

    def endpoint_for(self, segment: str) -> str:
        if segment == "rover" and self.external_rover:
            return self.external_rover
        return endpoint(self.ports[segment])

    # --- starting --------------------------------------------------------------------------
    def _env(self) -> dict:
        env = dict(os.environ)
        env["OPENBLAS_NUM_THREADS"] = "1"
        env["OMP_NUM_THREADS"] = "1"
        env["GRAINS_PARENT_PID"] = str(os.getpid())
        env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        return env

    def _spawn(self, m: Managed) -> None:
        out = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            out = open(os.path.join(self.log_dir, f"{m.name}.log"), "ab")
        # Own session: a terminal's Ctrl-C reaches the supervisor alone, which stops the graph in order
        # (no child exits on its own and gets restarted mid-shutdown); GRAINS_PARENT_PID keeps orphans out.
        m.proc = subprocess.Popen(m.argv, env=self._env(), cwd=str(REPO_ROOT), stdin=subprocess.DEVNULL,
                                  stdout=out or subprocess.DEVNULL, stderr=subprocess.STDOUT if out else None,
                                  start_new_session=True)
        if out:
            out.close()
        m.state = "starting"
        m.started_at = time.monotonic()
        m.last_heartbeat = None
        log.info("started %s (pid %d)", m.name, m.proc.pid)

    def start(self, router_timeout_s: float = 15.0) -> None:
        """Routers first (wait until they accept connections), then every service."""
        with self.lock:
            for m in self.children:
                if m.is_router:
                    if port_open(m.port):
                        raise RuntimeError(f"port {m.port} is already in use: another router running? "
                                           f"use --port or --connect")
                    self._spawn(m)
            deadline = time.monotonic() + router_timeout_s
            for m in self.children:
                if m.is_router:
                    while not port_open(m.port):
                        if m.proc.poll() is not None:
                            raise RuntimeError(f"{m.name} exited with {m.proc.returncode}")
                        if time.monotonic() > deadline:
                            raise RuntimeError(f"{m.name} did not open port {m.port}")
                        time.sleep(0.02)   # polling a port with a deadline
                    m.state = "running"
            for m in self.children:
                if not m.is_router:
                    self._spawn(m)

    # --- watching --------------------------------------------------------------------------
    def on_heartbeat(self, name: str) -> None:
        with self.lock:
            for m in self.children:
                if m.name == name and m.proc and m.proc.poll() is None:
                    m.last_heartbeat = time.monotonic()
                    if m.state == "starting":
                        m.state = "running"

    def _kill(self, m: Managed, timeout_s: float = 2.0, dump_stacks: bool = False) -> None:
        if not m.proc or m.proc.poll() is not None:
            return
        if dump_stacks and handles_signal(m.proc.pid, signal.SIGUSR1):
            # a hung process is about to go: first it writes where every thread is to its log
            m.proc.send_signal(signal.SIGUSR1)
            try:
                m.proc.wait(DUMP_WAIT_S)
            except subprocess.TimeoutExpired:
                pass
        m.proc.send_signal(signal.SIGINT)
        try:
            m.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            m.proc.kill()
            m.proc.wait(2.0)

    def _schedule_restart(self, m: Managed, now: float, why: str) -> None:
        spec = m.spec
        m.reason = why
        if m.is_router:
            # A dead router is restarted at once: clients reconnect on their own.
            self._spawn(m)
            m.restarts += 1
            return
        if spec.restart == "never" or (spec.restart == "on-failure" and m.last_exit == 0):
            m.state = "stopped"
            return
        m.restart_times = [t for t in m.restart_times if now - t < spec.restart_window_s]
        if len(m.restart_times) >= spec.max_restarts:
            m.state = "failed"
            m.reason = f"{why}; gave up after {spec.max_restarts} restarts in {spec.restart_window_s:.0f} s"
            log.error("%s: %s", m.name, m.reason)
            return
        # The first crash in a window restarts at once (a crash costs what the start costs: the
        # fault bench measured 0.5 s of a 1.3 s ft_reader outage in the backoff); repeats back off.
        recent = len(m.restart_times)
        delay = 0.0 if recent == 0 else min(spec.backoff_max_s, spec.backoff_initial_s * (2 ** (recent - 1)))
        m.restart_times.append(now)
        m.state = "backoff"
        m.next_start = now + delay
        log.warning("%s: %s; restart in %.1f s", m.name, why, delay)

    def poll(self) -> None:
        """One supervision step: reap exits, fire watchdogs, start what is due."""
        now = time.monotonic()
        with self.lock:
            for m in self.children:
                if m.state in ("starting", "running") and m.proc is not None:
                    rc = m.proc.poll()
                    if rc is not None:
                        m.last_exit = rc
                        self._schedule_restart(m, now, f"exited with {rc}")
                        continue
                    if m.is_router:
                        # a restarted router has no heartbeat: it is running again once it accepts connections
                        if m.state == "starting" and port_open(m.port, timeout_s=0.05):
                            m.state = "running"
                        continue
                    if not m.spec.watchdog_s:
                        continue
                    last = m.last_heartbeat
                    if last is None and now - m.started_at > m.spec.startup_grace_s:
                        self._kill(m, dump_stacks=True)
                        m.last_exit = m.proc.returncode
                        self._schedule_restart(m, now, f"no heartbeat within {m.spec.startup_grace_s:.0f} s of start")
                    elif last is not None and now - last > m.spec.watchdog_s:
                        self._kill(m, dump_stacks=True)
                        m.last_exit = m.proc.returncode
                        self._schedule_restart(m, now, f"watchdog: no heartbeat for {now - last:.1f} s")
                elif m.state == "backoff" and now >= m.next_start:
                    m.restarts += 1
                    self._spawn(m)

    # --- stopping --------------------------------------------------------------------------
    def stop(self) -> float:
        """Stop everything; returns the seconds it took. SIGINT, wait, SIGKILL."""
        t0 = time.monotonic()
        with self.lock:
            for group, budget in (([m for m in self.children if not m.is_router], STOP_SERVICES_S),
                                  ([m for m in self.children if m.is_router], STOP_ROUTERS_S)):
                live = [m for m in group if m.proc and m.proc.poll() is None]
                for m in live:
                    m.proc.send_signal(signal.SIGINT)
                deadline = time.monotonic() + budget
                for m in live:
                    try:
                        m.proc.wait(max(0.0, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        log.warning("%s did not stop within %.1f s: SIGKILL", m.name, budget)
                        m.proc.kill()
                        m.proc.wait(2.0)
                for m in group:
                    m.state = "stopped"
        return time.monotonic() - t0

    # --- reporting -------------------------------------------------------------------------
    def table(self) -> list[dict]:
        now = time.monotonic()
        with self.lock:
            return [{
                "name": m.name, "state": m.state, "pid": m.pid, "restarts": m.restarts,
                "last_exit": m.last_exit,
                "last_heartbeat_age_s": None if m.last_heartbeat is None else round(now - m.last_heartbeat, 2),
                "reason": m.reason,
            } for m in self.children]

    def all_running(self) -> bool:
        with self.lock:
            return all(m.state == "running" for m in self.children)


def render_table(rows: list[dict], profile: str) -> str:
    lines = [f"grains up --profile {profile}   (Ctrl-C stops everything)",
             f"{'process':18s} {'state':9s} {'pid':>7s} {'restarts':>8s} {'hb age':>7s}  note"]
    for r in rows:
        age = "-" if r["last_heartbeat_age_s"] is None else f"{r['last_heartbeat_age_s']:.1f}s"
        lines.append(f"{r['name']:18s} {r['state']:9s} {str(r['pid'] or '-'):>7s} {r['restarts']:>8d} "
                     f"{age:>7s}  {r['reason'][:60]}")
    return "\n".join(lines)
