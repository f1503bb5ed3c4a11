"""The supervisor with real processes on a private loopback port: restart on crash, watchdog,
clean stop on SIGINT with no orphans."""
import json
import signal
import subprocess
import time

import pytest

from shared import topics as T
from shared.bus import ZenohBus
from shared.zenoh_config import client_config, endpoint
from tests.helpers import children_of, free_port_pair, grains_cmd, pid_alive, registry_toml, wait_until

pytestmark = pytest.mark.integration

PROCESSES = [
    {"name": "dummy", "module": "tests.integration.dummy_service", "watchdog_s": 1.5},
    {"name": "staller", "module": "tests.integration.dummy_service", "watchdog_s": 1.5,
     "args": ["--stall-after", "2.0"], "restart": "never"},
]


def _status(bus):
    replies = bus.query(T.topic("supervisor_status").key(), timeout_s=1.0)
    if not replies:
        return None
    msg = bus.decode(T.topic("supervisor_status"), replies[0][1])
    return {p.name: p for p in msg.processes} if msg else None


def test_supervisor_restarts_watchdogs_and_stops_cleanly(tmp_path, procs):
    port = free_port_pair()
    reg = tmp_path / "processes.toml"
    # The staller runs under another service name so both can be told apart.
    reg.write_text(registry_toml(port, clock="wall", defaults={"backoff_initial_s": 0.2, "startup_grace_s": 30.0},
                                 processes=PROCESSES))
    up = procs.start(grains_cmd("up", "--profile", "sim", "--registry", str(reg), "--port", str(port),
                                "--quiet", "--log-dir", str(tmp_path / "logs")),
                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    bus = None
    try:
        bus = ZenohBus("test", client_config(endpoint(port)), retry_s=15.0)
        st = wait_until(lambda: (s := _status(bus)) and s["dummy"].state == "running" and s, 30,
                        what="dummy running")
        first_pid = st["dummy"].pid
        assert pid_alive(first_pid)
        # crash: SIGKILL by PID -> restarted with backoff
        import os
        os.kill(first_pid, signal.SIGKILL)
        st = wait_until(lambda: (s := _status(bus)) and s["dummy"].pid not in (None, first_pid)
                        and s["dummy"].state == "running" and s, 30, what="dummy restarted")
        assert st["dummy"].restarts >= 1
        # watchdog: the staller stops heartbeating but stays alive -> killed; restart=never -> stopped
        st = wait_until(lambda: (s := _status(bus)) and s["staller"].state == "stopped" and s, 30,
                        what="watchdog fired on the staller")
        assert "watchdog" in st["staller"].reason
        # before it killed the hung staller, the watchdog had it write its threads' stacks to its log
        assert "most recent call first" in (tmp_path / "logs" / "staller.log").read_text()
        # the operator's view from another terminal
        ep = endpoint(port)
        out = subprocess.run(grains_cmd("status", "--json", "--connect", ep, "--window", "1.5"),
                             capture_output=True, text=True, timeout=60)
        rows = {r["service"]: r for r in json.loads(out.stdout)["services"]}
        assert rows["dummy"]["alive"] and rows["dummy"]["restarts"] >= 1
        assert rows["dummy"]["rates_hz"].get("heartbeat", 0) > 0
        echo = subprocess.run(grains_cmd("topic", "echo", "heartbeat", "-n", "2", "--timeout", "20",
                                         "--connect", ep), capture_output=True, text=True, timeout=60)
        lines = [json.loads(x) for x in echo.stdout.splitlines()]
        assert len(lines) == 2 and lines[0]["type"] == "Heartbeat"
        hz = subprocess.run(grains_cmd("topic", "hz", T.topic("heartbeat").key(service="dummy"), "--window", "2", "--connect", ep),
                            capture_output=True, text=True, timeout=60)
        assert json.loads(hz.stdout)["rate_hz"] > 0
        listing = subprocess.run(grains_cmd("topic", "list"), capture_output=True, text=True, timeout=60)
        assert T.topic("stop").key() in listing.stdout
    finally:
        if bus is not None:
            bus.close()
    kids = children_of(up.pid)
    assert kids, "supervisor should have children"
    t0 = time.monotonic()
    up.send_signal(signal.SIGINT)
    rc = up.wait(15)
    took = time.monotonic() - t0
    out = up.stdout.read().decode()
    assert rc == 0, out
    assert all(not pid_alive(k) for k in kids), "orphans left behind"
    print(f"Ctrl-C to last process gone: {took:.2f} s")
