"""The detector on the DEM validation set: `grains bench proximity --dem DIR --json` (bench_dem).

Per group (grain size x CR, manifest.json "group"): calibrate on the group's calibration rakes with
the code of `grains calibrate --csv PATH:MV ... --cr CR --av AV` at its defaults (calibration.calibrate:
window 2000, horizon 1000, skip 500, EVT threshold at alpha 0.05 per 2000 scored samples, score =
median of 5 z, 2 in a row), then judge every other rake with the code of `grains detect --csv`
(Calibration.detector_config(cr, av, mv) + core.run_trace, the same minimum-length check).

Object rakes: an alarm before the first contact sample is an early warning; its warning gap is the
horizontal gap from the probe's surface to the object's at the alarm sample (dist_to_object_m);
"0-3 cm" and "> 3 cm" split them as issue 16 does. No alarm before contact: a miss (a collision).
A rake is unscorable when it is shorter than the detector's minimum or when contact comes before
its first scored sample (the object lies in the blind stretch); the reason is listed per rake.
Held-out object-free rakes: any alarm is a false alarm.

Baseline (`adaptive`): the mean of the last 15 samples of |F_xy| over the mean of the train window
before them, scored from the same first sample as the detector; its threshold is calibrated the
same way as the detector's: EVT (1 - alpha) quantile of the max over 2000 scored samples of the
ratio held for min_consecutive samples, from the same calibration rakes (calibration.fit_tail).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ADAPTIVE_SHORT = 15
EARLY_LIMIT_M = 0.03


def _load(d: Path):
    from services.tools.dem.run import read_dem_csv

    man = json.loads((d / "manifest.json").read_text())
    return man, {name: read_dem_csv(d / info["file"]) for name, info in man["traces"].items()}


def adaptive_ratio(f: np.ndarray, window: int, first: int, short: int = ADAPTIVE_SHORT) -> np.ndarray:
    """Ratio series (NaN before `first`, the detector's first scored sample, and before the window fills)."""
    f = np.where(np.isfinite(f), f, 0.0)
    c = np.concatenate([[0.0], np.cumsum(f)])
    n = len(f)
    r = np.full(n, np.nan)
    i = np.arange(n)
    ok = (i >= first) & (i + 1 - short - window >= 0)
    j = i[ok] + 1
    short_mean = (c[j] - c[j - short]) / short
    base = (c[j - short] - c[j - short - window]) / window
    r[ok] = np.where(base > 0, short_mean / np.where(base > 0, base, 1.0), np.inf)
    return r


def first_run_above(stat: np.ndarray, thr: float, run: int) -> int | None:
    above = np.isfinite(stat) & (stat > thr)
    if run <= 1:
        hit = np.flatnonzero(above)
        return int(hit[0]) if len(hit) else None
    k = np.convolve(above.astype(int), np.ones(run, dtype=int), mode="valid")
    hit = np.flatnonzero(k == run)
    return int(hit[0] + run - 1) if len(hit) else None


def _calibrate_group(names, traces, man, progress=None, warm_start: bool = False):
    from services.jamming_detector.calibration import (DEFAULT_WARM_START, CalibrationRun, calibrate, evt_threshold,
                                                       fit_tail, held_statistic)
    from services.jamming_detector.core import DEFAULT_MIN_CONSECUTIVE

    sc0 = man["traces"][names[0]]["scene"]
    runs = [CalibrationRun(mv=man["traces"][n]["scene"]["mv"], t_s=traces[n].t_s, f_xy=traces[n].f_xy_N, source=n)
            for n in names]
    # The arguments _calibrate_csv passes for `grains calibrate --csv ... --cr --av --out` (no other option).
    cal = calibrate(runs, sc0["cr"], sc0["av"], fs=man.get("fs_hz", 62.5), train_window=None, horizon=None,
                    refit_every=None, min_consecutive=DEFAULT_MIN_CONSECUTIVE, two_sided=False,
                    threshold_margin=0.0, trend=True, material="dem", engine="fast", progress=progress,
                    threshold_rule="evt", mv_rule="tied_slowest",
                    warm_start=DEFAULT_WARM_START if warm_start else None)   # `grains calibrate --csv ... --warm-start`
    cfg = cal.detector_config(sc0["cr"], sc0["av"], sc0["mv"])
    first = cfg.blind_samples
    held = [held_statistic(adaptive_ratio(traces[n].f_xy_N, cfg.train_window, first), cal.min_consecutive)
            for n in names]
    tail = fit_tail(held, run=ADAPTIVE_SHORT)      # one excursion per moving-mean window
    ratio_thr = (evt_threshold(tail, cal.rake_span, cal.alpha) if tail is not None
                 else float(max(np.max(h) for h in held)))
    return cal, ratio_thr


def _judge(tr, info, cal, ratio_thr) -> dict:
    from services.jamming_detector.core import run_trace

    sc = info["scene"]
    cfg = cal.detector_config(sc["cr"], sc["av"], sc["mv"])
    first = cfg.blind_samples
    hit = np.flatnonzero(tr.contact)
    contact = int(hit[0]) if len(hit) else None
    row = {"name": info["name"], "role": info["role"], "samples": len(tr), "contact_index": contact,
           "first_scored_index": first}
    n_valid = int(np.sum(np.isfinite(tr.t_s) & np.isfinite(tr.f_xy_N)))
    if n_valid < cfg.min_samples:
        row["unscorable"] = (f"{n_valid} valid samples, need at least {cfg.min_samples} "
                             f"(start skip {cfg.skip} + first fit {cfg.first_fit} + 1)")
        return row
    if contact is not None and contact <= first:
        row["unscorable"] = f"contact at sample {contact}, in the blind stretch (first scored sample {first})"
        return row
    end = contact if contact is not None else len(tr)
    res = run_trace(tr.t_s[:end], tr.f_xy_N[:end], cfg)
    ratio = adaptive_ratio(tr.f_xy_N[:end], cfg.train_window, first)
    a_idx = first_run_above(ratio, ratio_thr, cal.min_consecutive)
    row.update(grains_alarm_index=res.alarm_index, max_z=res.max_stat, threshold=cfg.threshold,
               adaptive_alarm_index=a_idx, max_ratio=float(np.nanmax(ratio)) if np.isfinite(ratio).any() else None,
               ratio_threshold=ratio_thr, scored=res.n_scored)
    if contact is not None:
        for key, idx in (("grains", res.alarm_index), ("adaptive", a_idx)):
            row[f"{key}_gap_m"] = float(tr.dist_m[idx]) if idx is not None else None
        row["gap_at_first_scored_m"] = float(tr.dist_m[first])
    return row


def _summary(rows: list[dict], key: str) -> dict:
    obj = [r for r in rows if r["role"] == "object"]
    scorable = [r for r in obj if "unscorable" not in r]
    gaps = [r[f"{key}_gap_m"] for r in scorable if r.get(f"{key}_gap_m") is not None]
    held = [r for r in rows if r["role"] == "heldout" and "unscorable" not in r]
    fa = [r for r in held if r.get(f"{key}_alarm_index") is not None]
    early = [g for g in gaps if g <= EARLY_LIMIT_M]
    return {"object_rakes": len(obj), "scorable": len(scorable), "warned": len(gaps),
            "warned_0_3cm": len(early), "warned_over_3cm": len(gaps) - len(early),
            "missed": len(scorable) - len(gaps),
            "median_gap_cm": round(float(np.median(gaps)) * 100, 2) if gaps else None,
            "median_gap_0_3cm_cm": round(float(np.median(early)) * 100, 2) if early else None,
            "heldout_object_free": len(held), "false_alarms": len(fa),
            "false_alarm_rakes": [r["name"] for r in fa]}


def bench_dem(directory, progress=None, warm_start: bool = False, groups: list[str] | None = None) -> dict:
    """The figures of the detector and the adaptive-ratio baseline on a DEM set (see module docstring).
    warm_start: each group calibrated as `grains calibrate --warm-start` (scored after 3 revolutions,
    docs/blind_stretch.md); groups: only these (default every group of the manifest)."""
    d = Path(directory)
    man, traces = _load(d)
    by_group: dict[str, list[str]] = {}
    for name, info in man["traces"].items():
        info["name"] = name
        by_group.setdefault(info["group"], []).append(name)
    rows, per_group = [], {}
    for g, names in sorted(by_group.items()):
        if groups and g not in groups:
            continue
        cal_names = sorted(n for n in names if man["traces"][n]["role"] == "calibration")
        if not cal_names:
            per_group[g] = {"error": "no calibration rakes"}
            continue
        try:
            cal, ratio_thr = _calibrate_group(cal_names, traces, man, progress, warm_start)
        except ValueError as exc:
            per_group[g] = {"error": f"calibration failed: {exc}"}
            continue
        g_rows = []
        for n in sorted(names):
            if man["traces"][n]["role"] == "calibration":
                continue
            r = _judge(traces[n], man["traces"][n], cal, ratio_thr)
            r["group"] = g
            g_rows.append(r)
            if progress:
                progress(f"{n}: grains {r.get('grains_alarm_index')} gap {r.get('grains_gap_m')} "
                         f"adaptive {r.get('adaptive_alarm_index')} gap {r.get('adaptive_gap_m')} "
                         f"{r.get('unscorable', '')}")
        rows += g_rows
        row0 = cal.rows[0]
        per_group[g] = {"threshold": cal.threshold, "mv_star": cal.mv_star, "rmse": row0.rmse,
                        "calibration_block_exceed": row0.block_exceed, "calibration_blocks": row0.n_blocks,
                        "ratio_threshold": ratio_thr, "calibration_rakes": cal_names,
                        "grains": _summary(g_rows, "grains"), "adaptive": _summary(g_rows, "adaptive")}
    return {"dem_dir": str(d), "warm_start": warm_start, "liggghts": man.get("liggghts"), "traces": len(man["traces"]),
            "grains": _summary(rows, "grains"), "adaptive": _summary(rows, "adaptive"),
            "groups": per_group, "unscorable": {r["name"]: r["unscorable"] for r in rows if "unscorable" in r},
            "rakes": rows}


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="the detector on a DEM set (JSON on stdout)")
    ap.add_argument("dir", nargs="?", default="tests/fixtures/dem")
    ap.add_argument("--warm-start", action="store_true", help="calibrate each group with a warm start")
    ap.add_argument("--groups", nargs="+", default=None, help="only these groups (manifest 'group')")
    args = ap.parse_args(argv)
    out = bench_dem(args.dir, progress=lambda m: print(f"[dem judge] {m}", file=sys.stderr, flush=True),
                    warm_start=args.warm_start, groups=args.groups)
    print(json.dumps(out, indent=1, default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
