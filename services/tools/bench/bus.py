"""`grains bench bus`: typed round trips through a router between two processes, and a 1 kHz stream.

Starts a private router and an echo process on a free loopback port. The echo process decodes
every `bench_ping` (a WrenchSample, validated like any message) and republishes it as
`bench_pong`; this process measures round-trip times, then streams pings at 1 kHz and counts the
pongs that come back (loss = sent - echoed).
"""
from __future__ import annotations

import sys
import threading
import time

import numpy as np

from shared.bus import ZenohBus
from shared.messages import WrenchSample
from shared.topics import liveliness_key
from shared.procs import free_port, grains_cmd, spawn, stop_process
from shared.zenoh_config import client_config, endpoint


def _sample(i: int) -> WrenchSample:
    return WrenchSample(fx=1.0, fy=2.0, fz=0.5, tx=0.0, ty=0.0, tz=0.0, f_xy=2.236, sample_ns=i, sensor_seq=i)


def echo_main(connect: str) -> int:
    stop = threading.Event()
    import signal
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    bus = ZenohBus("bench-echo", client_config(connect))
    pong = bus.publisher("bench_pong")
    bus.subscribe("bench_ping", lambda msg, _k: pong.put(msg))
    bus.liveliness_token(liveliness_key("bench-echo"))
    stop.wait()
    bus.close()
    return 0


def bench_bus_arguments(p) -> None:
    p.add_argument("--trips", type=int, default=5000)
    p.add_argument("--stream-hz", type=float, default=1000.0)
    p.add_argument("--stream-s", type=float, default=5.0)


def bench_bus(args) -> dict:
    port = free_port()
    ep = endpoint(port)
    router = spawn(grains_cmd("router", "--port", str(port)))
    echo = None
    try:
        # its own router may take a while to start on a loaded machine
        bus = ZenohBus("bench-ping", client_config(ep), retry_s=60.0)
        echo = spawn([sys.executable, "-m", "services.tools.bench.bus", "--echo", ep], stdout=None, stderr=None)
        deadline = time.monotonic() + 15
        while not bus.liveliness_get(liveliness_key("bench-echo"), timeout_s=0.5):
            if time.monotonic() > deadline:
                raise RuntimeError("echo process did not come up")
        got = {}
        cond = threading.Condition()

        def on_pong(msg, _k):
            with cond:
                got[msg.sensor_seq] = time.perf_counter_ns()
                cond.notify_all()
        bus.subscribe("bench_pong", on_pong)
        ping = bus.publisher("bench_ping")
        # warm-up until the route is established both ways
        for i in range(1, 200):
            ping.put(_sample(-i))
            with cond:
                if cond.wait_for(lambda: -i in got, timeout=0.5):
                    break
        rtts = []
        lost = 0
        for i in range(1, args.trips + 1):
            t0 = time.perf_counter_ns()
            ping.put(_sample(i))
            with cond:
                if not cond.wait_for(lambda: i in got, timeout=1.0):
                    lost += 1
                    continue
            rtts.append(got[i] - t0)
        rtt_ms = np.array(rtts) / 1e6
        # 1 kHz stream, paced on the wall clock
        got.clear()
        base = 10_000_000
        n = int(args.stream_hz * args.stream_s)
        period = 1.0 / args.stream_hz
        t_start = time.perf_counter()
        for k in range(n):
            target = t_start + k * period
            while True:
                now = time.perf_counter()
                if now >= target:
                    break
                time.sleep(min(target - now, 0.0005))   # pacing the stream
            ping.put(_sample(base + k))
        t_sent = time.perf_counter() - t_start
        with cond:
            cond.wait_for(lambda: sum(1 for s in got if s >= base) >= n, timeout=5.0)
            received = sum(1 for s in got if s >= base)
        bus.close()
        return {
            "trips": len(rtts), "trips_lost": lost,
            "rtt_p50_ms": round(float(np.percentile(rtt_ms, 50)), 4),
            "rtt_p90_ms": round(float(np.percentile(rtt_ms, 90)), 4),
            "rtt_p99_ms": round(float(np.percentile(rtt_ms, 99)), 4),
            "rtt_max_ms": round(float(rtt_ms.max()), 4),
            "stream_target_hz": args.stream_hz, "stream_sent": n,
            "stream_send_rate_hz": round(n / t_sent, 1),
            "stream_echoed": received, "stream_loss": n - received,
            "stream_loss_pct": round(100.0 * (n - received) / n, 4),
            "topology": "ping client -> python router -> echo client -> router -> ping client (loopback TCP)",
        }
    finally:
        for p in (echo, router):
            stop_process(p)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--echo":
        sys.exit(echo_main(sys.argv[2]))
    sys.exit(2)
