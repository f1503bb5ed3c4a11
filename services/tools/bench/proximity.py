"""`grains bench proximity`: paper Fig. 4 in the simulator, closed loop, in-process (no zenoh).

Per material and method: N rakes toward a buried cylinder (2.5 cm dowel, top 5 mm below the
surface, the paper's wooden cylinders) at a random lateral offset (+-1.5 cm from the path's centre
line) and a random distance, and N object-free rakes of the same geometry, fresh seeds (disjoint
from the calibration's). Every rake is `simulate_trace(..., stop_when=method)`: the rod stops at the
sample the method alarms on. Methods:
  grains         calibrated: MV*, T(MV*), threshold (deploy/calibration/<material>.json)
  grains_nonopt  GRAINS at a non-optimal MV: cat litter 0.5 (paper Fig. 4G), the others the MV with
                 the worst calibration RMSE; that MV's threshold under the file's threshold rule
  fixed_15N      a fixed 15 N threshold on |F_xy| (prior art, paper ref. 31), active from the start
  adaptive       short moving mean (ADAPTIVE_SHORT samples) of |F_xy| over the mean of the
                 preceding training window, active when GRAINS is (after start skip + window);
                 its ratio threshold is set on this bench's own object-free rakes so that its false-
                 alarm rate equals GRAINS' (k of N object-free rakes alarm), as the comparison asks
  grains_linear  GRAINS (MV*, calibrated threshold) on a straight rake
Online rakes use CR 0.01 m, AV 0.01 m, 4 cm deep (paper Fig. 4); calibration was at CR 0.02.
Geometry: the detector needs start skip + window samples before it scores (the blind stretch; with
the paper's 2500 samples 11 cm at MV 0.2, 39 cm at MV 0.7 on this CR 1 cm spiral; a period-sized
calibration, docs/blind_stretch.md, ~10-14 cm at any MV; a warm-started one 3 revolutions, 3 cm): the cylinder's
near surface is placed the longest blind stretch (capped skip + first fit) + U(8, 16) cm from the start, the goal 5 cm past its far side, on a bed
long enough to keep >= 12 cm from the walls (the simulator's wedge feels walls as obstacles).
The F/T sensor is tared at the start of each rake, as ft_reader does.
Figures: stop-before-contact rate, collisions (any contact, rod broken), stops with no jamming
precursor at all (the sim's ground-truth wedge load was 0: a false alarm on an object rake, counted
as a stop before contact but not in the range), sensing range (gap from rod surface to cylinder
surface at the stop, over the other stops before contact: median, IQR), false-alarm rate on
object-free rakes, blind stretch (cm of advance before the first scored sample: median, max over the
rakes), detector time per sample and per refit.
`--plots DIR`: one PNG per material of force, prediction band, z and threshold around the stop.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

MATERIALS = ("sand", "cassia_seed", "cat_litter", "soybean")
METHODS = ("grains", "grains_nonopt", "fixed_15N", "adaptive", "grains_linear")
PAPER_NONOPT_MV = {"cat_litter": 0.5}
ONLINE_CR, ONLINE_AV, DEPTH_M = 0.01, 0.01, 0.04
CYL_RADIUS_M, CYL_TOP_M = 0.0125, 0.005
LATERAL_OFFSET_M = 0.015
EXTRA_DISTANCE_M = (0.08, 0.16)
START_X_M, BED_WIDTH_M = 0.12, 0.40
WALL_MARGIN_M = 0.12
FIXED_THRESHOLD_N = 15.0
ADAPTIVE_SHORT = 16
FS = 62.5


def bench_proximity_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=20, help="object rakes and object-free rakes per method")
    parser.add_argument("--materials", nargs="+", default=None, choices=MATERIALS)
    parser.add_argument("--quick", action="store_true",
                        help="CI size: sand only, 3 trials (unless given); the sweep at MV* and the slowest MV")
    parser.add_argument("--dem", default=None, metavar="DIR",
                        help="instead: the detector and the ratio baseline on a DEM validation set "
                             "(tests/fixtures/dem, services/tools/dem)")
    parser.add_argument("--warm-start", action="store_true",
                        help="with --dem: calibrate each DEM group with a warm start (scored after 3 revolutions)")
    parser.add_argument("--dem-groups", nargs="+", default=None, metavar="GROUP",
                        help="with --dem: only these groups of the set's manifest (default: all)")
    parser.add_argument("--plots", default=None, metavar="DIR", help="write one PNG per material here")
    parser.add_argument("--calibration-dir", default="deploy/calibration")
    parser.add_argument("--seed", type=int, default=1000, help="base seed (calibration used 0)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--compare", action="store_true",
                        help="paper Fig. 4 instead: every method (GRAINS, non-optimal MV, 15 N, adaptive ratio, "
                             "linear) at MV*; default: GRAINS at every calibrated MV (services/tools/bench/proximity_sweep.py)")
    parser.add_argument("--mvs", nargs="+", default=None, metavar="MV",
                        help="the calibrated MVs to sweep (default: every MV row of the calibration file; "
                             "`star`: MV* only)")
    parser.add_argument("--cr", type=float, default=ONLINE_CR,
                        help="spiral radius of the rakes, m (default 0.01, paper Fig. 4; the explorer and the demo "
                             "rake at the calibration's 0.02)")
    parser.add_argument("--rows", default=None, metavar="FILE.jsonl",
                        help="append every rake's row here as it completes and skip rakes already in it "
                             "(a long run survives an interruption; the figures come from all rows)")
    parser.add_argument("--report-only", action="store_true",
                        help="with --rows: no new rakes, the figures of the rows already there (up to --trials)")
    parser.add_argument("--row-threshold", action="store_true",
                        help="sweep: every rake at its MV row's threshold for the file's rake_span scored samples "
                             "(before the twenty-third session), instead of the threshold the detector service sets "
                             "for the rake's commanded length")


def _log(msg: str) -> None:
    print(f"[bench proximity] {msg}", file=sys.stderr, flush=True)


# ---- methods (causal: they see one tared |F_xy| sample at a time) ---------------------------------
class GrainsMethod:
    def __init__(self, config, record: bool = False):
        from services.jamming_detector.core import Detector

        self.det = Detector(config)
        self.observe_s = 0.0
        self.n = 0
        self.scored = 0
        self.max_held = -math.inf          # max over the rake of the statistic an alarm needs held
        self._run: list[float] = []
        self._hold = config.min_consecutive
        self.refit_s: list[float] = []
        self.record = record
        self.mu, self.sigma, self.z, self.score = [], [], [], []

    def __call__(self, t: float, f: float) -> bool:
        t0 = time.perf_counter()
        d = self.det.observe(f, t)
        self.observe_s += time.perf_counter() - t0
        self.n += 1
        if d.trained and math.isfinite(d.score):
            self.scored += 1
            self._run = (self._run + [d.score])[-self._hold:]
            if len(self._run) == self._hold:
                self.max_held = max(self.max_held, min(self._run))
        else:
            self._run = []
        if self.record:
            self.mu.append(d.mu)
            self.sigma.append(d.sigma)
            self.z.append(d.z)
            self.score.append(d.score)
        if self.det.needs_refit():
            t1 = time.perf_counter()
            self.det.install(self.det.refit(self.det.take_window()))
            self.refit_s.append(time.perf_counter() - t1)
        return d.alarm


class FixedMethod:
    def __init__(self, threshold_n: float):
        self.threshold = threshold_n

    def __call__(self, t: float, f: float) -> bool:
        return f > self.threshold


class AdaptiveMethod:
    """mean(last `short`) / mean(the `window` samples before them) > ratio, after `skip` samples."""

    def __init__(self, window: int, skip: int, ratio: float, short: int = ADAPTIVE_SHORT):
        self.window, self.skip, self.short, self.ratio = window, skip, short, ratio
        self.cum = [0.0]
        self.max_ratio = -math.inf

    def __call__(self, t: float, f: float) -> bool:
        self.cum.append(self.cum[-1] + (f if math.isfinite(f) else 0.0))
        n = len(self.cum) - 1
        if n < self.skip + self.window + self.short:
            return False
        c = self.cum
        short_mean = (c[n] - c[n - self.short]) / self.short
        base = (c[n - self.short] - c[n - self.short - self.window]) / self.window
        r = short_mean / base if base > 0 else math.inf
        self.max_ratio = max(self.max_ratio, r)
        return r > self.ratio


# ---- one rake ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    material: str
    method: str
    trial: int
    with_object: bool
    seed: int
    mv: float
    kind: str
    threshold: float
    cal_path: str
    adaptive_ratio: float = math.inf
    record: bool = False
    cr: float = ONLINE_CR               # the spiral's radius (the product rakes at the calibration's, 2 cm)


def _train_advance_m(kind: str, mv: float, samples: int, cr: float = ONLINE_CR) -> float:
    from shared.trajectory import revolution_length_m, speed_m_s

    travelled = samples / FS * speed_m_s(mv)
    return travelled if kind == "linear" else travelled / revolution_length_m(cr, ONLINE_AV) * ONLINE_AV


def _scene(task: Task, overhead: int, rng):
    from services.sim.materials import get_material
    from services.sim.scene import Bed, Cylinder, Scene

    y_axis = BED_WIDTH_M / 2
    surface_x = START_X_M + _train_advance_m(task.kind, task.mv, overhead, task.cr) + rng.uniform(*EXTRA_DISTANCE_M)
    cyl = Cylinder("cylinder", surface_x + CYL_RADIUS_M, y_axis + rng.uniform(-LATERAL_OFFSET_M, LATERAL_OFFSET_M),
                   CYL_RADIUS_M, CYL_TOP_M)
    goal_x = cyl.x + CYL_RADIUS_M + 0.05
    bed = Bed(0.0, goal_x + task.cr + WALL_MARGIN_M, 0.0, BED_WIDTH_M, 0.15)
    scene = Scene(name=f"proximity[{task.material}]", material=get_material(task.material), bed=bed,
                  objects=[cyl] if task.with_object else [])
    if not task.with_object:
        # An object rake is scored until its contact at the latest, which comes before its axis reaches
        # the cylinder's near surface (the CR circle, >= 1 cm, touches it >= 1 cm earlier at any offset
        # within +-1.5 cm): ending the object-free rake there scores it at least as long.
        goal_x = surface_x
    # the spiral sweeps [start_y, start_y + 2 CR]: centre it on the axis
    start_y = y_axis - (task.cr if task.kind == "spiral" else 0.0)
    return scene, (START_X_M, start_y), (goal_x, start_y), cyl


def service_threshold(cal, task: Task) -> float:
    """The threshold the detector service sets for this rake's command (`Calibration.rake_config`). The
    geometry is run_task's own: the same seed, the same first draws."""
    config = cal.detector_config(task.cr, ONLINE_AV, task.mv)
    _scene_, start, goal, _cyl = _scene(task, config.blind_samples, np.random.default_rng(task.seed))
    return cal.rake_config(task.kind, math.dist(start, goal), task.cr, ONLINE_AV, task.mv).threshold


