"""Starting and stopping the project's own processes, and finding loopback ports for them.

One place for what the supervisor, the benchmarks, the harness and the tests all do: build a
`grains` command line, find free loopback ports, stop a process by PID (SIGINT, wait, SIGKILL).
"""
from __future__ import annotations

import faulthandler
import os
import random
import signal
import socket
import subprocess
import sys

from shared.zenoh_config import SIM_CAN_PORT_OFFSET


def grains_cmd(*args: str) -> list[str]:
    """`grains ARGS` as this interpreter runs it (no dependence on PATH or on a console script)."""
    return [sys.executable, "-m", "services.tools.cli.main", *args]


# Listening ports come from below the kernel's ephemeral range (32768+ on Linux), so the outgoing
# connections of other processes never take a port between our check and our router's bind; under
# pytest-xdist each worker draws from its own slice, so two workers never pick the same port.
PORT_RANGE = (20000, 32000)
_rng = random.SystemRandom()


def _port_slice() -> tuple[int, int]:
    lo, hi = PORT_RANGE
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")           # "gw0", "gw1", ...
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if worker.startswith("gw") and worker[2:].isdigit() and count > 1:
        width = (hi - lo) // count
        lo = lo + int(worker[2:]) % count * width
        hi = lo + width
    return lo, hi


def free_port() -> int:
    lo, hi = _port_slice()
    for _ in range(200):
        port = _rng.randrange(lo, hi)
        if port_free(port):
            return port
    with socket.socket() as s:                  # a crowded range: any port the kernel gives
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def port_open(port: int, timeout_s: float = 0.2) -> bool:
    """Something accepts connections on loopback `port`."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_port_block(span: int = SIM_CAN_PORT_OFFSET + 1, attempts: int = 100) -> int:
    """A port P with P .. P+span-1 all free (rover router P, ground router P+1, sim CAN hub P+13:
    shared/zenoh_config.py)."""
    lo, hi = _port_slice()
    for _ in range(attempts):
        base = _rng.randrange(lo, hi - span)
        if all(port_free(base + k) for k in range(span)):
            return base
    raise RuntimeError("no free block of loopback ports")


def install_stack_dumps() -> None:
    """Every thread's stack to stderr on SIGUSR1 (which the supervisor's watchdog sends before it
    kills; a test's failure message asks for it too) and on a crash in native code. Skipped where
    stderr is no file (main() called in-process, under a test's capture): nothing to dump to."""
    try:
        faulthandler.enable()
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (AttributeError, ValueError, OSError, RuntimeError):
        pass


def handles_signal(pid: int, signum: int) -> bool:
    """Whether `pid` has a handler for `signum` (to a process without one, SIGUSR1 is fatal)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            caught = int(next(line for line in f if line.startswith("SigCgt:")).split()[1], 16)
    except (OSError, StopIteration, ValueError):
        return False
    return bool(caught >> (signum - 1) & 1)


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 5.0) -> int | None:
    """SIGINT (the one shutdown path of every service), then SIGKILL after `timeout_s`."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode


def grains_env(**extra: str) -> dict:
    """The environment of a project process: one BLAS thread each (2 cores, many processes), the
    repository importable."""
    import os

    from shared.process_registry import REPO_ROOT

    env = dict(os.environ)
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def spawn(argv: list[str], log=None, **popen_kw) -> subprocess.Popen:
    """Start a project process from the repository root; output to `log` (a path) or discarded."""
    from shared.process_registry import REPO_ROOT

    # a service or router started so stops by itself if we die (shared/lifecycle.py watch_parent):
    # a bench that failed half-way once left a sim running for an hour
    popen_kw.setdefault("env", grains_env(GRAINS_PARENT_PID=str(os.getpid())))
    popen_kw.setdefault("cwd", str(REPO_ROOT))
    popen_kw.setdefault("stdin", subprocess.DEVNULL)
    if log is None:
        popen_kw.setdefault("stdout", subprocess.DEVNULL)
        popen_kw.setdefault("stderr", subprocess.DEVNULL)
        return subprocess.Popen(argv, **popen_kw)
    with open(log, "ab") as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, **popen_kw)
