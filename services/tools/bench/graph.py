"""`grains bench graph`: what the assembled sim graph costs, idle and raking, and how fast it can go.

For each `--speeds` value the sim profile is started (every process of deploy/processes.toml, each
its own OS process), left idle for `--idle-s` of sim time, then given one long object-free rake
(the sample container, detector armed with the deployed calibration) measured over `--rake-s` of
sim time. CPU is read from /proc (utime + stime of every supervised process, routers included)
and reported per service per sim second, in units of one core. At `--speed 0` the sim runs as fast
as its flow-controlled consumers keep up: the sim/wall ratio while raking is the highest
sustainable speed with zero lost samples, and the loss counters the services keep say whether
anything was lost. Each window also counts the messages per key per sim second on the rover router,
and each run reports the load average at its start and end (CPU seconds and the max speed move
with the load of a shared machine), and the wall and CPU seconds the graph took to arm (start-up).
`rake_per_startup_cpu_*` divides the raking figure by that start-up CPU, the same work in every run:
a figure to compare runs by when the machine's speed moves between them.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")
RAKE_START, RAKE_GOAL = (0.12, 0.32), (0.48, 0.32)     # an object-free lane of the sample container
QUICK_RAKE_GOAL = (0.26, 0.32)     # --quick: 14 cm, enough for 5 s of raking (the rake runs to its end)
# counters the services keep that say a sample was lost on the way (ft_reader, logger, sim)
LOSS_COUNTERS = {"ft_reader": ("lost", "gaps", "incomplete", "out_of_order"), "logger": ("dropped",),
                 "sim": ("can_errors",), "jamming_detector": ("behind_stops",)}


def bench_graph_arguments(p) -> None:
    p.add_argument("--idle-s", type=float, default=60.0, help="sim seconds measured idle")
    p.add_argument("--rake-s", type=float, default=60.0, help="sim seconds measured while raking")
    p.add_argument("--speeds", default="1,0", help="sim --speed of each graph run (0 = as fast as it keeps up)")
    p.add_argument("--quick", action="store_true", help="CI: one graph at --speed 0, 5 s idle, 5 s raking")


def _cpu_s(pid: int | None) -> float:
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK      # utime, stime


def _snapshot(graph) -> dict[str, float]:
    return {row["name"]: _cpu_s(row["pid"]) for row in graph.sup.table()}


def _measure(graph, session, sim_s: float, wall_limit_s: float, still=lambda: True) -> dict:
    """CPU per service per sim second over `sim_s` of sim time (or until `still()` is False), and the
    messages per key per sim second on the rover router (what the CPU is mostly spent on)."""
    from collections import Counter
    counts: Counter = Counter()
    sub = session.bus.subscribe_raw("**", lambda key, _payload: counts.update((key,)))
    c0, t0, w0 = _snapshot(graph), session.clock.now_ns(), time.monotonic()
    session.wait(lambda: session.clock.now_ns() - t0 >= sim_s * 1e9 or not still(), None,
                 f"{sim_s:g} s of sim time", wall_s=wall_limit_s)
    c1, t1, w1 = _snapshot(graph), session.clock.now_ns(), time.monotonic()
    sub.undeclare()
    sim = max(1e-9, (t1 - t0) / 1e9)
    per = {k: round((c1.get(k, 0.0) - c0.get(k, 0.0)) / sim, 4) for k in c1}
    return {"sim_s": round(sim, 2), "wall_s": round(w1 - w0, 2), "sim_per_wall": round(sim / max(1e-9, w1 - w0), 2),
            "messages_per_sim_s": {k: round(v / sim, 1) for k, v in counts.most_common()},
            "cpu_cores_per_sim_s": dict(sorted(per.items(), key=lambda kv: -kv[1])),
            "cpu_total_cores": round(sum(per.values()), 4),
            "cpu_total_cores_per_wall_s": round(sum(c1.get(k, 0.0) - c0.get(k, 0.0) for k in c1) / max(1e-9, w1 - w0), 4)}


def _losses(session) -> dict[str, float]:
    out = {}
    for service, names in LOSS_COUNTERS.items():
        hb = session.heartbeats.get(service)
        for n in names:
            if hb is not None and n in hb.counters:
                out[f"{service}.{n}"] = hb.counters[n]
    return out


def _run_graph(speed: float, idle_s: float, rake_s: float, goal=RAKE_GOAL) -> dict:
    from services.jamming_detector.calibration import Calibration
    from services.tools.harness.harness import GraphSession
    from services.supervisor.graph import SupervisedGraph
    from shared.messages import RakeCommand, RakeState
    from shared.procs import free_port_block
    import tempfile
    import threading

    from shared.process_registry import REPO_ROOT
    cal = Calibration.load(REPO_ROOT / "deploy/calibration/sand.json")
    port = free_port_block()
    run_dir = tempfile.mkdtemp(prefix="grains-bench-graph-")
    graph = SupervisedGraph("sim", rover_port=port, ground_port=port + 1, log_dir=run_dir,
                            extra_args={"sim": ["--scene", "sample_container", "--speed", f"{speed:g}"],
                                        "logger": ["--out", str(Path(run_dir) / "bag")]})
    t_start = time.monotonic()
    graph.start()
    stop = threading.Event()
    graph.supervise_in_background(stop)
    out: dict = {"speed": speed, "load_avg_1m_at_start": round(os.getloadavg()[0], 2)}   # a shared machine
    try:
        with GraphSession(connect=graph.sup.endpoint_for("rover"), credentials=graph.credentials_for("rover"),
                          name="bench_graph") as s:
            s.wait_graph_armed(graph)
            out["startup_wall_s"] = round(time.monotonic() - t_start, 1)
            # what each process spent getting there (imports, sessions, the detector's calibration)
            spent = _snapshot(graph)
            out["startup_cpu_s"] = {k: round(v, 2) for k, v in sorted(spent.items(), key=lambda kv: -kv[1])}
            out["startup_cpu_total_s"] = round(sum(spent.values()), 2)
            out["idle"] = _measure(graph, s, idle_s, wall_limit_s=idle_s * 3 + 30)
            before = _losses(s)
            s._rake_seq += 1
            cmd = RakeCommand(rake_id=s._rake_seq, start=RAKE_START, goal=goal, kind="spiral", cr=cal.cr,
                              av=cal.av, mv=cal.mv_star, depth=0.04, purpose="survey", requester=s.bus.source)
            from services.tools.harness.harness import RakeRecord
            rec = RakeRecord(cmd)
            s.rakes[cmd.rake_id] = rec
            s._current = rec
            s.pub_rake.put(cmd)
            s.wait(lambda: rec.raking_since_ns not in (None,) or rec.done.is_set(), 60.0, "the rake to start",
                   wall_s=120.0)
            raking = lambda: not rec.done.is_set() and s.last_probe is not None \
                and s.last_probe.state == RakeState.RAKING
            out["rake"] = _measure(graph, s, rake_s, wall_limit_s=rake_s * 3 + 60, still=raking)
            out["rake"]["mv"] = cal.mv_star
            out["rake"]["samples_while_measured"] = len(rec.samples)
            s.wait(rec.done.is_set, 600.0, "the rake's result", wall_s=600.0)
            out["rake"]["outcome"] = rec.result.outcome.value if rec.result else None
            s.wait(lambda: all(s.heartbeats.get(n) and s.heartbeats[n].header.stamp_ns > rec.result.header.stamp_ns
                               for n in (*LOSS_COUNTERS, "arm_driver")), 10.0, "fresh counters", wall_s=30.0)
            after = _losses(s)
            driver = s.heartbeats.get("arm_driver")
            # how far the detector trailed the force stream at the driver's dead-man checks (its limit: 94)
            out["rake"]["driver_detector_lag_max"] = driver.counters.get("detector_lag_max") if driver else None
            out["lost_during_rake"] = {k: after[k] - before.get(k, 0) for k in after}
            out["lost_total"] = after
    finally:
        stop.set()
        out["shutdown_s"] = round(graph.stop(), 2)
        out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    return out


def bench_graph(args) -> dict:
    goal = RAKE_GOAL
    if args.quick:
        args.idle_s, args.rake_s, args.speeds, goal = 5.0, 5.0, "0", QUICK_RAKE_GOAL
    runs = [_run_graph(float(v), args.idle_s, args.rake_s, goal) for v in args.speeds.split(",") if v.strip()]
    res: dict = {"runs": runs}
    for r in runs:
        tag = "max" if r["speed"] == 0 else f"{r['speed']:g}x"
        res[f"idle_cores_{tag}"] = r["idle"]["cpu_total_cores"]
        res[f"rake_cores_per_sim_s_{tag}"] = r["rake"]["cpu_total_cores"]
        res[f"rake_sim_per_wall_{tag}"] = r["rake"]["sim_per_wall"]
        res[f"load_avg_1m_{tag}"] = [r["load_avg_1m_at_start"], r.get("load_avg_1m_at_end")]
        res[f"lost_during_rake_{tag}"] = sum(r["lost_during_rake"].values())
        res[f"startup_wall_s_{tag}"] = r["startup_wall_s"]
        res[f"startup_cpu_total_s_{tag}"] = r["startup_cpu_total_s"]
        # The start-up is the same work every run, so this ratio moves far less with the machine's state
        # than the raw figure (docs/graph.md, "The 1x figure follows the machine's speed").
        startup = r["startup_cpu_total_s"]
        res[f"rake_per_startup_cpu_{tag}"] = round(r["rake"]["cpu_total_cores"] / startup, 4) if startup else None
    return res