def run_task(task: Task) -> dict:
    from services.jamming_detector.calibration import Calibration
    from services.sim.ft_model import FTSensorModel
    from services.sim.physics import simulate_trace

    cal = Calibration.load(task.cal_path)
    config = cal.detector_config(task.cr, ONLINE_AV, task.mv)
    from dataclasses import replace

    config = replace(config, threshold=task.threshold)
    overhead = config.blind_samples      # the longest the detector can be blind
    rng = np.random.default_rng(task.seed)
    scene, start, goal, cyl = _scene(task, overhead, rng)
    if task.method.startswith("grains"):
        method = GrainsMethod(config, record=task.record)
    elif task.method == "fixed_15N":
        method = FixedMethod(FIXED_THRESHOLD_N)
    else:
        method = AdaptiveMethod(config.train_window, config.skip, task.adaptive_ratio)
    sensor = FTSensorModel(rate_hz=FS, seed=task.seed + 7919)
    tare = sensor.offset.copy()
    forces: list[float] = []

    def stop_when(_i, t_s, w) -> bool:
        f = math.hypot(w[0] - tare[0], w[1] - tare[1])
        forces.append(f)
        return bool(method(t_s, f))

    t0 = time.perf_counter()
    c0 = time.process_time()
    tr = simulate_trace(scene, task.kind, start, goal, task.mv, cr=task.cr, av=ONLINE_AV, depth_m=DEPTH_M,
                        seed=task.seed, fs=FS, stop_when=stop_when, sensor=sensor)
    wall_s = time.perf_counter() - t0
    cpu_s = time.process_time() - c0
    stopped = tr.stopped_index is not None
    contact = bool(tr.contact.any())
    k = len(tr) - 1
    out = {"material": task.material, "method": task.method, "trial": task.trial, "with_object": task.with_object,
           "mv": task.mv, "cr": task.cr, "threshold": task.threshold, "samples": len(tr), "stopped": stopped, "contact": contact,
           "broken": tr.broken_index is not None, "gap_at_end_m": float(tr.gap_m[k]) if task.with_object else None,
           "jam_at_end": float(tr.jam_intensity[k]), "wall_s": wall_s, "cpu_s": cpu_s, "object_distance_m": cyl.x - CYL_RADIUS_M - start[0],
           "first_scored": overhead, "score_window": config.score_window}
    if isinstance(method, GrainsMethod):
        skipped = method.det.skipped
        if skipped is not None:          # the blind stretch this rake had: skip + first window
            out["blind_samples"] = skipped + config.first_fit
            out["blind_cm"] = 100 * _train_advance_m(task.kind, task.mv, out["blind_samples"], task.cr)
        out["scored_samples"] = method.scored
        out["max_held_score"] = method.max_held if math.isfinite(method.max_held) else None
        out["observe_us"] = method.observe_s / max(method.n, 1) * 1e6
        out["refit_ms"] = [s * 1e3 for s in method.refit_s]
        if task.record:
            out["record"] = {"t": tr.t_s.tolist(), "f": forces, "mu": method.mu, "sigma": method.sigma,
                             "z": method.z, "score": method.score, "gap": tr.gap_m.tolist(),
                             "threshold": task.threshold, "score_window": config.score_window}
    if isinstance(method, AdaptiveMethod):
        out["max_ratio"] = method.max_ratio
    return out


