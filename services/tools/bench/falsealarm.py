"""`grains bench falsealarm`: false alarms per metre raked, on the live sim graph and in-process, same rakes.

The same object-free rakes twice: on the live sim graph (every process of the sim profile: the sim,
ft_reader, arm_driver, the jamming_detector service; the detector armed with `--calibration`) and
in-process (services.sim.physics.simulate_trace with the same Detector the service builds,
Calibration.detector_config with the rake's scored span, the F/T sensor tared at the rake start, as
services/tools/worlds/sim_world.py does). The rakes: spirals at `--mv` (default the explorer's MV
0.2, CR 2 cm, AV 1 cm, 4 cm deep) of `--length` along the lanes of the object-free sample container
(services/tools/worlds/sim_calibration.py: 6 lanes 7.5 cm apart per fill; the rod pushed down at
each start, as the arm does); every `LANES_PER_FILL`
rakes the container is refilled with the next bed seed, and both sides use the same bed seeds (the
same bed; only the sensor noise stream differs: the live sim keeps one sensor for its lifetime).

Any stop by the detector on an object-free bed is a false alarm. Figures per side: rakes, metres
raked (the advance along the lane, to the stop), metres scored (less the detector's blind stretch),
false alarms, per metre raked and per metre scored with a 95 % exact Poisson CI, the per-rake rate
with a 95 % Clopper-Pearson CI, and where each alarm fired along its rake; then the two sides
compared (the live count given the total, binomial on the metres: a two-sided p-value). Other stops
are counted apart and are not false alarms: the detector's fail-safe stop "detector_behind" (no
prediction covered a sample: a refit that took longer than the horizon, which happens live on a
loaded machine; the arm reports it as stopped_by_detector too, the reason tells them apart),
force_limit, the dead-man, ... The live side also replays its recorded rakes through a synchronous
Detector (`live.synchronous_replay`): on the same traces, how many decisions the service's
asynchronous refit schedule changed.
`--quick` (cmd_bench.QUICK_ARGS): 1 rake of 8 cm per side (CI size; says nothing about the rates).
"""
from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

MV, CR, AV, DEPTH = 0.2, 0.02, 0.01, 0.04
LANES_PER_FILL = 6


def bench_falsealarm_arguments(p) -> None:
    p.add_argument("--rakes", type=int, default=12, help="rakes per side")
    p.add_argument("--length", type=float, default=0.25, help="rake length, m (<= 0.36)")
    p.add_argument("--mv", type=float, default=MV)
    p.add_argument("--material", default="sand")
    p.add_argument("--calibration", default=None, help="calibration file (default deploy/calibration/MATERIAL.json)")
    p.add_argument("--threshold", type=float, default=None,
                   help="replace the file's threshold (both sides); rakes scoring more than its rake span "
                        "(~10 cm at MV 0.2) still get the MV row's length-raised threshold")
    p.add_argument("--seed", type=int, default=0, help="first bed seed")
    p.add_argument("--speed", type=float, default=0.0, help="live sim speed (0: as fast as the graph keeps up)")
    p.add_argument("--sides", default="live,inprocess", help="live, inprocess or both")


def lanes(n: int, length: float, seed: int) -> list[dict]:
    """The rakes: (bed seed, start, goal) along the sample container's lanes, a fresh fill every 6."""
    from services.tools.worlds import sim_calibration as sc

    if not 0.01 <= length <= sc.MAX_LANE_M:
        raise ValueError(f"--length must be in 0.01..{sc.MAX_LANE_M} m")
    out = []
    for k in range(n):
        fill, lane = divmod(k, LANES_PER_FILL)
        y = sc.LANE_Y0_M + lane * sc.LANE_PITCH_M
        out.append({"index": k, "bed_seed": seed + fill, "new_fill": lane == 0,
                    "start": (sc.LANE_X0_M, y), "goal": (round(sc.LANE_X0_M + length, 4), y)})
    return out


def _blind_m(cal, mv: float) -> float:
    from services.explorer.safety import blind_advance_m

    dc = cal.detector_config(CR, AV, mv)
    return blind_advance_m(dc.max_skip + dc.train_window, "spiral", CR, AV, mv, dc.fs)


