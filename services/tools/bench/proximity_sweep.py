"""`grains bench proximity` (default mode): GRAINS at every calibrated MV of every material, closed loop.

Per material and per MV row of its calibration file (deploy/calibration/<material>.json), each rake at
the threshold the detector service sets for its command (`proximity.service_threshold`: that row's
threshold under the file's rule, raised for a commanded length that scores more than the file's
rake_span, so the per-rake false-alarm rate stays the file's alpha; `--row-threshold`: the row's
threshold for every rake, as before the twenty-third session) and that MV's period prior: N object
rakes and N object-free rakes of the proximity bench's geometry (services/tools/bench/proximity.py:
CR 1 cm, AV 1 cm, 4 cm deep, a 2.5 cm cylinder +-1.5 cm off the centre line, 8-16 cm of scored
approach), fresh seeds per cell. An object-free rake ends where its axis reaches the (absent)
cylinder's near surface, so it is scored at least as long as any object rake of the same draw
(which is scored until its contact at the latest). Object-free rakes run open
loop (threshold infinite) and record the largest statistic an alarm needs held (min of
`min_consecutive` scores in a row): the closed-loop rake alarms iff that exceeds the threshold
(everything up to the first alarm is the same), so one set of object-free rakes serves every
threshold, and a recalibrated file reruns only its object rakes.

Figures per cell: stop before contact (k of N, rate, 95 % Wilson interval), collisions, false alarms on
the object-free rakes (k of N, rate, Wilson interval), early stops without any precursor (an object
rake stopped where the object did not load the wedge: a false alarm, counted as stopped before contact
but not in the gap), the warning gap (rod surface to cylinder at the stop: median and IQR over the other
stops before contact) next to the paper's median sensing range for the material (Fig. 4G), the scored
samples of the object-free rakes, quantiles of their largest held statistic (the threshold a 5 %
rate would have needed), the false-alarm rate the calibration's EVT tail model predicts for the same
rakes (each at its own scored length), the targets (stop >= 97 %, false alarms <= 5 %, median gap >=
the paper's).

Rakes run in a spawn pool; tasks are ordered trial by trial over all cells, so an interrupted run has
about as many rakes in every cell. `--rows FILE.jsonl` keeps every finished rake and a rerun skips them.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.jamming_detector.calibration import rake_alarm_probability
from services.tools.bench.proximity import (DEPTH_M, MATERIALS, ONLINE_AV, ONLINE_CR, Task, _cr, _log, run_task,
                                            service_threshold)

PAPER_RANGE_CM = {"sand": 4.2, "cat_litter": 4.5, "cassia_seed": 2.7, "soybean": 1.3}   # Fig. 4G medians
TARGET_STOP = 0.97
TARGET_FALSE_ALARMS = 0.05
WILSON_Z = 1.959964


def wilson(k: int, n: int, z: float = WILSON_Z) -> list[float] | None:
    """95 % Wilson score interval of a binomial proportion k / n."""
    if n <= 0:
        return None
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, centre - half), min(1.0, centre + half)]


def cell_seed(base: int, material: str, mv: float, trial: int, with_object: bool) -> int:
    ss = np.random.SeedSequence([base, MATERIALS.index(material), int(round(mv * 1000)), trial, int(with_object)])
    return int(ss.generate_state(1)[0] % (2 ** 31))


def _mvs_of(cal, wanted) -> list[float]:
    rows = [r.mv for r in cal.rows]
    if not wanted:
        return rows
    if wanted == ["star"]:
        return [cal.mv_star]
    out = []
    for w in wanted:
        v = cal.mv_star if w == "star" else float(w)
        match = [m for m in rows if abs(m - v) < 1e-9]
        if not match:
            raise ValueError(f"MV {w} is not a calibrated MV of {cal.material} ({', '.join(f'{m:g}' for m in rows)})")
        out.append(match[0])
    return sorted(set(out))


# Rows written before rows recorded their score window all scored a median of 5 (every calibration
# row did until the heavy-tail path rule).
LEGACY_SCORE_WINDOW = 5


def _key(row: dict) -> tuple:
    """A rake is the same rake only at the same threshold (a recalibrated file reruns its rakes),
    spiral radius (rows written before the radius was a choice are CR 1 cm), score window and blind
    stretch: an object-free rake runs open loop (threshold inf), so without the last two a
    recalibrated row with a wider median or a warm start would reuse the old rows' scores."""
    return _rake_key(row["material"], row["mv"], row["trial"], row["with_object"], row["threshold"],
                     row.get("cr", ONLINE_CR), row.get("score_window", LEGACY_SCORE_WINDOW), row["first_scored"])


