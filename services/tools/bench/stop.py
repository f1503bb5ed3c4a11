"""`grains bench stop`: stop key published -> simulated arm halted, over many stops.

Real processes on private loopback ports: a router, the sim (speed 1, fast penetration and
retraction), ft_reader and arm_driver (--require-detector false: no detector runs here). For each
trial this process sends a short rake, waits until the controller reports the arm moving, then
publishes a StopCommand on rover/arm/cmd/stop and takes the wall time; the halt is observed here
on the controller's own state stream (rover/hw/arm/state, halt_cmd_id set, mode halted).
  bench latency   stop put -> halted controller state received here: three hops via the router
                  (bench -> arm_driver -> sim -> bench), so it over-states the arm's halt by one hop
  driver latency  RakeResult.halt_latency_ns: stop received by arm_driver -> halt report received
                  by arm_driver (two hops)
"""
from __future__ import annotations

import threading
import time

import numpy as np

from shared.procs import free_port, grains_cmd, spawn, stop_process


def _start(argv: list[str]):
    return spawn(grains_cmd(*argv))


def _stop(p) -> int:
    return stop_process(p, 10.0)


def bench_stop_arguments(p) -> None:
    p.add_argument("--stops", type=int, default=1000)
    p.add_argument("--max-seconds", type=float, default=100.0, help="stop early after this (wall)")


def bench_stop(args) -> dict:
    from shared.bus import ZenohBus
    from shared.messages import RakeCommand, StopCommand
    from shared.zenoh_config import client_config, endpoint

    port, can_channel = free_port(), f"tcp/127.0.0.1:{free_port()}"
    ep = endpoint(port)
    common = ["--connect", ep, "--clock", "sim"]
    procs = [_start(["router", "--port", str(port)])]
    procs.append(_start(["service", "sim", *common, "--speed", "1", "--can-channel", can_channel,
                         "--penetrate-speed", "1.0", "--retract-speed", "1.0"]))
    procs.append(_start(["service", "ft_reader", *common, "--can-interface", "grains_loopback",
                         "--can-channel", can_channel]))
    procs.append(_start(["service", "arm_driver", *common, "--require-detector", "false", "--tare-dwell-s", "0.02",
                         "--penetrate-speed", "1.0"]))
    try:
        # its own router may take a while to start on a loaded machine
        bus = ZenohBus("bench_stop", client_config(ep), retry_s=60.0)
    except ConnectionError:
        for p in reversed(procs):
            _stop(p)
        raise
    cond = threading.Condition()
    seen = {"moving_cmd": 0, "halt_id": None, "halt_t": 0, "results": {}, "driver_ready": False}

    def on_hw(st, _k):
        t = time.monotonic_ns()
        with cond:
            if st.mode == "moving":
                seen["moving_cmd"] = st.last_cmd_id
            if st.mode == "halted" and st.halt_cmd_id is not None and st.halt_cmd_id != seen["halt_id"]:
                seen["halt_id"], seen["halt_t"] = st.halt_cmd_id, t
            cond.notify_all()

    def on_result(res, _k):
        with cond:
            seen["results"][res.rake_id] = res
            cond.notify_all()

    def on_hb(hb, _k):
        with cond:
            seen["driver_ready"] = hb.ready
            cond.notify_all()

    def wait(pred, timeout_s):
        deadline = time.monotonic() + timeout_s
        with cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                cond.wait(left)
        return True

    bench_lat, driver_lat, outcomes = [], [], {}
    try:
        bus.subscribe("arm_hw_state", on_hw)
        bus.subscribe("rake_result", on_result)
        bus.subscribe("heartbeat", on_hb, service="arm_driver")
        rake_pub, stop_pub = bus.publisher("rake_cmd"), bus.publisher("stop")
        if not wait(lambda: seen["driver_ready"], 40.0):
            raise RuntimeError("arm_driver did not connect to the sim")
        t_start = time.monotonic()
        for i in range(1, args.stops + 1):
            if time.monotonic() - t_start > args.max_seconds:
                break
            with cond:
                before_moving, before_halt = seen["moving_cmd"], seen["halt_id"]
            rake_pub.put(RakeCommand(rake_id=i, start=(0.1, 0.1), goal=(0.3, 0.1), kind="linear", mv=1.0,
                                     depth=0.01))
            ok = wait(lambda: seen["moving_cmd"] != before_moving or i in seen["results"], 10.0)
            if not ok or i in seen["results"]:
                outcomes["no_motion"] = outcomes.get("no_motion", 0) + 1
                wait(lambda: i in seen["results"], 10.0)
                continue
            t0 = time.monotonic_ns()
            stop_pub.put(StopCommand(reason="bench", rake_id=i))
            if wait(lambda: seen["halt_id"] != before_halt, 5.0):
                bench_lat.append((seen["halt_t"] - t0) / 1e6)
            if wait(lambda: i in seen["results"], 10.0):
                res = seen["results"][i]
                outcomes[res.outcome.value] = outcomes.get(res.outcome.value, 0) + 1
                if res.halt_latency_ns is not None:
                    driver_lat.append(res.halt_latency_ns / 1e6)
        elapsed = time.monotonic() - t_start
    finally:
        bus.close()
        codes = [_stop(p) for p in reversed(procs)]

    def stats(a):
        a = np.asarray(a)
        if not len(a):
            return None
        return {"n": int(len(a)), "p50_ms": round(float(np.percentile(a, 50)), 3),
                "p99_ms": round(float(np.percentile(a, 99)), 3), "max_ms": round(float(a.max()), 3)}
    return {"method": "real router, sim (speed 1), ft_reader, arm_driver processes; per trial a short rake, "
                      "stop published once the controller reports motion; bench = stop put -> halted "
                      "controller state received by this process (3 hops); driver = RakeResult.halt_latency_ns, "
                      "stop received by arm_driver -> first halted report received by it (2 hops)",
            "stops_measured": len(bench_lat), "elapsed_s": round(elapsed, 1), "outcomes": outcomes,
            "stop_to_halted_seen_by_bench": stats(bench_lat),
            "stop_to_halt_confirmed_in_driver": stats(driver_lat),
            "exit_codes": dict(zip(["arm_driver", "ft_reader", "sim", "router"], codes))}
