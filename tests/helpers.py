"""Test helpers: free loopback ports, waiting on conditions with deadlines, processes stopped by PID."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from pathlib import Path

from shared.procs import free_port, grains_cmd, grains_env, handles_signal, stop_process  # noqa: F401 (the tests import them from here)

REPO = Path(__file__).resolve().parent.parent




def registry_toml(port: int, *, clock: str, defaults: dict, processes: list[dict]) -> str:
    """A private process registry (deploy/processes.toml's format) for a test: profile "sim" with the
    rover router on `port` (the ground router's port is port + 1). Each process is a dict of its
    fields; `module` defaults to services.<name>.main, `profiles` to ["sim"]."""
    def value(v):
        return json.dumps(v) if isinstance(v, (str, list)) else str(v)   # JSON strings/arrays are TOML

    lines = ["[profiles.sim]", f"clock = {value(clock)}", 'routers = ["rover"]',
             "[routers.rover]", f"port = {port}", "[routers.ground]", f"port = {port + 1}", "[defaults]"]
    lines += [f"{k} = {value(v)}" for k, v in defaults.items()]
    for proc in processes:
        proc = {"module": f"services.{proc['name']}.main", "profiles": ["sim"], **proc}
        lines += ["[[process]]"] + [f"{k} = {value(v)}" for k, v in proc.items()]
    return "\n".join(lines) + "\n"


def free_port_pair() -> int:
    """A port P such that P and P+1 are both free (rover and ground routers)."""
    for _ in range(50):
        p = free_port()
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p + 1))
            except OSError:
                continue
        return p
    raise RuntimeError("no free port pair")


def wait_until(cond, timeout_s: float, interval_s: float = 0.02, what: str = "condition"):
    """Poll `cond()` until it returns a truthy value or the deadline passes (then AssertionError)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(interval_s)   # polling interval of a deadline-bounded wait


env = grains_env


class Procs:
    """Processes started by a test; `stop_all` stops each by PID (SIGINT, then SIGKILL)."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, argv, **kw) -> subprocess.Popen:
        kw.setdefault("env", env())
        kw.setdefault("cwd", str(REPO))
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen(argv, **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, timeout_s: float = 5.0) -> int:
        return stop_process(p, timeout_s)

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0): check its state
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def stacks_and_logs(pids: list[int], log_dir, wait_s: float = 5.0, tail_chars: int = 3000) -> str:
    """For a failure message: SIGUSR1 to each pid (services dump every thread's stack to their log,
    shared/lifecycle.py), then the tail of every log in `log_dir` once the dumps are written."""
    import signal
    from pathlib import Path

    logs = sorted(Path(log_dir).glob("*.log"))
    sizes = {p: p.stat().st_size for p in logs}
    for pid in pids:
        if handles_signal(pid, signal.SIGUSR1):      # only those that handle it: to others it is fatal
            try:
                os.kill(pid, signal.SIGUSR1)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not all(p.stat().st_size > sizes[p] for p in logs):
        time.sleep(0.05)        # polling files for the dumps, bounded by the deadline
    return "\n".join(f"--- {p.name} ---\n{p.read_text(errors='replace')[-tail_chars:]}" for p in logs)


def children_of(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    out.append(int(entry))
            except (FileNotFoundError, IndexError, ValueError):
                pass
    return out