# ---- the bench -------------------------------------------------------------------------------------------------
def _nonopt_mv(material: str, cal) -> float:
    mv = PAPER_NONOPT_MV.get(material)
    if mv is not None and abs(mv - cal.mv_star) > 1e-9:
        return mv
    others = [r for r in cal.rows if abs(r.mv - cal.mv_star) > 1e-9]
    return max(others, key=lambda r: r.rmse).mv


def _row_threshold(cal, mv: float) -> float:
    """That MV's threshold under the calibration's own rule (EVT quantile or the paper's max z)."""
    return cal.threshold_for(mv)


def _seed(base: int, material: str, trial: int, with_object: bool) -> int:
    ss = np.random.SeedSequence([base, MATERIALS.index(material), trial, int(with_object)])
    return int(ss.generate_state(1)[0] % (2 ** 31))


def _summary(rows: list[dict]) -> dict:
    obj = [r for r in rows if r["with_object"]]
    free = [r for r in rows if not r["with_object"]]
    before = [r for r in obj if r["stopped"] and not r["contact"]]
    # sensing range: stops the object caused (its wedge load was > 0), not early false alarms
    ranges = np.array([r["gap_at_end_m"] for r in before if r["jam_at_end"] > 0.0]) * 100
    refits = [ms for r in rows for ms in r.get("refit_ms", [])]
    obs = [r["observe_us"] for r in rows if "observe_us" in r]
    out = {
        "mv": obj[0]["mv"] if obj else None, "threshold": obj[0]["threshold"] if obj else None,
        "object_rakes": len(obj), "stop_before_contact": len(before) / len(obj) if obj else None,
        "collisions": sum(r["contact"] for r in obj), "rod_broken": sum(r["broken"] for r in obj),
        "stops_without_precursor": sum(1 for r in before if r["jam_at_end"] <= 0.0),
        "range_cm_median": float(np.median(ranges)) if len(ranges) else None,
        "range_cm_iqr": [float(np.percentile(ranges, 25)), float(np.percentile(ranges, 75))] if len(ranges) else None,
        "object_free_rakes": len(free),
        "false_alarm_rate": sum(r["stopped"] for r in free) / len(free) if free else None,
        "free_rake_collisions": sum(r["contact"] for r in free),
    }
    blind = [r["blind_cm"] for r in rows if "blind_cm" in r]
    if blind:
        out["blind_cm_median"] = float(np.median(blind))
        out["blind_cm_max"] = float(np.max(blind))
    if obs:
        out["observe_us_per_sample"] = float(np.mean(obs))
    if refits:
        out["refit_ms_median"] = float(np.median(refits))
        out["refit_ms_p95"] = float(np.percentile(refits, 95))
    return out