def advance_m(t_s: float, mv: float) -> float:
    """The spiral's advance after t_s of raking: AV per revolution (shared.trajectory eq. S2 period)."""
    from shared.trajectory import FS_FT_HZ, period_prior_samples

    return AV * t_s / (period_prior_samples(CR, AV, mv, FS_FT_HZ) / FS_FT_HZ)


def _row(rake: dict, outcome: str, raked_s: float, mv: float, blind_m: float, threshold: float | None,
         z=None) -> dict:
    length = rake["goal"][0] - rake["start"][0]
    adv = length if outcome == "reached_goal" else min(length, advance_m(raked_s, mv))
    return {"index": rake["index"], "bed_seed": rake["bed_seed"], "y": rake["start"][1], "outcome": outcome,
            "false_alarm": outcome == "stopped_by_detector", "advance_m": round(adv, 4),
            "scored_m": round(max(0.0, adv - blind_m), 4), "threshold": None if threshold is None else round(threshold, 3),
            "z": None if z is None else round(float(z), 2)}


# --- in-process -----------------------------------------------------------------------------------------
def run_inprocess(cal, rakes: list[dict], mv: float, material: str) -> list[dict]:
    from services.jamming_detector.core import Detector
    from services.sim.ft_model import FTSensorModel
    from services.sim.physics import GranularBed, simulate_trace
    from services.sim.scene import load_scene

    scene = load_scene("sample_container").with_material(material)
    blind = _blind_m(cal, mv)
    rows, bed = [], None
    for r in rakes:
        if r["new_fill"] or bed is None:
            bed = GranularBed(scene, seed=r["bed_seed"])     # as the sim's switch_world builds it
        if not bed.penetrate(*r["start"], DEPTH):          # the arm pushes the rod down at the start
            raise RuntimeError(f"cannot penetrate at {r['start']}")
        cfg = cal.rake_config("spiral", math.dist(r["start"], r["goal"]), CR, AV, mv)
        det = Detector(cfg)
        sensor = FTSensorModel(rate_hz=cfg.fs, seed=r["bed_seed"] * 1000 + r["index"] + 7919)
        tare = sensor.offset.copy()
        zs = []

        def stop_when(_i, t_s, w):
            d = det.update(math.hypot(w[0] - tare[0], w[1] - tare[1]), t_s)
            if d.alarm:
                zs.append(d.z)
            return d.alarm

        t0 = time.perf_counter()
        tr = simulate_trace(scene, "spiral", r["start"], r["goal"], mv, cr=CR, av=AV, depth_m=DEPTH, fs=cfg.fs,
                            bed=bed, sensor=sensor, stop_when=stop_when)
        alarm = tr.stopped_index is not None
        row = _row(r, "stopped_by_detector" if alarm else "reached_goal", float(tr.t_s[-1]), mv, blind,
                   cfg.threshold, zs[0] if zs else None)
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        print(f"[bench falsealarm] in-process rake {r['index']}: {row['outcome']} at {row['advance_m']:.3f} m "
              f"({row['wall_s']} s)", file=sys.stderr, flush=True)
    return rows


