"""Offline parameter calibration of GRAINS (paper Fig. 3-A, Table 2): MV*, T* and the z threshold.

Input: object-free rakes of one granular material at several motion velocities MV_i (paper: 0.2..0.7,
CR 0.02 m, AV 0.01 m). For each MV_i: T_i = eq. S2 prior; the trace is cut into segments; the GP
fitted on the `train_window` samples before a segment z-scores that segment; RMSE_i of all z-scores
(sqrt(mean z^2): 1 for a perfectly calibrated GP). MV* = argmin RMSE_i, T* = T_i at MV*,
threshold = max z at MV* (+ an optional additive margin, default 0 as in the paper).

The z-scores come from the online detector itself (`core.run_trace`, synchronous), so calibration
and detection share every choice: start skip, despiking, one/two-sided score, warm-started refits.
Segments are `refit_every` samples long (default = the detector's default cadence, stored in the
file and reused by detection so the threshold matches the statistic the detector computes; pass
refit_every = horizon for the paper's exact segmentation). With min_consecutive = m the threshold
is the largest z held for m scored samples in a row (m = 1: the plain max z of the paper); the raw
max z is reported as well. Several runs at the same MV are pooled.

The result is a plain dataclass saved as JSON: the calibration file the detector service loads.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Callable

import numpy as np

from services.jamming_detector.core import (DEFAULT_HORIZON, DEFAULT_MIN_CONSECUTIVE, DEFAULT_TRAIN_WINDOW,
                                            DetectorConfig, default_refit_every, run_trace, sustained_max)
from services.jamming_detector.engines import make_engine

CALIBRATION_VERSION = 1


@dataclass
class CalibrationRun:
    """One object-free rake at motion velocity `mv`."""
    mv: float
    t_s: np.ndarray
    f_xy: np.ndarray
    source: str = ""


@dataclass
class CalibrationRow:
    mv: float
    t_prior: float            # eq. S2 prior, samples (Table 2 header)
    t_fit: float              # median fitted period, samples
    rmse: float
    max_z: float              # largest z-score (|z| if two-sided)
    max_z_sustained: float    # largest z held for min_consecutive samples (== max_z when 1)
    n_segments: int
    n_scored: int


@dataclass
class Calibration:
    material: str
    rows: list[CalibrationRow]
    mv_star: float
    t_star: float             # prior period at MV*, samples
    t_star_fit: float         # fitted period at MV*, samples
    threshold: float
    cr: float
    av: float
    fs: float
    train_window: int
    horizon: int
    refit_every: int
    start_skip: int
    min_consecutive: int
    two_sided: bool
    threshold_margin: float
    engine: str
    created: str
    version: int = CALIBRATION_VERSION
    sources: list[str] = field(default_factory=list)
    trend: bool = True

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        d = dict(d)
        if d.get("version") != CALIBRATION_VERSION:
            raise ValueError(f"unsupported calibration version {d.get('version')!r}")
        d["rows"] = [CalibrationRow(**r) for r in d["rows"]]
        return cls(**d)

    def save(self, path) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh, indent=2, allow_nan=True)
            fh.write("\n")

    @classmethod
    def load(cls, path) -> "Calibration":
        with open(path, encoding="utf-8") as fh:
            return cls.from_dict(json.load(fh))

    def detector_config(self, cr: float, av: float, mv: float, *, fs: float | None = None,
                        train_window: int | None = None, horizon: int | None = None,
                        refit_every: int | None = None, engine: str | None = None) -> DetectorConfig:
        """Detector settings for a rake (CR, AV, MV may differ from the calibration rakes: the paper
        calibrates at CR 0.02 and senses at CR 0.01); window, cadence and rules from this file unless
        overridden (a different window gets its own default start skip)."""
        window = train_window or self.train_window
        horizon = horizon or self.horizon
        return DetectorConfig.for_rake(
            self.threshold, cr, av, mv, fs or self.fs, train_window=window, horizon=horizon,
            refit_every=refit_every or min(self.refit_every, horizon),
            start_skip=self.start_skip if window == self.train_window else None,
            min_consecutive=self.min_consecutive, two_sided=self.two_sided, trend=self.trend,
            engine=engine or self.engine)


def calibrate(runs: list[CalibrationRun], cr: float, av: float, *, fs: float = 62.5,
              train_window: int = DEFAULT_TRAIN_WINDOW, horizon: int = DEFAULT_HORIZON,
              refit_every: int | None = None, start_skip: int | None = None,
              min_consecutive: int = DEFAULT_MIN_CONSECUTIVE, two_sided: bool = False,
              threshold_margin: float = 0.0, trend: bool = True, material: str = "unknown", engine: str = "fast",
              progress: Callable[[str], None] | None = None) -> Calibration:
    """Table 2 for one material. Raises ValueError for unusable input (no runs, a run too short)."""
    from shared.trajectory import period_prior_samples

    if not runs:
        raise ValueError("no calibration runs")
    refit_every = default_refit_every(horizon) if refit_every is None else refit_every
    by_mv: dict[float, list[CalibrationRun]] = {}
    for run in runs:
        by_mv.setdefault(round(float(run.mv), 6), []).append(run)
    rows: list[CalibrationRow] = []
    skip = None
    for mv in sorted(by_mv):
        t_prior = period_prior_samples(cr, av, mv, fs)
        cfg = DetectorConfig(threshold=math.inf, period_prior_s=t_prior / fs, fs=fs, train_window=train_window,
                             horizon=horizon, refit_every=refit_every, start_skip=start_skip,
                             min_consecutive=min_consecutive, two_sided=two_sided, trend=trend, engine=engine)
        skip = cfg.skip
        stats, periods, n_segments = [], [], 0
        sustained = -math.inf
        for run in by_mv[mv]:
            valid = int(np.sum(np.isfinite(run.f_xy) & np.isfinite(run.t_s)))
            if valid < cfg.min_samples:
                name = run.source or f"run at MV {mv}"
                raise ValueError(f"{name}: {valid} valid samples, need at least {cfg.min_samples} "
                                 f"(start skip {cfg.skip} + train window {train_window} + 1)")
            if progress:
                progress(f"MV {mv:g}: T prior {t_prior:.1f} samples, {len(run.f_xy)} samples"
                         f"{' from ' + run.source if run.source else ''}")
            res = run_trace(run.t_s, run.f_xy, cfg, make_engine(engine))
            s = res.stat[np.isfinite(res.stat)]
            stats.append(s)
            sustained = max(sustained, sustained_max(s, min_consecutive))
            n_segments += len(res.predictions)
            periods += [p.hyper.period_s * fs for p in res.predictions]
        s = np.concatenate(stats)
        rows.append(CalibrationRow(mv=mv, t_prior=t_prior, t_fit=float(np.median(periods)),
                                   rmse=float(np.sqrt(np.mean(s * s))), max_z=float(np.max(s)),
                                   max_z_sustained=float(sustained), n_segments=n_segments, n_scored=len(s)))
        if progress:
            r = rows[-1]
            progress(f"MV {mv:g}: RMSE {r.rmse:.4f}  max z {r.max_z:.2f}  ({r.n_segments} segments)")
    best = min(rows, key=lambda r: (r.rmse, r.mv))   # ties: the slower, safer MV
    return Calibration(material=material, rows=rows, mv_star=best.mv, t_star=best.t_prior, t_star_fit=best.t_fit,
                       threshold=best.max_z_sustained + threshold_margin, cr=cr, av=av, fs=fs,
                       train_window=train_window, horizon=horizon, refit_every=refit_every, start_skip=skip,
                       min_consecutive=min_consecutive, two_sided=two_sided, threshold_margin=threshold_margin,
                       engine=engine, created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                       sources=[r.source for r in runs], trend=trend)


def format_table(cal: Calibration) -> str:
    """Table-2-style text: one line per MV, the chosen MV* marked with '*'."""
    score = "|z|" if cal.two_sided else "z"
    held = f"max {score} x{cal.min_consecutive}"
    lines = [f"GM {cal.material}: CR {cal.cr:g} m, AV {cal.av:g} m, fs {cal.fs:g} Hz, window {cal.train_window}, "
             f"horizon {cal.horizon}, segments of {cal.refit_every}, engine {cal.engine}"
             f"{', trend' if cal.trend else ''}",
             f"{'':2}{'MV':>5} {'T_prior':>8} {'T_fit':>8} {'RMSE':>8} {'max ' + score:>8} {held:>12} {'segments':>9}"]
    for r in cal.rows:
        mark = "*" if r.mv == cal.mv_star else " "
        lines.append(f"{mark:2}{r.mv:5.2f} {r.t_prior:8.0f} {r.t_fit:8.1f} {r.rmse:8.4f} {r.max_z:8.2f} "
                     f"{r.max_z_sustained:12.2f} {r.n_segments:9d}")
    lines.append(f"MV* = {cal.mv_star:g}   T* = {cal.t_star:.0f} samples (fitted {cal.t_star_fit:.1f})   "
                 f"threshold = {cal.threshold:.2f}")
    return "\n".join(lines)