def _adaptive_ratio(max_ratios: list[float], false_alarms: int) -> float:
    """A ratio threshold exceeded by exactly `false_alarms` of these object-free maxima."""
    m = sorted(max_ratios, reverse=True)
    if false_alarms <= 0:
        return m[0] * (1 + 1e-9)
    if false_alarms >= len(m):
        return m[-1] * (1 - 1e-9)
    return 0.5 * (m[false_alarms - 1] + m[false_alarms])


def _run_all(tasks: list[Task], workers: int) -> list[dict]:
    if workers <= 1 or len(tasks) <= 1:
        return [run_task(t) for t in tasks]
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        return pool.map(run_task, tasks, chunksize=1)


def _cr(args) -> float:
    return getattr(args, "cr", None) or ONLINE_CR       # a Namespace built by hand (tests) may not have it


def bench_proximity(args) -> dict:
    if getattr(args, "dem", None):      # a Namespace built by hand (tests) may not have it
        from services.tools.dem.judge import bench_dem
        return bench_dem(args.dem, progress=_log, warm_start=getattr(args, "warm_start", False),
                         groups=getattr(args, "dem_groups", None))
    if getattr(args, "compare", True):
        return bench_methods(args)
    from services.tools.bench.proximity_sweep import bench_sweep
    return bench_sweep(args)