# --- live ----------------------------------------------------------------------------------------------
def run_live(cal_path: Path, cal, rakes: list[dict], mv: float, material: str, speed: float) -> tuple[list[dict], dict]:
    import shutil
    import threading

    from services.jamming_detector.service_core import REASON_BEHIND
    from services.supervisor.graph import SupervisedGraph
    from services.tools.harness.harness import GraphSession
    from shared.messages import STOP_REASON_ALARM
    from shared.procs import free_port_block

    blind = _blind_m(cal, mv)
    run_dir = Path(tempfile.mkdtemp(prefix="grains-bench-falsealarm-"))
    cal_dir = run_dir / "calibration"
    cal_dir.mkdir()
    shutil.copyfile(cal_path, cal_dir / f"{material}.json")
    port = free_port_block()
    graph = SupervisedGraph("sim", rover_port=port, ground_port=port + 1, log_dir=str(run_dir),
                            extra_args={"sim": ["--scene", "sample_container", "--material", material,
                                                "--seed", str(rakes[0]["bed_seed"]), "--speed", f"{speed:g}"],
                                        "jamming_detector": ["--material", material, "--calibration-dir", str(cal_dir)],
                                        "explorer": ["--material", material],
                                        "logger": ["--out", str(run_dir / "bag")]})
    stop = threading.Event()
    t0 = time.monotonic()
    graph.start()
    graph.supervise_in_background(stop)
    rows, info = [], {}
    try:
        with GraphSession(connect=graph.sup.endpoint_for("rover"), credentials=graph.credentials_for("rover"),
                          name="bench_falsealarm") as s:
            s.wait_graph_armed(graph)
            info["startup_wall_s"] = round(time.monotonic() - t0, 1)
            sim0, wall0 = s.clock.now_ns(), time.monotonic()
            for r in rakes:
                if r["new_fill"]:
                    s.switch_world("sample_container", material=material, seed=r["bed_seed"])
                w0 = time.monotonic()
                rec = s.rake(start=r["start"], goal=r["goal"], mv=mv, cr=CR, av=AV, depth=DEPTH, purpose="survey")
                res = rec.result
                outcome = res.outcome.value
                if outcome == "stopped_by_detector":
                    if STOP_REASON_ALARM in res.reason:     # the JammingAlarm follows the stop: wait for it
                        s.wait(lambda: rec.alarms, None, f"the alarm of rake {rec.cmd.rake_id}", wall_s=10.0)
                    else:       # the detector's fail-safe (no prediction covered the sample): no alarm
                        outcome = REASON_BEHIND if REASON_BEHIND in res.reason else "detector_stop_other"
                alarm = rec.alarms[0] if rec.alarms else None
                t, _f = rec.trace()
                row = _row(r, outcome, float(t[-1]) if len(t) else 0.0, mv, blind,
                           alarm.threshold if alarm else None, alarm.z_score if alarm else None)
                row["reason"] = res.reason
                row["samples"] = len(rec.samples)
                row["wall_s"] = round(time.monotonic() - w0, 1)
                rows.append(row)
                print(f"[bench falsealarm] live rake {r['index']}: {row['outcome']} at {row['advance_m']:.3f} m "
                      f"({row['wall_s']} s)", file=sys.stderr, flush=True)
            sim_s = (s.clock.now_ns() - sim0) / 1e9
            info["sim_per_wall"] = round(sim_s / max(1e-9, time.monotonic() - wall0), 2)
            hb = s.heartbeats.get("jamming_detector")
            info["detector_counters"] = dict(hb.counters) if hb is not None else {}
    finally:
        stop.set()
        info["shutdown_s"] = round(graph.stop(), 2)
    info["synchronous_replay"] = replay_synchronously(sorted((run_dir / "bag").glob("*.mcap")))
    return rows, info


def replay_synchronously(bags: list[Path]) -> dict:
    """The live recordings through a synchronous Detector (`update`: every refit installed at once, as
    in-process): which decisions the service's asynchronous refit schedule changed on the same traces.
    A recorded trace ends at the live stop, so "live_only" means not alarmed by then."""
    from services.jamming_detector.core import Detector
    from services.jamming_detector.replay import config_from_dict, load_live_rakes

    same = live_only = sync_only = sync_earlier = rakes = 0
    for bag in bags:
        for lr in load_live_rakes(bag):
            if not lr.samples:
                continue
            rakes += 1
            det, t0, sync_i = Detector(config_from_dict(lr.start.config)), lr.samples[0].sample_ns, None
            for i, smp in enumerate(lr.samples):
                if det.update(smp.f_xy, (smp.sample_ns - t0) / 1e9).alarm:
                    sync_i = i
                    break
            live = lr.live_alarm
            live_i = None if live is None else next((i for i, smp in enumerate(lr.samples) if smp.seq == live[0]), None)
            if live_i is not None and sync_i == live_i:
                same += 1
            elif live_i is not None and sync_i is None:
                live_only += 1
            elif sync_i is not None and live_i is None:
                sync_only += 1
            elif sync_i is not None:
                sync_earlier += 1
    return {"rakes": rakes, "same_sample": same, "live_only": live_only, "synchronous_only": sync_only,
            "synchronous_earlier": sync_earlier}


# --- statistics ------------------------------------------------------------------------------------------
def poisson_ci(k: int, exposure: float, level: float = 0.95) -> tuple[float | None, float | None]:
    """Exact (Garwood) CI of a Poisson rate k / exposure."""
    from scipy.stats import chi2

    if exposure <= 0:
        return None, None
    a = 1 - level
    lo = 0.0 if k == 0 else chi2.ppf(a / 2, 2 * k) / 2
    hi = chi2.ppf(1 - a / 2, 2 * k + 2) / 2
    return round(float(lo) / exposure, 4), round(float(hi) / exposure, 4)