def _rake_key(material: str, mv: float, trial: int, with_object: bool, threshold: float, cr: float,
              score_window: int, first_scored: int) -> tuple:
    return (material, round(mv, 6), trial, with_object, round(threshold, 9), round(cr, 6), int(score_window),
            int(first_scored))


def _thr_key(material: str, mv: float, trial: int, with_object: bool) -> tuple:
    return material, round(mv, 6), trial, with_object


def _read_rows(path: Path | None) -> dict[tuple, dict]:
    if path is None or not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            out[_key(r)] = r
    return out


def _run(tasks: list[Task], workers: int, sink) -> None:
    if workers <= 1 or len(tasks) <= 1:
        for t in tasks:
            sink(run_task(t))
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        for row in pool.imap_unordered(run_task, tasks, chunksize=1):
            sink(row)


def free_alarmed(row: dict, threshold: float) -> bool:
    """Would this object-free rake have alarmed at `threshold`? (open loop: its held maximum exceeds it)"""
    if math.isfinite(row["threshold"]):          # a closed-loop row at this very threshold
        return bool(row["stopped"])
    return row["max_held_score"] is not None and row["max_held_score"] > threshold


def summarise_cell(rows: list[dict], material: str, threshold: float | None = None, tail: dict | None = None,
                   free_thresholds: dict[int, float] | None = None) -> dict:
    """`threshold`: the MV row's (reported); `free_thresholds`: trial -> the threshold each object-free
    rake is judged at (its own command's), `threshold` for a trial not in it."""
    obj = [r for r in rows if r["with_object"]]
    free = [r for r in rows if not r["with_object"]]
    if threshold is None:
        threshold = obj[0]["threshold"] if obj else free[0]["threshold"]
    free_thr = [(free_thresholds or {}).get(r["trial"], threshold) for r in free]
    before = [r for r in obj if r["stopped"] and not r["contact"]]
    gaps = np.array([r["gap_at_end_m"] for r in before if r["jam_at_end"] > 0.0]) * 100
    fa = sum(free_alarmed(r, t) for r, t in zip(free, free_thr))
    rake_thr = [r["threshold"] for r in obj] + free_thr
    paper = PAPER_RANGE_CM.get(material)
    med = float(np.median(gaps)) if len(gaps) else None
    held = [r["max_held_score"] for r in free if r.get("max_held_score") is not None]
    out = {
        "mv": obj[0]["mv"] if obj else (free[0]["mv"] if free else None),
        "threshold": threshold,
        "rake_threshold_range": [float(min(rake_thr)), float(max(rake_thr))] if rake_thr else None,
        "object_rakes": len(obj), "stopped_before_contact": len(before),
        "stop_before_contact": len(before) / len(obj) if obj else None,
        "stop_before_contact_ci95": wilson(len(before), len(obj)),
        "collisions": sum(r["contact"] for r in obj), "rod_broken": sum(r["broken"] for r in obj),
        "stops_without_precursor": sum(1 for r in before if r["jam_at_end"] <= 0.0),
        "gap_cm_median": med,
        "gap_cm_iqr": [float(np.percentile(gaps, 25)), float(np.percentile(gaps, 75))] if len(gaps) else None,
        "paper_gap_cm_median": paper,
        "object_free_rakes": len(free), "false_alarms": fa,
        "false_alarm_rate": fa / len(free) if free else None,
        "false_alarm_ci95": wilson(fa, len(free)),
        "free_scored_samples_median": float(np.median([r["scored_samples"] for r in free])) if free else None,
        "free_max_score_quantiles": ([float(np.percentile(held, q)) for q in (50, 90, 95)] if held else None),
        "false_alarm_rate_evt": (float(np.mean([rake_alarm_probability(tail, t, r["scored_samples"])
                                                for r, t in zip(free, free_thr)])) if tail and free else None),
        "blind_cm_median": float(np.median([r["blind_cm"] for r in rows if "blind_cm" in r]))
        if any("blind_cm" in r for r in rows) else None,
        "cpu_s_per_rake": float(np.mean([r["cpu_s"] for r in rows])) if rows and "cpu_s" in rows[0] else None,
    }
    out["targets"] = {
        "stop_before_contact_ge_97pct": None if not obj else out["stop_before_contact"] >= TARGET_STOP,
        "false_alarms_le_5pct": None if not free else out["false_alarm_rate"] <= TARGET_FALSE_ALARMS,
        "median_gap_ge_paper": None if med is None or paper is None else med >= paper,
    }
    return out