def bench_methods(args) -> dict:
    """Paper Fig. 4: every method at MV* (`--compare`)."""
    from pathlib import Path

    from services.jamming_detector.calibration import Calibration

    materials = list(args.materials or (["sand"] if args.quick else MATERIALS))
    trials = args.trials if not args.quick or args.trials != 20 else 3
    t_start = time.perf_counter()
    cals, plans = {}, {}
    for m in materials:
        path = Path(args.calibration_dir) / f"{m}.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no calibration (run `grains calibrate --material {m}`)")
        cal = Calibration.load(path)
        cals[m] = (cal, str(path))
        nonopt = _nonopt_mv(m, cal)
        plans[m] = {"grains": (cal.mv_star, "spiral", cal.threshold),
                    "grains_nonopt": (nonopt, "spiral", _row_threshold(cal, nonopt)),
                    "fixed_15N": (cal.mv_star, "spiral", FIXED_THRESHOLD_N),
                    "adaptive": (cal.mv_star, "spiral", math.nan),
                    "grains_linear": (cal.mv_star, "linear", cal.threshold)}

    def task(m, method, trial, with_object, **kw):
        mv, kind, thr = plans[m][method]
        return Task(m, method, trial, with_object, _seed(args.seed, m, trial, with_object), mv, kind, thr,
                    cals[m][1], cr=_cr(args), **kw)

    # Phase 1: everything but the adaptive method's object rakes (its ratio comes from phase 1).
    phase1 = []
    for m in materials:
        for method in METHODS:
            for trial in range(trials):
                phase1.append(task(m, method, trial, False))
                if method != "adaptive":
                    phase1.append(task(m, method, trial, True, record=(method == "grains" and trial == 0)))
    _log(f"{len(phase1)} rakes ({', '.join(materials)}; {trials} trials) on {args.workers} worker(s)")
    rows = _run_all(phase1, args.workers)
    ratios = {}
    phase2 = []
    for m in materials:
        grains_fa = sum(r["stopped"] for r in rows
                        if r["material"] == m and r["method"] == "grains" and not r["with_object"])
        free = [r for r in rows if r["material"] == m and r["method"] == "adaptive" and not r["with_object"]]
        ratios[m] = _adaptive_ratio([r["max_ratio"] for r in free], grains_fa)
        for r in free:
            r["stopped"] = r["max_ratio"] > ratios[m]     # open-loop run: alarm iff its maximum exceeds the ratio
        phase2 += [task(m, "adaptive", trial, True, adaptive_ratio=ratios[m]) for trial in range(trials)]
    _log(f"adaptive ratios {ratios}; {len(phase2)} more rakes")
    rows += _run_all(phase2, args.workers)

    result = {"trials": trials, "materials": materials, "cr": _cr(args), "av": ONLINE_AV, "depth_m": DEPTH_M,
              "per_material": {}}
    for m in materials:
        cal = cals[m][0]
        online = cal.detector_config(_cr(args), ONLINE_AV, cal.mv_star)
        per = {"calibration": {"mv_star": cal.mv_star, "threshold": cal.threshold,
                               "train_window": cal.train_window, "horizon": cal.horizon, "sizing": cal.sizing,
                               "online": {"period_samples": online.period_prior_s * online.fs,
                                          "train_window": online.train_window, "horizon": online.horizon,
                                          "refit_every": online.refit_every, "start_skip": online.skip,
                                          "max_skip": online.max_skip}},
               "adaptive_ratio": ratios[m]}
        for method in METHODS:
            per[method] = _summary([r for r in rows if r["material"] == m and r["method"] == method])
        result["per_material"][m] = per
        rec = next((r["record"] for r in rows if r["material"] == m and "record" in r), None)
        if args.plots and rec is not None:
            path = _plot(m, rec, per["grains"], Path(args.plots))
            per["plot"] = str(path)
    result["targets"] = _targets(result["per_material"])
    result["wall_s"] = time.perf_counter() - t_start
    return result


