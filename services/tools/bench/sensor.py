"""`grains bench sensor`: CAN frame -> ft_reader -> subscriber, latency and loss at several rates.

Starts a router and a real ft_reader process on private loopback ports; this process plays the
sensor (it hosts the grains_loopback hub and sends the three frames of each sample at the rate)
and subscribes to rover/ft/wrench. Latency: wall time from sending a sample's last frame
(FT_STAMP, which completes it) to the WrenchSample arriving here. Loss: samples sent but never
received (after a drain of 1 s), and ft_reader's own counter-gap count.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from shared.procs import free_port, grains_cmd, spawn, stop_process


def bench_sensor_arguments(p) -> None:
    p.add_argument("--rate", default="62.5,100,1000", help="comma list of sample rates, Hz")
    p.add_argument("--seconds", type=float, default=5.0, help="per rate")


def _start(argv: list[str]):
    return spawn(grains_cmd(*argv))


def _stop(p) -> int:
    return stop_process(p, 10.0)


def bench_sensor(args) -> dict:
    import can

    from services.sim.hardware import FtCanEncoder
    from shared.bus import ZenohBus
    from shared.zenoh_config import client_config, endpoint

    rates = [float(r) for r in args.rate.split(",")]
    port, can_channel = free_port(), f"tcp/127.0.0.1:{free_port()}"
    ep = endpoint(port)
    canbus = can.Bus(interface="grains_loopback", channel=can_channel, hub=True)
    router = _start(["router", "--port", str(port)])
    reader = _start(["service", "ft_reader", "--connect", ep, "--can-interface", "grains_loopback",
                     "--can-channel", can_channel, "--stale-after-s", "0.5"])
    out: dict = {"method": "this process sends FT300-like CAN frames on grains_loopback; a real ft_reader "
                           "process decodes and publishes; latency = last frame sent -> WrenchSample received "
                           "here (router hop included)", "rates": {}}
    try:
        # its own router may take a while to start on a loaded machine
        bus = ZenohBus("bench_sensor", client_config(ep), retry_s=60.0)
    except ConnectionError:
        for p in (reader, router):
            _stop(p)
        canbus.shutdown()
        raise
    try:
        received: dict[int, int] = {}
        counters: dict = {}
        lock = threading.Lock()

        def on_wrench(w, _k):
            t = time.monotonic_ns()
            with lock:
                received.setdefault(w.sensor_seq, t)
        bus.subscribe("wrench", on_wrench)
        bus.subscribe("heartbeat", lambda hb, _k: counters.update(hb.counters), service="ft_reader")
        enc = FtCanEncoder()
        seq = 0
        # warm-up: until samples flow end to end
        deadline = time.monotonic() + 30.0
        while not received and time.monotonic() < deadline:
            seq += 1
            for f in enc.frames(seq, seq * 1000, np.zeros(6)):
                canbus.send(f)
            time.sleep(0.02)   # pacing the warm-up samples
        if not received:
            raise RuntimeError("ft_reader never published a sample")
        for rate in rates:
            with lock:
                received.clear()
            lost_before = counters.get("lost", 0.0)
            sent: dict[int, int] = {}
            period = 1.0 / rate
            n = int(args.seconds * rate)
            t0 = time.monotonic()
            w = np.array([1.0, 2.0, 3.0, 0.01, 0.02, 0.03])
            for i in range(n):
                target = t0 + i * period
                lag = target - time.monotonic()
                if lag > 0:
                    time.sleep(lag)   # the sensor's sample clock
                seq += 1
                frames = enc.frames(seq, int((time.monotonic() - t0) * 1e6), w)
                for f in frames:
                    canbus.send(f)
                sent[seq] = time.monotonic_ns()
            send_s = time.monotonic() - t0
            drain = time.monotonic() + 1.0
            while time.monotonic() < drain:
                with lock:
                    if all(s in received for s in sent):
                        break
                time.sleep(0.01)   # draining with a deadline
            with lock:
                lat = np.array([(received[s] - t) / 1e6 for s, t in sent.items() if s in received])
                got = sum(1 for s in sent if s in received)
            time.sleep(0.6)       # one heartbeat period, for ft_reader's own counters
            out["rates"][f"{rate:g}"] = {
                "sent": n, "received": got, "lost": n - got,
                "ft_reader_counter_gaps_lost": counters.get("lost", 0.0) - lost_before,
                "achieved_rate_hz": round(n / send_s, 1) if n else 0,
                "latency_ms_p50": round(float(np.percentile(lat, 50)), 3) if len(lat) else None,
                "latency_ms_p99": round(float(np.percentile(lat, 99)), 3) if len(lat) else None,
                "latency_ms_max": round(float(lat.max()), 3) if len(lat) else None,
            }
    finally:
        bus.close()
        out["exit_codes"] = {"ft_reader": _stop(reader), "router": _stop(router)}
        canbus.shutdown()
    return out