def _pct(x, ci) -> str:
    if x is None:
        return "-"
    return f"{100 * x:5.1f} [{100 * ci[0]:4.1f}, {100 * ci[1]:5.1f}]"


def _evt(c: dict) -> str:
    v = c.get("false_alarm_rate_evt")
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f}"


def format_table(per_material: dict) -> list[str]:
    lines = [f"{'material':12} {'MV':>4} {'thr':>6} {'rakes thr':>11} {'stop before contact %':>22} {'n':>4} "
             f"{'coll':>4} {'false alarms %':>20} {'n':>4} {'EVT %':>5} {'gap med (IQR) cm':>18} {'paper':>5} {'scored':>6} "
             f"{'targets':>8}"]
    for m, cells in per_material.items():
        for mv_key, c in cells.items():
            iqr = c["gap_cm_iqr"]
            gap = f"{c['gap_cm_median']:.2f} ({iqr[0]:.1f}-{iqr[1]:.1f})" if c["gap_cm_median"] is not None else "-"
            t = c["targets"]
            marks = "".join("-" if v is None else ("Y" if v else "n") for v in
                            (t["stop_before_contact_ge_97pct"], t["false_alarms_le_5pct"], t["median_gap_ge_paper"]))
            lo, hi = c.get("rake_threshold_range") or (c["threshold"], c["threshold"])
            lines.append(f"{m:12} {c['mv']:4.1f} {c['threshold']:6.2f} {f'{lo:.2f}-{hi:.2f}':>11} "
                         f"{_pct(c['stop_before_contact'], c['stop_before_contact_ci95']):>22} {c['object_rakes']:4d} "
                         f"{c['collisions']:4d} {_pct(c['false_alarm_rate'], c['false_alarm_ci95']):>20} "
                         f"{c['object_free_rakes']:4d} {_evt(c):>5} {gap:>18} {c['paper_gap_cm_median'] or 0:5.1f} "
                         f"{c['free_scored_samples_median'] or 0:6.0f} {marks:>8}")
    lines.append("targets: stop >= 97 % / false alarms <= 5 % / median gap >= paper's (Y met, n missed); "
                 "thr = the MV row's (file's rake_span), rakes thr = the range the rakes ran at; "
                 "[95 % Wilson interval]; EVT = the rate the calibration's tail model predicts for these rakes; "
                 "scored = median scored samples of an object-free rake")
    return lines


