"""`grains bench logger`: how many messages per second the logger writes without losing any.

1. In-process core: pre-encoded WrenchSample payloads straight into McapRecorder.write (and through
   the IngestQueue hand-off), the ceiling of the writer thread.
2. Across processes: a private router and a logger process on a free loopback port; this process
   publishes WrenchSamples (typed `put`, BLOCK QoS from the registry) at stepped target rates, waits
   for the logger's FlowAck of the step's last seq, then stops the logger (SIGTERM: clean finish)
   and counts, per step, the samples in the file against those sent. The sustained zero-loss rate
   is the highest achieved rate of a step with nothing missing.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from shared.procs import stop_process
from shared import topics as T
from shared.messages import WrenchSample
from services.logger.core import IngestQueue, McapRecorder


def bench_logger_arguments(p) -> None:
    p.add_argument("--core-messages", type=int, default=100_000)
    p.add_argument("--rates", default="2000,5000,10000,20000,40000,max",
                   help="comma-separated target rates (msgs/s) of the process steps; 'max' = unpaced")
    p.add_argument("--step-s", type=float, default=2.0)


def _sample(i: int) -> WrenchSample:
    # realistic, varying values so compression is not flattered
    return WrenchSample(fx=0.1 * (i % 97), fy=-0.05 * (i % 89), fz=1.5 + 1e-3 * (i % 7), tx=1e-3 * i % 1.0,
                        ty=0.0, tz=0.0, f_xy=0.2 * (i % 53), sample_ns=16_000_000 * i, sensor_seq=i, tared=True,
                        rake_id=1)


def bench_core(n: int, out_dir: Path) -> dict:
    from shared.bus import FakeNetwork

    net = FakeNetwork()
    pub = net.bus("bench").publisher("wrench")
    for i in range(n):
        pub.put(_sample(i))
    records = list(net.log)
    key = T.topic("wrench").key()
    t_base = time.time_ns()

    rec = McapRecorder(out_dir / "core", run_stamp="core")
    t0 = time.perf_counter()
    for i, (_k, payload) in enumerate(records):
        rec.write(key, payload, t_base + i * 1000)
        if i % 1000 == 0:
            rec.tick(t_base + i * 1000)
    rec.finish()
    dt_write = time.perf_counter() - t0
    size = rec.stats.bytes_closed

    rec2 = McapRecorder(out_dir / "queue", run_stamp="queue")
    q = IngestQueue(maxsize=n + 1)
    t0 = time.perf_counter()
    for _k, payload in records:
        q.offer(key, payload)
    while q.drain_into(rec2, timeout_s=0.0):
        pass
    rec2.finish()
    dt_queue = time.perf_counter() - t0
    return {
        "core_messages": n,
        "core_write_msgs_per_s": round(n / dt_write),
        "core_write_us_per_msg": round(dt_write / n * 1e6, 2),
        "core_queue_plus_write_msgs_per_s": round(n / dt_queue),
        "core_bytes_per_msg_on_disk": round(size / n, 1),
    }


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)   # polling interval of a bounded wait
    return True


def bench_processes(rates: list[float], step_s: float, out_dir: Path) -> dict:
    from shared import bag
    from shared.bus import ZenohBus
    from shared.zenoh_config import client_config, endpoint
    from shared.procs import free_port

    port = free_port()
    ep = endpoint(port)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    router = subprocess.Popen([sys.executable, "-m", "services.tools.cli.main", "router", "--port", str(port)], env=env, **quiet)
    logger = subprocess.Popen([sys.executable, "-m", "services.logger.main", "--connect", ep, "--out",
                               str(out_dir / "proc"), "--log-level", "WARNING"], env=env, **quiet)
    bus = None
    steps = []
    heartbeat = {}
    try:
        bus = ZenohBus("bench_logger", client_config(ep))
        if not _wait(lambda: bus.liveliness_get(T.liveliness_key("logger")), 20.0):
            return {"error": "logger did not come up"}
        acked = [0]
        bus.subscribe("flow_ack", lambda m, _k: acked.__setitem__(0, max(acked[0], m.last_seq)), consumer="logger")
        bus.subscribe("heartbeat", lambda m, _k: heartbeat.update(m.counters), service="logger")
        pub = bus.publisher("wrench")
        i = 0
        for rate in rates:
            first = i + 1
            t0 = time.perf_counter()
            end = t0 + step_s
            while (now := time.perf_counter()) < end:
                if rate == float("inf"):
                    target = i + 200
                else:   # catch up to the schedule, in bounded bursts
                    target = min(first - 1 + int((now - t0) * rate) + 1, i + 2000)
                while i < target:
                    i += 1
                    pub.put(_sample(i))
                if rate != float("inf"):
                    time.sleep(0.001)               # pacing the publisher
            sent_s = time.perf_counter() - t0
            last = i
            caught_up = _wait(lambda: acked[0] >= last, 15.0)
            steps.append({"target_msgs_per_s": rate if rate != float("inf") else "max", "first_seq": first,
                          "last_seq": last, "sent": last - first + 1,
                          "achieved_msgs_per_s": round((last - first + 1) / sent_s),
                          "logger_caught_up_s": round(time.perf_counter() - t0 - sent_s, 3) if caught_up else None})
        logger.send_signal(signal.SIGTERM)
        logger.wait(30)
        seqs = [0] * (i + 1)
        files = sorted((out_dir / "proc").glob("*.mcap"))
        for f in files:
            for _key, _log, msg in bag.iter_messages(f, ["wrench"]):
                if msg.header.seq <= i:
                    seqs[msg.header.seq] += 1
        for st in steps:
            got = sum(1 for s in range(st["first_seq"], st["last_seq"] + 1) if seqs[s])
            st["in_file"] = got
            st["lost"] = st["sent"] - got
        zero_loss = [st["achieved_msgs_per_s"] for st in steps if st["lost"] == 0]
        return {
            "proc_steps": steps,
            "proc_sustained_zero_loss_msgs_per_s": max(zero_loss) if zero_loss else 0,
            "proc_total_sent": i,
            "proc_total_in_file": sum(1 for s in seqs if s),
            "proc_duplicates": sum(max(0, s - 1) for s in seqs),
            "proc_logger_exit": logger.returncode,
            "proc_logger_dropped": heartbeat.get("dropped"),
            "proc_logger_queue_high_water": heartbeat.get("queue_high_water"),
            "proc_files": [str(f) for f in files],
        }
    finally:
        if bus is not None:
            bus.close()
        for p in (logger, router):
            stop_process(p, 10.0)


def bench_logger(args) -> dict:
    rates = [float("inf") if r.strip() == "max" else float(r) for r in args.rates.split(",") if r.strip()]
    with tempfile.TemporaryDirectory(prefix="grains_bench_logger_") as tmp:
        t0 = time.perf_counter()
        out = bench_core(args.core_messages, Path(tmp))
        out.update(bench_processes(rates, args.step_s, Path(tmp)))
        out.pop("proc_files", None)     # in a deleted temporary folder
        out["bench_wall_s"] = round(time.perf_counter() - t0, 1)
    return out