def binomial_ci(k: int, n: int, level: float = 0.95) -> tuple[float | None, float | None]:
    """Clopper-Pearson CI of a proportion k / n."""
    from scipy.stats import beta

    if n == 0:
        return None, None
    a = 1 - level
    lo = 0.0 if k == 0 else beta.ppf(a / 2, k, n - k + 1)
    hi = 1.0 if k == n else beta.ppf(1 - a / 2, k + 1, n - k)
    return round(float(lo), 4), round(float(hi), 4)


def side_figures(rows: list[dict]) -> dict:
    k = sum(r["false_alarm"] for r in rows)
    raked = sum(r["advance_m"] for r in rows)
    scored = sum(r["scored_m"] for r in rows)
    n = len(rows)
    return {"rakes": n, "false_alarms": k, "metres_raked": round(raked, 3), "metres_scored": round(scored, 3),
            "per_metre_raked": round(k / raked, 4) if raked else None, "per_metre_raked_ci95": poisson_ci(k, raked),
            "per_metre_scored": round(k / scored, 4) if scored else None, "per_metre_scored_ci95": poisson_ci(k, scored),
            "per_rake": round(k / n, 4) if n else None, "per_rake_ci95": binomial_ci(k, n),
            "other_stops": sorted({r["outcome"] for r in rows} - {"reached_goal", "stopped_by_detector"}),
            "alarm_advance_m": [r["advance_m"] for r in rows if r["false_alarm"]]}


def compare(live: dict, inproc: dict) -> dict:
    """Same rate per metre scored? The live count given the total is binomial with p = its share of metres."""
    from scipy.stats import binomtest

    k1, k2 = live["false_alarms"], inproc["false_alarms"]
    m1, m2 = live["metres_scored"], inproc["metres_scored"]
    if k1 + k2 == 0 or m1 <= 0 or m2 <= 0:
        return {"rate_ratio_live_over_inprocess": None, "p_value_same_rate": 1.0 if k1 + k2 == 0 else None}
    p = binomtest(k1, k1 + k2, m1 / (m1 + m2)).pvalue
    ratio = (k1 / m1) / (k2 / m2) if k2 else None
    return {"rate_ratio_live_over_inprocess": None if ratio is None else round(ratio, 3),
            "p_value_same_rate": round(float(p), 4)}


def bench_falsealarm(args) -> dict:
    from services.jamming_detector.calibration import Calibration
    from shared.process_registry import REPO_ROOT

    cal_path = Path(args.calibration) if args.calibration else Path(REPO_ROOT) / "deploy/calibration" / f"{args.material}.json"
    if args.threshold is not None:     # a copy with another threshold: a high false-alarm rate to compare
        import json

        d = json.loads(cal_path.read_text())
        d["threshold"] = args.threshold
        cal_path = Path(tempfile.mkdtemp(prefix="grains-bench-falsealarm-cal-")) / f"{args.material}.json"
        cal_path.write_text(json.dumps(d))
    cal = Calibration.load(cal_path)
    rakes = lanes(args.rakes, args.length, args.seed)
    sides = {s.strip() for s in args.sides.split(",") if s.strip()}
    span = cal.scored_span("spiral", args.length, CR, AV, args.mv)
    out: dict = {"calibration": str(cal_path), "mv_star": cal.mv_star, "mv": args.mv, "cr": CR, "av": AV,
                 "length_m": args.length, "rakes_per_side": args.rakes,
                 "threshold": round(cal.detector_config(CR, AV, args.mv, scored_span=span).threshold, 3),
                 "scored_span_samples": span, "blind_m": round(_blind_m(cal, args.mv), 4)}
    t0 = time.perf_counter()
    if "inprocess" in sides:
        rows = run_inprocess(cal, rakes, args.mv, args.material)
        out["inprocess"] = {**side_figures(rows), "rows": rows}
    if "live" in sides:
        rows, info = run_live(cal_path, cal, rakes, args.mv, args.material, args.speed)
        out["live"] = {**side_figures(rows), "rows": rows, **info}
    if "live" in out and "inprocess" in out:
        out["comparison"] = compare(out["live"], out["inprocess"])
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out