def bench_sweep(args) -> dict:
    from services.jamming_detector.calibration import Calibration

    t_start = time.perf_counter()
    materials = list(args.materials or (["sand"] if args.quick else MATERIALS))
    trials = args.trials if not args.quick or args.trials != 20 else 3
    wanted = getattr(args, "mvs", None)
    cr = _cr(args)
    cells = []          # (material, mv, threshold, calibration path)
    cal_info = {}
    cals = {}
    per_rake = not getattr(args, "row_threshold", False)
    rule = "per rake (service)" if per_rake else "row"
    for m in materials:
        path = Path(args.calibration_dir) / f"{m}.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no calibration (run `grains calibrate --material {m}`)")
        cal = cals[m] = Calibration.load(path)
        mvs = _mvs_of(cal, wanted) if wanted or not args.quick else sorted({cal.mv_star, min(r.mv for r in cal.rows)})
        cal_info[m] = {"mv_star": cal.mv_star, "threshold_rule": cal.threshold_rule, "alpha": cal.alpha,
                       "rake_span": cal.rake_span, "file": str(path)}
        for mv in mvs:
            cfg = cal.detector_config(cr, ONLINE_AV, mv)
            cells.append((m, mv, cal.threshold_for(mv), str(path), cfg.score_window, cfg.blind_samples))
    rows_path = Path(args.rows) if getattr(args, "rows", None) else None
    done = _read_rows(rows_path)
    tasks = []
    rake_thr: dict[tuple, float] = {}       # _thr_key(...) -> the rake's own threshold
    for trial in range(trials):
        for m, mv, thr, path, window, blind in cells:
            for with_object in (True, False):
                t = Task(m, "grains", trial, with_object, cell_seed(args.seed, m, mv, trial, with_object), mv,
                         "spiral", thr, path, cr=cr)
                own = service_threshold(cals[m], t) if per_rake else thr
                rake_thr[_thr_key(m, mv, trial, with_object)] = own
                run_thr = own if with_object else math.inf        # object-free rakes: open loop
                t = replace(t, threshold=run_thr)
                if _rake_key(m, mv, trial, with_object, run_thr, cr, window, blind) not in done:
                    tasks.append(t)
    if getattr(args, "report_only", False):
        tasks = []
    _log(f"{len(cells)} cells x {trials} trials x 2: {len(tasks)} rakes to run ({len(done)} already in "
         f"{rows_path}) on {args.workers} worker(s)")
    rows = dict(done)
    sink_file = rows_path.open("a") if rows_path is not None else None
    counter = [0]

    def sink(row: dict) -> None:
        rows[_key(row)] = row
        counter[0] += 1
        if sink_file is not None:
            sink_file.write(json.dumps(row, default=float) + "\n")
            sink_file.flush()
        if counter[0] % 20 == 0:
            _log(f"{counter[0]} / {len(tasks)} rakes, {time.perf_counter() - t_start:.0f} s")

    try:
        _run(tasks, args.workers, sink)
    finally:
        if sink_file is not None:
            sink_file.close()
    per_material: dict = {}
    for m, mv, thr, p, window, blind in cells:
        # one row per rake: object rakes at this threshold; object-free rakes open loop, or closed
        # loop at this very threshold (rows of an earlier run) when no open-loop row is there
        picked: dict[tuple, dict] = {}
        for (rm, rmv, tr, w, rthr, rcr, rwin, rblind), r in rows.items():
            if (rm != m or abs(rmv - mv) > 1e-9 or tr >= trials or abs(rcr - cr) > 1e-9
                    or rwin != window or rblind != blind):
                continue
            own = rake_thr.get(_thr_key(m, mv, tr, w), thr)
            if (w or rthr != math.inf) and abs(rthr - own) > 1e-6:
                continue
            if (tr, w) not in picked or rthr == math.inf:
                picked[(tr, w)] = r
        cell_rows = list(picked.values())
        tail = next(r.tail for r in Calibration.load(p).rows if abs(r.mv - mv) < 1e-9)
        free_thr = {tr: rake_thr[_thr_key(m, mv, tr, False)] for tr in range(trials)
                    if _thr_key(m, mv, tr, False) in rake_thr}
        per_material.setdefault(m, {})[f"{mv:g}"] = summarise_cell(cell_rows, m, thr, tail, free_thr)
    table = format_table(per_material)
    print("\n".join(table), file=sys.stderr, flush=True)
    targets = {m: {k: all(c["targets"][k] is not False for c in cells_.values())
                   for k in ("stop_before_contact_ge_97pct", "false_alarms_le_5pct", "median_gap_ge_paper")}
               for m, cells_ in per_material.items()}
    return {"mode": "sweep", "rake_threshold": rule, "trials": trials, "materials": materials, "seed": args.seed,
            "geometry": {"cr": cr, "av": ONLINE_AV, "depth_m": DEPTH_M}, "calibration": cal_info,
            "per_material": per_material, "targets": targets, "table": table,
            "rakes_run": len(tasks), "wall_s": time.perf_counter() - t_start}