def _targets(per_material: dict) -> dict:
    out = {}
    for m, per in per_material.items():
        g, f, a = per["grains"], per["fixed_15N"], per["adaptive"]
        earlier = None
        if g["range_cm_median"] is not None and a["range_cm_median"] is not None:
            earlier = g["range_cm_median"] > a["range_cm_median"]
        out[m] = {"grains_stop_before_contact_ge_95pct": (g["stop_before_contact"] or 0) >= 0.95,
                  "grains_false_alarms_le_5pct": (g["false_alarm_rate"] or 0) <= 0.05,
                  "fixed_collides_where_grains_does_not": f["collisions"] > g["collisions"],
                  "grains_warns_earlier_than_adaptive": earlier}
    return out


def _plot(material: str, rec: dict, summary: dict, folder):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    t = np.asarray(rec["t"])
    f = np.asarray(rec["f"])
    mu, sigma, z = (np.asarray(rec[k], dtype=float) for k in ("mu", "sigma", "z"))
    gap = np.asarray(rec["gap"]) * 100
    thr = rec["threshold"]
    end = len(t) - 1
    lo = max(0, end - 900)
    sl = slice(lo, end + 1)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    ax1.plot(t[sl], f[sl], color="tab:red", lw=0.8, label="|F_xy| measured")
    ax1.plot(t[sl], mu[sl], "--", color="tab:blue", lw=1.0, label="GP mean")
    ax1.fill_between(t[sl], (mu - 2.576 * sigma)[sl], (mu + 2.576 * sigma)[sl], color="tab:blue", alpha=0.25,
                     label="CI 99 %")
    ax1.plot(t[sl], (mu + thr * sigma)[sl], ":", color="k", lw=0.8, label=f"mu + {thr:.2f} sigma")
    ax1.set_ylabel("force (N)")
    ax1.legend(loc="upper left", fontsize=8)
    axg = ax1.twinx()
    axg.plot(t[sl], np.where(np.isfinite(gap[sl]), gap[sl], np.nan), color="tab:green", lw=0.8)
    axg.set_ylabel("gap to cylinder (cm)", color="tab:green")
    ax2.plot(t[sl], z[sl], color="tab:purple", lw=0.6, alpha=0.6, label="z")
    if rec.get("score_window", 1) > 1:
        score = np.asarray(rec["score"], dtype=float)
        ax2.plot(t[sl], score[sl], color="k", lw=0.9, label=f"score (median of {rec['score_window']} z)")
    ax2.axhline(thr, color="k", ls="--", lw=0.8, label=f"threshold {thr:.2f}")
    ax2.axvline(t[end], color="tab:red", lw=0.8, label="stop")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("z-score")
    ax2.legend(loc="upper left", fontsize=8)
    stop_gap = gap[end]
    title = (f"{material}: GRAINS MV {summary['mv']:g}, trial 0 - "
             + (f"stopped {stop_gap:.1f} cm before the cylinder" if np.isfinite(stop_gap) and stop_gap > 0
                else "reached the cylinder"))
    ax1.set_title(title)
    fig.tight_layout()
    path = folder / f"proximity_{material}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
