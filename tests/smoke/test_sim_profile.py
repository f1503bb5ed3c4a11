"""Smoke test of the whole sim profile: `grains up --profile sim` brings every registered service
alive, restarts one we kill, and stops everything on SIGINT with exit 0 and no orphans."""
import json
import os
import signal
import subprocess
import time

import pytest

from shared import credentials
from shared import topics as T
from shared.bus import ZenohBus
from shared.process_registry import load_registry
from shared.zenoh_config import client_config, endpoint
from tests.helpers import REPO, children_of, env, free_port_pair, grains_cmd, pid_alive, wait_until

pytestmark = pytest.mark.smoke


def _status(bus):
    replies = bus.query(T.topic("supervisor_status").key(), timeout_s=1.0)
    msg = bus.decode(T.topic("supervisor_status"), replies[0][1]) if replies else None
    return {p.name: p for p in msg.processes} if msg else None


def test_sim_profile_up_kill_restart_and_stop(tmp_path, procs):
    registry = load_registry()
    expected = {p.name for p in registry.for_profile("sim")}
    assert expected, "the sim profile has no services"
    port = free_port_pair()
    up = procs.start(grains_cmd("up", "--profile", "sim", "--port", str(port), "--quiet",
                                "--log-dir", str(tmp_path / "logs")),
                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    # the sim profile's routers require one credential per role: the dev directory that grains up
    # creates once (tests/conftest.py points GRAINS_STATE_DIR at a private folder); a test is the operator
    operator = credentials.role_file(credentials.SIM_DEV_DIR, "operator")
    creds_file = wait_until(lambda: (credentials.SIM_DEV_DIR / credentials.DICTIONARY).is_file() and operator, 30,
                            what="dev credentials written by grains up")
    bus = ZenohBus("smoke-test", client_config(endpoint(port), credentials=credentials.load(creds_file)),
                   retry_s=20.0)
    try:
        def all_alive():
            alive = {k.rsplit("/", 1)[-1] for pattern in (f"{T.LIVELINESS_PREFIX}/*", f"{T.GROUND_LIVELINESS_PREFIX}/*")
                     for k in bus.liveliness_get(pattern)}
            st = _status(bus)
            return st if st and expected <= alive | {n for n, p in st.items() if p.state == "running"} \
                and all(st[n].state == "running" for n in expected) else None
        st = wait_until(all_alive, 90, interval_s=0.2, what=f"every sim service alive: {sorted(expected)}")
        # with per-role access control on, every role is connected and the data flows (force samples
        # from ft_reader, the sim clock, the detector and the logger acking what they received)
        status = json.loads(subprocess.run(grains_cmd("status", "--json", "--connect", endpoint(port),
                                                      "--ground-connect", endpoint(port + 1), "--window", "3"),
                                           capture_output=True, timeout=60, check=True, env=env(), cwd=str(REPO)).stdout)
        assert all(status["roles"].values()), status["roles"]
        rates = {r["service"]: r["rates_hz"] for r in status["services"]}
        assert rates["ft_reader"].get("wrench", 0) > 0 and rates["sim"].get("clock", 0) > 0, rates
        assert rates["jamming_detector"].get("flow_ack", 0) > 0 and rates["logger"].get("flow_ack", 0) > 0, rates
        victim = sorted(expected)[0]
        old_pid = st[victim].pid
        os.kill(old_pid, signal.SIGKILL)
        wait_until(lambda: (s := _status(bus)) and s[victim].pid not in (None, old_pid)
                   and s[victim].state == "running", 60, interval_s=0.2, what=f"{victim} restarted")
    finally:
        bus.close()
    kids = children_of(up.pid)
    t0 = time.monotonic()
    up.send_signal(signal.SIGINT)
    rc = up.wait(20)
    took = time.monotonic() - t0
    out = up.stdout.read().decode(errors="replace")
    assert rc == 0, out[-3000:]
    assert kids and all(not pid_alive(k) for k in kids), "orphans left behind"
    print(f"\nsim profile: {len(expected)} services; Ctrl-C to last process gone: {took:.2f} s")
