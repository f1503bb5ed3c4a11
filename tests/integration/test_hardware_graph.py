"""The hardware side as real processes on a private loopback port: router + sim + ft_reader +
arm_driver under `grains up` (a temporary registry, sim clock), a fake armed detector heartbeat
from the test, one short `grains rake` end to end; then SIGINT, exit 0 and no orphans."""
import json
import signal
import subprocess
import threading

import pytest

from shared.bus import ZenohBus
from shared.messages import Heartbeat
from shared.zenoh_config import client_config, endpoint
from tests.helpers import (children_of, free_port, free_port_pair, grains_cmd, pid_alive, registry_toml,
                           stacks_and_logs, wait_until)

pytestmark = pytest.mark.integration

def processes(can: str) -> list[dict]:
    # The sim waits for the arm driver as in deploy/processes.toml (--flow-lag 8 < its 0.25 s force
    # deadline): with ft_reader alone gating it, a loaded suite let the sim run 0.31 s of sim time
    # ahead of the samples the driver had seen, and the driver rightly called the force stale.
    return [
        {"name": "sim", "args": ["--scene", "sandbox_square", "--speed", "2", "--can-channel", can,
                                 "--flow-consumers", "ft_reader,arm_driver", "--flow-lag", "8",
                                 "--penetrate-speed", "0.05"]},
        {"name": "ft_reader", "args": ["--can-interface", "grains_loopback", "--can-channel", can, "--flow-ack"]},
        {"name": "arm_driver", "args": ["--backend", "sim", "--require-detector", "true", "--penetrate-speed", "0.05",
                                        "--flow-ack"]},
    ]


def test_one_rake_through_the_real_graph(tmp_path, procs):
    port = free_port_pair()
    can_channel = f"tcp/127.0.0.1:{free_port()}"
    reg = tmp_path / "processes.toml"      # restart never, a lenient watchdog: the supervisor has its own test
    reg.write_text(registry_toml(port, clock="sim", defaults={"restart": "never", "startup_grace_s": 60.0,
                                                               "watchdog_s": 30.0},
                                 processes=processes(can_channel)))
    up_log = tmp_path / "supervisor.log"       # the supervisor's own lines: starts, exits, watchdogs
    with open(up_log, "wb") as out:
        up = procs.start(grains_cmd("up", "--profile", "sim", "--registry", str(reg), "--port", str(port),
                                    "--log-dir", str(tmp_path / "logs")),
                         stdout=out, stderr=subprocess.STDOUT)
    ep = endpoint(port)
    stop_hb = threading.Event()
    beater = None
    bus = ZenohBus("test_detector", client_config(ep), retry_s=20.0)
    try:
        truth, heartbeats = [], {}
        bus.subscribe("truth", lambda m, _k: truth.append(m))
        bus.subscribe("heartbeat", lambda m, _k: heartbeats.__setitem__(m.service, m))
        pub = bus.publisher("heartbeat", service="jamming_detector")

        def detector_heartbeat():       # a fake armed detector, on the wall clock at 10 Hz
            while not stop_hb.wait(0.1):
                pub.put(Heartbeat(service="jamming_detector", pid=0, uptime_s=0.0, ready=True))
        beater = threading.Thread(target=detector_heartbeat, daemon=True)
        beater.start()
        try:
            wait_until(lambda: heartbeats.get("ft_reader") and heartbeats["ft_reader"].ready
                       and heartbeats.get("arm_driver") and heartbeats["arm_driver"].ready, 90.0,
                       what="ft_reader streaming and arm_driver connected")
        except AssertionError as exc:
            # say where every service is (a sim once spent > 20 s importing scipy under a loaded suite)
            raise AssertionError(f"{exc}\n--- supervisor ---\n{up_log.read_text(errors='replace')[-3000:]}\n"
                                 f"{stacks_and_logs(children_of(up.pid), tmp_path / 'logs')}") from None
        rake = subprocess.run(grains_cmd("rake", "--connect", ep, "--start", "0.1,0.1", "--goal", "0.13,0.1",
                                         "--kind", "linear", "--mv", "1.0", "--depth", "0.02", "--timeout", "60"),
                              capture_output=True, text=True, timeout=90)
        if rake.returncode != 0:        # where the graph stood when the rake got no answer
            pytest.fail(f"{rake.stdout}{rake.stderr}\n--- supervisor ---\n"
                        f"{up_log.read_text(errors='replace')[-3000:]}\n"
                        f"{stacks_and_logs(children_of(up.pid), tmp_path / 'logs', tail_chars=6000)}")
        result = json.loads(rake.stdout)
        assert result["outcome"] == "reached_goal"
        assert result["stop_xy"] == pytest.approx([0.13, 0.1], abs=1e-6)
        assert truth, "the sim published ground truth while the probe was in the bed"
        wait_until(lambda: heartbeats["ft_reader"].counters.get("tares", 0) >= 1, 10.0, what="a tare")
        assert heartbeats["ft_reader"].counters["lost"] == 0
    finally:
        stop_hb.set()
        if beater is not None:
            beater.join(5.0)        # its last put must not race the bus closing under it
        bus.close()
    kids = children_of(up.pid)
    # router + three services; if one is gone, the supervisor's log says which and why
    assert len(kids) == 4, f"{len(kids)} children\n--- supervisor ---\n{up_log.read_text(errors='replace')[-3000:]}"
    up.send_signal(signal.SIGINT)
    assert up.wait(30) == 0
    wait_until(lambda: not any(pid_alive(k) for k in kids), 10.0, what="every child to exit")


def test_rake_without_a_driver_fails_clearly(tmp_path, procs):
    port = free_port()
    router = procs.start(grains_cmd("router", "--port", str(port)), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    from shared.procs import port_open
    wait_until(lambda: port_open(port), 20.0, what="the router")
    rake = subprocess.run(grains_cmd("rake", "--connect", endpoint(port), "--start", "0.1,0.1", "--goal", "0.2,0.1",
                                     "--mv", "0.5"), capture_output=True, text=True, timeout=60)
    assert rake.returncode == 2 and "no arm driver" in rake.stderr
    assert procs.stop(router) == 0
