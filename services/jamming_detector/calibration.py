"""Offline parameter calibration of GRAINS (paper Fig. 3-A, Table 2): MV*, T* and the z threshold.

Input: object-free rakes of one granular material at several motion velocities MV_i (paper: 0.2..0.7,
CR 0.02 m, AV 0.01 m). For each MV_i: T_i = eq. S2 prior; the trace is cut into segments; the GP
fitted on the `train_window` samples before a segment z-scores that segment; RMSE_i of all z-scores
(sqrt(mean z^2): 1 for a perfectly calibrated GP).

Window, horizon, refit cadence and start skip are counted in periods of each MV's prior T_i
(`sizing`, core.PeriodSizing: the paper's 2000 / 1000 / 250 samples at MV 0.2, the same number of
revolutions at every other MV, data-driven end of the start transient), and the file keeps the
sizing, so an online rake at MV gets exactly the sample counts its MV was scored with here (on
another CR the window then spans another number of revolutions) and the transient rule runs on the
rake's own period (`detector_config`); files without a sizing use their sample counts everywhere.

The z-scores come from the online detector itself (`core.run_trace`, synchronous), so calibration
and detection share every choice: start skip, despiking, one/two-sided score, score window,
warm-started refits. Segments are `refit_every` samples long (default = the detector's cadence,
stored in the file and reused by detection). Several runs at the same MV are pooled.

MV* (`mv_rule`): "paper" argmin RMSE_i; "tied_slowest" (default) the slowest MV within one
bootstrap standard error of the minimum, or RMSE_TIE_REL of it where that is wider. Threshold
(`threshold_rule`) on the detection statistic: "paper" its max at MV* over the calibration data (+ margin); "evt" (default) the (1 - alpha)
quantile of its maximum over an online rake of `rake_span` scored samples, from a
peaks-over-threshold model of the calibration tail. Why, and the formulas: docs/detector.md.

Warm start (`warm_start`, a WarmStart): the rows also keep each MV's fitted kernel (median of its
windows' hyperparameters, the period as a ratio to the prior), and an online rake reuses it as a
fixed kernel: it skips `skip` revolutions of its own period, fits level, trend and phase on the next
`first` revolutions and scores from then on, the window growing to `train_window`. The calibration
then scores its own runs again on exactly that schedule (fresh detectors restarted every
blind + rake_span samples, so every stretch of the runs is scored as the start of a rake is), and
the rows, MV* and the threshold come from those scores (docs/blind_stretch.md).

Score window (`score_window`, `score_path_mm`, `score_path_xi`): the score is the median of the last
5 z; an MV whose median-of-5 tail is heavy (xi > 0.25) is scored with a median over 5 mm of path
instead (at most 17 samples), and its row keeps the window its rakes then use (docs/detector.md).

The result is a plain dataclass saved as JSON: the calibration file the detector service loads.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Callable

import numpy as np

from services.jamming_detector.core import (DEFAULT_HORIZON, DEFAULT_MIN_CONSECUTIVE, DEFAULT_TRAIN_WINDOW, DetectorConfig,
                                            PeriodSizing, default_refit_every, held_statistic, run_trace)
from services.jamming_detector.engines import Hyper, make_engine
from shared import messages

CALIBRATION_VERSION = 1
THRESHOLD_RULES = ("evt", "paper")
MV_RULES = ("tied_slowest", "paper")
# An RMSE of z this close to the best predicts as well (the threshold absorbs the difference),
# whatever its standard error, and a slower rake warns earlier: sand at MV 0.4 1.14 against 1.10
# at 0.7, median warning gap 2.6 against 1.5 cm (docs/detector.md, seventeenth session)
RMSE_TIE_REL = 0.05
DEFAULT_ALPHA = 0.05          # per-rake false-alarm rate on object-free rakes
DEFAULT_RAKE_SPAN = 2000      # scored samples of an online rake (~32 s at 62.5 Hz)
DEFAULT_TAIL_FRACTION = 0.02  # exceedances of the top 2 % of s (>= ~40 clusters on 12 000 samples)
BOOTSTRAP_SAMPLES = 400
# Median of 5 z: robust to 2 impulsive samples in a row, ~3 samples (48 ms) of delay (docs/detector.md).
CALIBRATION_SCORE_WINDOW = 5
# ... widened where that score's tail is heavy (xi > 0.25: soybean at MV 0.2 and 0.3, xi 0.58 / 0.38)
# to the window over the same path as at MV 0.7 (5 mm), at most 17 samples. At every MV it cost the
# DEM set half its warning distance; where the tail is heavy it cured soybean's slow rakes in the sim
# (docs/detector.md, "A score window over a path").
DEFAULT_SCORE_PATH_MM = 5.0
DEFAULT_SCORE_PATH_XI = 0.25
SCORE_WINDOW_MAX = 17


def path_score_window(path_mm: float, mv: float, fs: float, least: int = 1, most: int = SCORE_WINDOW_MAX) -> int:
    """The odd number of samples nearest to `path_mm` of probe path at MV `mv`, within [least, most]."""
    from shared.trajectory import speed_m_s

    per_sample_mm = speed_m_s(mv) / fs * 1e3
    m = 2 * int(round((path_mm / per_sample_mm - 1) / 2)) + 1
    return max(least, min(most, m))


@dataclass(frozen=True)
class WarmStart:
    """Blind stretch of a warm-started rake in revolutions of its own prior period: `skip` not used
    (the start transient), then `first` trained on before the first fit with the calibration's kernel.
    Two revolutions of skip: with one (scoring from the third), online rakes at MV 0.2 false-alarmed
    on 36-49 of 100 object-free rakes in sand and cassia seed (docs/blind_stretch.md)."""
    skip: float = 2.0
    first: float = 1.0

    def __post_init__(self):
        for name in ("skip", "first"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"warm start {name} must be a number of revolutions >= 0, got {v!r}")
        if not self.first > 0:
            raise ValueError("warm start first must be > 0 revolutions")

    def samples(self, period_samples: float, train_window: int) -> dict:
        return dict(start_skip=int(round(self.skip * period_samples)),
                    first_window=int(min(max(round(self.first * period_samples), 10), train_window)))

    @property
    def blind_periods(self) -> float:
        return self.skip + self.first

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WarmStart":
        return cls(**d)


DEFAULT_WARM_START = WarmStart()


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
    rmse_se: float | None = None        # block-bootstrap standard error of rmse (None: < 2 blocks)
    threshold_evt: float | None = None  # (1 - alpha) quantile of the max of s over rake_span samples
    tail: dict | None = None            # peaks-over-threshold model: u, zeta, sigma, xi, theta, n_exceed, n
    block_exceed: float | None = None   # fraction of rake_span blocks of the calibration data above threshold_evt
    n_blocks: int = 0
    train_window: int | None = None     # the sample counts this MV was scored with (None: the file's)
    horizon: int | None = None
    start_skip: int | None = None       # least samples skipped (data-driven rule: see skipped)
    skipped: list[int] | None = None    # samples each run skipped before training
    # the MV's kernel (median over its windows; period_ratio = fitted period / prior): a warm-started
    # rake's fixed kernel. None: files from before.
    hyper: dict | None = None
    score_window: int | None = None     # the median window this MV was scored with (None: the file's)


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
    score_window: int = 1
    threshold_rule: str = "paper"     # files from before the EVT rule used the paper's max z
    mv_rule: str = "paper"
    alpha: float = DEFAULT_ALPHA
    rake_span: int = DEFAULT_RAKE_SPAN
    # Window, horizon, refit cadence and skip in periods of each rake's prior T (core.PeriodSizing);
    # the sample fields above are then those of MV* on the calibration spiral. None (files from
    # before): the sample fields hold for every rake, as in the paper.
    sizing: dict | None = None
    # WarmStart (revolutions): rakes use the row's kernel, fixed, and a growing first window; the
    # rows' scores and the threshold are on that schedule. None: windows are trained in full first.
    warm_start: dict | None = None
    # The score's median window as a path length (mm; `score_window` is then its least sample count):
    # every MV's window covers the same path. None (files from before): `score_window` samples at every MV.
    score_path_mm: float | None = None
    # ... only at the MVs whose `score_window` tail has xi above this (None: at every MV)
    score_path_xi: float | None = None

    def score_window_at(self, mv: float) -> int:
        """The median window of a rake at `mv`, in samples: its row's, or for an MV without a row
        the path rule's."""
        if self.score_path_mm is None:
            return self.score_window
        row = next((r for r in self.rows if abs(r.mv - mv) < 1e-9 and r.score_window), None)
        if row is not None:
            return row.score_window
        if self.score_path_xi is not None:     # an MV without a row: its nearest row decides
            near = min((r for r in self.rows if r.score_window), key=lambda r: abs(r.mv - mv), default=None)
            if near is None or near.score_window == self.score_window:
                return self.score_window
        return path_score_window(self.score_path_mm, mv, self.fs, self.score_window)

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

    def info(self) -> messages.CalibrationInfo:
        """The CalibrationInfo message of this calibration: its fields are read off the message's
        declaration (INFO_FIELDS, INFO_ROW_FIELDS), so a field added there is filled from here."""
        return messages.CalibrationInfo(
            **{f: getattr(self, f) for f in INFO_FIELDS},
            rows=[messages.CalibrationRow(**{f: getattr(r, src) for f, src in INFO_ROW_FIELDS.items()})
                  for r in self.rows])

    def detector_config(self, cr: float, av: float, mv: float, *, fs: float | None = None,
                        train_window: int | None = None, horizon: int | None = None,
                        refit_every: int | None = None, engine: str | None = None,
                        scored_span: int | None = None) -> DetectorConfig:
        """Detector settings for a rake (CR, AV, MV may differ from the calibration rakes: the paper
        calibrates at CR 0.02 and senses at CR 0.01); window, cadence and rules from this file unless
        overridden (a different window gets its own default start skip). With a period sizing the
        window sample counts are those calibration scored this MV with (its spiral's period), the
        transient rule uses this rake's own period.

        The threshold is that of the rake's MV row, which was calibrated on that MV's own scores (its
        score window too), at rake_span scored samples or `scored_span` (the samples this rake will
        score, see `scored_span()`) when longer: the per-rake false-alarm rate stays alpha. Measured: on
        30 cm object-free sandbox rakes at MV 0.3 (6853 scored samples) the file's threshold for 2000
        scored samples alarmed on 3 of 6. An MV without a row of its own gets the file's threshold
        (MV*'s), raised by MV*'s tail for a long rake."""
        base = self.threshold
        own = next((r for r in self.rows if abs(r.mv - mv) < 1e-9 and r.tail), None)
        if self.threshold_rule != "paper":
            span = max(int(scored_span or 0), self.rake_span)
            if own is not None:
                base = self.threshold_for(own.mv, rake_span=span)
            elif span > self.rake_span:
                base = max(base, self.threshold_for(self.mv_star, rake_span=span))
        return self._detector_config(base, cr, av, mv, fs=fs, train_window=train_window, horizon=horizon,
                                     refit_every=refit_every, engine=engine)

    def rake_config(self, kind: str, length_m: float, cr: float, av: float, mv: float) -> DetectorConfig:
        """The detector service's settings for a rake command of `length_m` (axis, start to goal): this
        MV's, at the threshold that keeps the per-rake false-alarm rate for the samples it will score."""
        return self.detector_config(cr, av, mv, scored_span=self.scored_span(kind, length_m, cr, av, mv))

    def scored_span(self, kind: str, length_m: float, cr: float, av: float, mv: float) -> int:
        """Samples a rake of `length_m` (axis, start to goal) scores: its duration at fs less the
        blind samples (skip at its cap + window); 0 if it ends blind."""
        from shared.trajectory import period_prior_samples, speed_m_s

        fs = self.fs
        if kind == "spiral":
            total = length_m / av * period_prior_samples(cr, av, mv, fs)
        else:
            total = length_m / speed_m_s(mv) * fs
        return max(0, int(total) - self.blind_samples(cr, av, mv))

    def _detector_config(self, threshold: float, cr: float, av: float, mv: float, *, fs: float | None,
                         train_window: int | None, horizon: int | None, refit_every: int | None,
                         engine: str | None) -> DetectorConfig:
        fs = fs or self.fs
        if self.warm_start is not None and train_window is None:
            from shared.trajectory import period_prior_samples

            own = period_prior_samples(cr, av, mv, fs)
            window = self.train_window
            horizon = horizon or self.horizon
            return DetectorConfig.for_rake(
                threshold, cr, av, mv, fs, train_window=window, horizon=horizon,
                refit_every=refit_every or min(self.refit_every, horizon),
                min_consecutive=self.min_consecutive, two_sided=self.two_sided, trend=self.trend,
                engine=engine or self.engine, score_window=self.score_window_at(mv), optimize=False,
                init_hyper=self.warm_hyper(mv, own / fs), **WarmStart.from_dict(self.warm_start).samples(own, window))
        if self.sizing is not None and train_window is None:
            from shared.trajectory import period_prior_samples

            # Window, horizon and cadence: the sample counts this MV was calibrated with (periods of
            # the calibration spiral at this MV): the z statistics depend on the samples a window
            # holds, not only on its revolutions (docs/detector.md, "Sizing in periods").
            # The transient rule compares revolutions of this rake: its own period.
            sizing = PeriodSizing.from_dict(self.sizing)
            n = sizing.samples(period_prior_samples(self.cr, self.av, mv, fs))
            own = period_prior_samples(cr, av, mv, fs)
            if n["transient_period"]:
                n["transient_period"] = min(int(round(own)), n["train_window"])
                n["transient_cap"] = int(round(sizing.transient_cap * own))
            if horizon is not None:
                n["horizon"], n["refit_every"] = horizon, min(n["refit_every"], horizon)
            if refit_every is not None:
                n["refit_every"] = refit_every
            return DetectorConfig.for_rake(threshold, cr, av, mv, fs, min_consecutive=self.min_consecutive,
                                           two_sided=self.two_sided, trend=self.trend, engine=engine or self.engine,
                                           score_window=self.score_window_at(mv), **n)
        window = train_window or self.train_window
        horizon = horizon or self.horizon
        return DetectorConfig.for_rake(
            threshold, cr, av, mv, fs, train_window=window, horizon=horizon,
            refit_every=refit_every or min(self.refit_every, horizon),
            start_skip=self.start_skip if window == self.train_window else None,
            min_consecutive=self.min_consecutive, two_sided=self.two_sided, trend=self.trend,
            engine=engine or self.engine, score_window=self.score_window_at(mv))

    def warm_hyper(self, mv: float, period_prior_s: float) -> Hyper:
        """The kernel of the row nearest `mv` (the calibration's own fit), its period rescaled to
        this rake's prior (period_prior_s): the pattern repeats once per revolution on any spiral."""
        h = dict(self._row_near(mv).hyper)
        ratio = float(h.pop("period_ratio"))
        return Hyper.from_dict({**h, "period_s": ratio * period_prior_s})

    def _row_near(self, mv: float) -> CalibrationRow:
        rows = [r for r in self.rows if r.hyper]
        if not rows:
            raise ValueError("warm start needs the rows' kernels (hyper): re-run the calibration")
        return min(rows, key=lambda r: (abs(r.mv - mv), r.mv))

    @property
    def blind_periods(self) -> float | None:
        """Revolutions of a rake before its first scored sample (warm start); None: sample counts."""
        return WarmStart.from_dict(self.warm_start).blind_periods if self.warm_start is not None else None

    @property
    def skip_cap_periods(self) -> float | None:
        """Most revolutions of a rake the data-driven skip may take; None without it."""
        if self.sizing is None:
            return None
        z = PeriodSizing.from_dict(self.sizing)
        return z.transient_cap if z.transient else None

    def blind_samples(self, cr: float, av: float, mv: float) -> int:
        """Most samples of a rake before its first scored sample (skip at its cap + first fit)."""
        return self.detector_config(cr, av, mv).blind_samples

    def threshold_for(self, mv: float, rake_span: int | None = None, alpha: float | None = None) -> float:
        """The threshold of the MV row for another rake length / false-alarm rate (same rule)."""
        row = next(r for r in self.rows if abs(r.mv - mv) < 1e-9)
        if self.threshold_rule == "paper" or row.tail is None:
            return row.max_z_sustained + self.threshold_margin
        return evt_threshold(row.tail, rake_span or self.rake_span, self.alpha if alpha is None else alpha) \
            + self.threshold_margin


DEFAULT_SIZING = PeriodSizing()


# CalibrationInfo field -> Calibration attribute (same names but the rows); the rows' renames: the
# message names the period prior and the sustained max z as the detector reports them.
INFO_FIELDS = tuple(f for f in messages.CalibrationInfo.model_fields if f not in ("header", "rows"))
_ROW_RENAMES = {"period_prior": "t_prior", "max_z": "max_z_sustained", "threshold": "threshold_evt"}
INFO_ROW_FIELDS = {f: _ROW_RENAMES.get(f, f) for f in messages.CalibrationRow.model_fields}


def calibrate(runs: list[CalibrationRun], cr: float, av: float, *, fs: float = 62.5,
              train_window: int | None = None, horizon: int | None = None,
              refit_every: int | None = None, start_skip: int | None = None,
              sizing: PeriodSizing | None = None, warm_start: WarmStart | None = None,
              min_consecutive: int = DEFAULT_MIN_CONSECUTIVE, two_sided: bool = False,
              threshold_margin: float = 0.0, trend: bool = True, material: str = "unknown", engine: str = "fast",
              score_window: int = CALIBRATION_SCORE_WINDOW,
              score_path_mm: float | None = DEFAULT_SCORE_PATH_MM,
              score_path_xi: float | None = DEFAULT_SCORE_PATH_XI,
              threshold_rule: str = "evt",
              mv_rule: str = "tied_slowest",
              alpha: float = DEFAULT_ALPHA, rake_span: int = DEFAULT_RAKE_SPAN,
              progress: Callable[[str], None] | None = None) -> Calibration:
    """Table 2 for one material. Raises ValueError for unusable input (no runs, a run too short).
    Window, horizon, refit cadence and skip: sample counts for every MV (defaults: the paper's
    2000 / 1000, refit min(250, horizon), skip window // 4), or with `sizing` (e.g. DEFAULT_SIZING)
    in periods of each MV's prior, unless one of train_window, horizon, refit_every, start_skip is
    given. Sizing is not the default yet: docs/blind_stretch.md has the measurements. `warm_start`
    (with sample counts, not with a sizing): see the module docstring. `score_path_mm`: each MV's
    median window covers this much path (at least `score_window` samples); with `score_path_xi`
    only where the tail of the `score_window` score is heavier than that (xi above it)."""
    from shared.trajectory import period_prior_samples

    if not runs:
        raise ValueError("no calibration runs")
    if threshold_rule not in THRESHOLD_RULES:
        raise ValueError(f"threshold_rule must be one of {THRESHOLD_RULES}, got {threshold_rule!r}")
    if mv_rule not in MV_RULES:
        raise ValueError(f"mv_rule must be one of {MV_RULES}, got {mv_rule!r}")
    if not 0.0 < alpha < 1.0 or rake_span < 1:
        raise ValueError("alpha must be in (0, 1) and rake_span >= 1")
    if any(v is not None for v in (train_window, horizon, refit_every, start_skip)):
        sizing = None
    if warm_start is not None and sizing is not None:
        raise ValueError("warm_start works with sample-count windows, not with a period sizing")
    if score_path_mm is None or (warm_start is not None and score_path_xi is not None):
        # the heavy-tail rule scores on the cold schedule only: a warm start keeps its one window
        score_path_mm = score_path_xi = None
    train_window = DEFAULT_TRAIN_WINDOW if train_window is None else train_window
    horizon = DEFAULT_HORIZON if horizon is None else horizon
    refit_every = default_refit_every(horizon) if refit_every is None else refit_every
    by_mv: dict[float, list[CalibrationRun]] = {}
    for run in runs:
        by_mv.setdefault(round(float(run.mv), 6), []).append(run)
    rows: list[CalibrationRow] = []
    for mv in sorted(by_mv):
        t_prior = period_prior_samples(cr, av, mv, fs)
        counts = sizing.samples(t_prior) if sizing is not None else dict(
            train_window=train_window, horizon=horizon, refit_every=refit_every, start_skip=start_skip)
        path_window = None if score_path_mm is None else path_score_window(score_path_mm, mv, fs, score_window)
        window = path_window if path_window is not None and score_path_xi is None else score_window

        def score_runs(window: int):
            cfg = DetectorConfig(threshold=math.inf, period_prior_s=t_prior / fs, fs=fs,
                                 min_consecutive=min_consecutive, two_sided=two_sided, trend=trend, engine=engine,
                                 score_window=window, **counts)
            zs, held, periods, skipped, n_segments = [], [], [], [], 0
            fitted: list[Hyper] = []
            for run in by_mv[mv]:
                valid = int(np.sum(np.isfinite(run.f_xy) & np.isfinite(run.t_s)))
                if valid < cfg.min_samples:
                    name = run.source or f"run at MV {mv}"
                    raise ValueError(f"{name}: {valid} valid samples, need at least {cfg.min_samples} "
                                     f"(start skip {cfg.skip} + train window {cfg.train_window} + 1)")
                if progress:
                    progress(f"MV {mv:g}: T prior {t_prior:.1f} samples, {len(run.f_xy)} samples"
                             f"{' from ' + run.source if run.source else ''}, median of {window}")
                res = run_trace(run.t_s, run.f_xy, cfg, make_engine(engine))
                z = res.z[np.isfinite(res.z)]
                zs.append(np.abs(z) if two_sided else z)
                held.append(held_statistic(res.stat, min_consecutive))
                n_segments += len(res.predictions)
                periods += [p.hyper.period_s * fs for p in res.predictions]
                fitted += [p.hyper for p in res.predictions]
                skipped.append(res.stats["skipped"])
            return cfg, zs, held, periods, skipped, n_segments, fitted

        cfg, zs, held, periods, skipped, n_segments, fitted = score_runs(window)
        tail = None             # the fit of `held` as it stands, once known
        if score_path_xi is not None and path_window > window:
            # a heavy tail at this MV: excursions longer than the median removes (soybean at MV 0.2:
            # 3-8 samples, xi 0.58); widen it to the path rule's window, which removes them
            tail = fit_tail(held, run=cfg.score_window)
            if tail is not None and tail["xi"] > score_path_xi:
                cfg, zs, held, periods, skipped, n_segments, fitted = score_runs(path_window)
                tail = None
        kernel = _median_kernel(fitted, t_prior / fs)
        if warm_start is not None:
            # score again on the warm-started schedule: the threshold must be that of the rakes' scores
            # (through a one-row Calibration: the very code that configures an online rake)
            one_row = Calibration(
                material=material, rows=[CalibrationRow(mv, t_prior, 0.0, 0.0, 0.0, 0.0, 0, 0, hyper=kernel)],
                mv_star=mv, t_star=t_prior, t_star_fit=t_prior, threshold=math.inf, cr=cr, av=av, fs=fs,
                train_window=train_window, horizon=horizon, refit_every=refit_every, start_skip=0,
                min_consecutive=min_consecutive, two_sided=two_sided, threshold_margin=0.0, engine=engine,
                created="", trend=trend, score_window=score_window, warm_start=warm_start.as_dict(),
                score_path_mm=score_path_mm)
            cfg = one_row.detector_config(cr, av, mv)
            zs, held, skipped, n_segments = _score_as_rakes(by_mv[mv], cfg, rake_span, min_consecutive, two_sided)
            tail = None
        z_all = np.concatenate(zs)
        s_all = np.concatenate(held)
        if tail is None:
            tail = fit_tail(held, run=cfg.score_window)
        thr_evt = evt_threshold(tail, rake_span, alpha) if tail is not None else None
        exceed, n_blocks = block_exceedance(held, rake_span, thr_evt)
        if warm_start is not None and thr_evt is not None:
            # each scored stretch is one rake (rake_span scored samples at most): the rakes that alarm
            maxima = [float(np.max(h)) for h in held if len(h)]
            exceed, n_blocks = float(np.mean(np.array(maxima) > thr_evt)), len(maxima)
        rows.append(CalibrationRow(mv=mv, t_prior=t_prior, t_fit=float(np.median(periods)),
                                   rmse=float(np.sqrt(np.mean(z_all * z_all))), max_z=float(np.max(z_all)),
                                   max_z_sustained=float(np.max(s_all)), n_segments=n_segments,
                                   n_scored=len(z_all), rmse_se=bootstrap_rmse_se(zs, cfg.refit_every),
                                   threshold_evt=thr_evt, tail=tail, block_exceed=exceed, n_blocks=n_blocks,
                                   train_window=cfg.train_window, horizon=cfg.horizon, start_skip=cfg.skip,
                                   skipped=skipped, hyper=kernel, score_window=cfg.score_window))
        if progress:
            r = rows[-1]
            progress(f"MV {mv:g}: RMSE {r.rmse:.4f} +- {r.rmse_se or math.nan:.4f}  max z {r.max_z:.2f}  "
                     f"max s {r.max_z_sustained:.2f}  EVT threshold {r.threshold_evt or math.nan:.2f}  "
                     f"({r.n_segments} segments)")
    best = choose_mv_star(rows, mv_rule)
    # With a sizing, start_skip is the most the data-driven rule may skip at MV* on this spiral, so
    # start_skip + train_window stays what a planner must treat as blind (explorer, demo).
    best_counts = _blind_counts(sizing.samples(best.t_prior)) if sizing is not None else dict(
        train_window=train_window, horizon=horizon, refit_every=refit_every,
        start_skip=DetectorConfig(1.0, 1.0, train_window=train_window, horizon=horizon, refit_every=refit_every,
                                  start_skip=start_skip).skip)
    if warm_start is not None:
        best_counts["start_skip"] = warm_start.samples(best.t_prior, train_window)["start_skip"]
    if threshold_rule == "evt" and best.threshold_evt is not None:
        threshold = best.threshold_evt + threshold_margin
    else:
        threshold, threshold_rule = best.max_z_sustained + threshold_margin, "paper"
    return Calibration(material=material, rows=rows, mv_star=best.mv, t_star=best.t_prior, t_star_fit=best.t_fit,
                       threshold=threshold, cr=cr, av=av, fs=fs,
                       train_window=best_counts["train_window"], horizon=best_counts["horizon"],
                       refit_every=best_counts["refit_every"], start_skip=best_counts["start_skip"],
                       min_consecutive=min_consecutive, two_sided=two_sided, threshold_margin=threshold_margin,
                       engine=engine, created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                       sources=[r.source for r in runs], trend=trend, score_window=score_window,
                       score_path_mm=score_path_mm, score_path_xi=score_path_xi,
                       threshold_rule=threshold_rule, mv_rule=mv_rule, alpha=alpha, rake_span=rake_span,
                       sizing=sizing.as_dict() if sizing is not None else None,
                       warm_start=warm_start.as_dict() if warm_start is not None else None)


def _median_kernel(fitted: list[Hyper], period_prior_s: float) -> dict | None:
    """The MV's kernel for warm starts: per parameter the median over its windows' fits (variances
    in log space), the period as a ratio to the prior (the rake's own prior rescales it)."""
    if not fitted:
        return None
    med = {k: float(np.exp(np.median(np.log([getattr(h, k) for h in fitted]))))
           for k in ("signal_var", "length_scale", "noise_var", "const_var")}
    med["period_ratio"] = float(np.median([h.period_s for h in fitted])) / period_prior_s
    return med


def _score_as_rakes(runs: list[CalibrationRun], cfg: DetectorConfig, rake_span: int, min_consecutive: int,
                    two_sided: bool):
    """z and held statistic of the runs as online rakes see them: each run cut into consecutive
    stretches of blind + rake_span samples, each scored by a fresh detector from its own start
    (skip, growing first window); a last stretch shorter than blind + rake_span / 4 is dropped."""
    span = cfg.blind_samples + rake_span
    zs, held, skipped, n_segments = [], [], [], 0
    for run in runs:
        n = len(run.f_xy)
        for a in range(0, n, span):
            b = min(a + span, n)
            if b - a < cfg.blind_samples + max(1, rake_span // 4) and a > 0:
                break
            res = run_trace(run.t_s[a:b], run.f_xy[a:b], cfg, make_engine(cfg.engine))
            z = res.z[np.isfinite(res.z)]
            zs.append(np.abs(z) if two_sided else z)
            held.append(held_statistic(res.stat, min_consecutive))
            n_segments += len(res.predictions)
            if a == 0:
                skipped.append(res.stats["skipped"])
    return zs, held, skipped, n_segments


def _blind_counts(counts: dict) -> dict:
    return {**counts, "start_skip": DetectorConfig(1.0, 1.0, **counts).max_skip}


def choose_mv_star(rows: list[CalibrationRow], rule: str = "tied_slowest") -> CalibrationRow:
    """MV* by the rule (see the module docstring); ties of the paper's rule go to the slower MV."""
    best = min(rows, key=lambda r: (r.rmse, r.mv))
    if rule == "paper" or best.rmse_se is None:
        return best
    tie = max(best.rmse_se, RMSE_TIE_REL * best.rmse)
    return min((r for r in rows if r.rmse <= best.rmse + tie), key=lambda r: r.mv)


def extremal_index(exceed_positions: list[np.ndarray]) -> float:
    """Intervals estimator of the extremal index (Ferro & Segers 2003), pooled over runs: 1 for
    isolated exceedances, 1/(mean cluster size) for clustered ones."""
    gaps = np.concatenate([np.diff(p) for p in exceed_positions if len(p) > 1] or [np.array([])]).astype(float)
    if len(gaps) < 2:
        return 1.0
    if gaps.max() <= 2:
        theta = 2.0 * gaps.sum() ** 2 / (len(gaps) * float(np.sum(gaps * gaps)))
    else:
        theta = 2.0 * (gaps - 1).sum() ** 2 / (len(gaps) * float(np.sum((gaps - 1) * (gaps - 2))))
    return float(min(max(theta, 1.0 / len(gaps)), 1.0))


def cluster_peaks(series: list[np.ndarray], u: float, run: int) -> np.ndarray:
    """Runs declustering: per run, exceedances of u closer than `run` samples are one excursion;
    the largest value of each excursion."""
    peaks: list[float] = []
    for x in series:
        x = np.asarray(x, dtype=float)
        idx = np.flatnonzero(x > u)
        if not len(idx):
            continue
        cut = np.flatnonzero(np.diff(idx) > run) + 1
        for part in np.split(idx, cut):
            peaks.append(float(np.max(x[part[0]:part[-1] + 1])))
    return np.array(peaks)


def _gpd_fit(exc: np.ndarray) -> tuple[float, float]:
    """(sigma, xi) of a generalised Pareto with xi in [0, 0.9] (an exponential where xi < 0)."""
    from scipy.stats import genpareto

    xi, _, sigma = genpareto.fit(exc, floc=0.0)
    if not (math.isfinite(xi) and math.isfinite(sigma) and sigma > 0) or xi < 0:
        xi, sigma = 0.0, float(np.mean(exc))          # exponential tail (MLE)
    return float(sigma), float(min(xi, 0.9))


def _gpd_scale(exc: np.ndarray, xi: float) -> float:
    """MLE of a generalised Pareto scale with the shape xi (>= 0) given."""
    if xi < 1e-9:
        return float(np.mean(exc))
    from scipy.stats import genpareto

    _, _, sigma = genpareto.fit(exc, f0=xi, floc=0.0)
    return float(sigma)


def fit_tail(series: list[np.ndarray], tail_fraction: float = DEFAULT_TAIL_FRACTION,
             run: int = 1) -> dict | None:
    """Peaks-over-threshold model of the pooled series (each array one run, in time order).

    The threshold comes from its excursions: `rate` = excursions above u per sample (runs
    declustering: exceedances closer than `run` samples are one excursion), their peaks generalised
    Pareto (`peak_sigma`, `peak_xi` = xi). Also kept: zeta = P(s > u), the GPD (sigma, xi) of every
    exceedance (the heavy-tail rule reads this xi) and the intervals extremal index theta, which
    files written before the excursion model used. None when there are too few exceedances (< 10)."""
    pooled = np.concatenate([np.asarray(x, dtype=float) for x in series]) if series else np.array([])
    pooled = pooled[np.isfinite(pooled)]
    if len(pooled) == 0:
        return None
    u = float(np.quantile(pooled, 1.0 - tail_fraction))
    exc = pooled[pooled > u] - u
    if len(exc) < 10:
        return None
    sigma, xi = _gpd_fit(exc)
    theta = extremal_index([np.flatnonzero(np.asarray(x) > u) for x in series])
    peaks = cluster_peaks([np.where(np.isfinite(x), x, -np.inf) for x in series], u, run)
    # The peaks share the exceedances' shape (cluster maxima have the marginal tail index): only
    # their scale is fitted, since a shape from a few dozen peaks swings (cat litter MV 0.2, one
    # fill: 20 peaks, xi 0.39, threshold 6.40 against 5.03 with the shape of its 243 exceedances)
    peak_sigma, peak_xi = _gpd_scale(peaks - u, xi), xi
    return {"u": u, "zeta": len(exc) / len(pooled), "sigma": sigma, "xi": xi, "theta": theta,
            "n_exceed": int(len(exc)), "n": int(len(pooled)), "run": int(run),
            "rate": len(peaks) / len(pooled), "peak_sigma": peak_sigma, "peak_xi": peak_xi,
            "n_peaks": int(len(peaks))}


def _gpd_isf(q: float, sigma: float, xi: float) -> float:
    """x - u with P(peak - u > x) = q under the GPD."""
    return sigma * math.log(1.0 / q) if xi < 1e-9 else sigma / xi * (q ** (-xi) - 1.0)


def _gpd_sf(x: float, sigma: float, xi: float) -> float:
    return math.exp(-x / sigma) if xi < 1e-9 else (1.0 + xi * x / sigma) ** (-1.0 / xi)


def evt_threshold(tail: dict, rake_span: int, alpha: float) -> float:
    """x with P(max of s over rake_span samples > x) = alpha under the tail model: excursions above
    x come as a Poisson stream of rate * P(peak > x) per sample."""
    u = tail["u"]
    if "rate" not in tail:          # a file from before the excursion model: per-sample tail and theta
        p = -math.expm1(math.log1p(-alpha) / (tail["theta"] * rake_span))
        if p >= tail["zeta"]:
            return u          # below the fitted tail: rake_span too short for the tail model to matter
        return u + _gpd_isf(p / tail["zeta"], tail["sigma"], tail["xi"])
    q = -math.log1p(-alpha) / (tail["rate"] * rake_span)     # P(an excursion's peak > x)
    if q >= 1.0:
        return u              # fewer excursions above u per rake than alpha allows: u itself
    return u + _gpd_isf(q, tail["peak_sigma"], tail["peak_xi"])


def rake_alarm_probability(tail: dict, threshold: float, scored: int) -> float:
    """P(max of s over `scored` samples > threshold) under the tail model (evt_threshold inverted);
    NaN at or below u, where the model says nothing."""
    u = tail["u"]
    if threshold <= u:
        return float("nan")
    if "rate" not in tail:
        tail_p = tail["zeta"] * _gpd_sf(threshold - u, tail["sigma"], tail["xi"])
        return -math.expm1(tail["theta"] * scored * math.log1p(-tail_p))
    return -math.expm1(-tail["rate"] * scored * _gpd_sf(threshold - u, tail["peak_sigma"], tail["peak_xi"]))


def block_exceedance(series: list[np.ndarray], block: int, threshold: float | None) -> tuple[float | None, int]:
    """Fraction of the non-overlapping `block`-sample blocks (within runs) whose max exceeds
    threshold: the empirical check of the EVT threshold on the calibration data itself."""
    maxima = [float(np.max(x[i:i + block])) for x in series for i in range(0, len(x) - block + 1, block)]
    if not maxima or threshold is None:
        return None, len(maxima)
    return float(np.mean(np.array(maxima) > threshold)), len(maxima)


def bootstrap_rmse_se(zs: list[np.ndarray], block: int, n_boot: int = BOOTSTRAP_SAMPLES,
                      seed: int = 0) -> float | None:
    """Standard error of sqrt(mean z^2) by a non-overlapping block bootstrap (blocks of one refit
    segment, within runs: neighbouring z share a fit and are correlated)."""
    sums, counts = [], []
    for z in zs:
        for i in range(0, len(z), block):
            b = z[i:i + block]
            sums.append(float(b @ b))
            counts.append(len(b))
    if len(sums) < 2:
        return None
    sums, counts = np.array(sums), np.array(counts)
    idx = np.random.default_rng(seed).integers(0, len(sums), size=(n_boot, len(sums)))
    return float(np.std(np.sqrt(sums[idx].sum(axis=1) / counts[idx].sum(axis=1)), ddof=1))


def _skipped(row: CalibrationRow, cal: Calibration) -> str:
    """Median samples skipped by the runs of a row (the data-driven start transient)."""
    if not row.skipped:
        return str(cal.start_skip)
    return f"{int(np.median(row.skipped))}"


def _window_rule(cal: Calibration) -> str:
    if cal.score_path_mm is None:
        return str(cal.score_window)
    where = "" if cal.score_path_xi is None else f" where xi > {cal.score_path_xi:g}"
    return f"{cal.score_window}, {cal.score_path_mm:g} mm of path{where}"


def format_table(cal: Calibration) -> str:
    """Table-2-style text: one line per MV, the chosen MV* marked with '*'."""
    score = "|z|" if cal.two_sided else "z"
    stat = score if cal.score_window == 1 and cal.score_path_mm is None else f"{score}{cal.score_window}"
    if cal.score_path_mm is not None:
        stat = f"med {score}"
    held = f"max {stat} x{cal.min_consecutive}"
    evt = f"EVT a={cal.alpha:g}/{cal.rake_span}"
    lines = [f"GM {cal.material}: CR {cal.cr:g} m, AV {cal.av:g} m, fs {cal.fs:g} Hz, window {cal.train_window}, "
             f"horizon {cal.horizon}, segments of {cal.refit_every}, engine {cal.engine}"
             f"{', trend' if cal.trend else ''}, score window "
             f"{_window_rule(cal)}, "
             f"MV rule {cal.mv_rule}, threshold rule {cal.threshold_rule}",
             f"{'':2}{'MV':>5} {'T_prior':>8} {'T_fit':>8} {'RMSE':>8} {'+-SE':>7} {'max ' + score:>8} {held:>12} "
             f"{evt:>16} {'blocks>':>9} {'segments':>9} {'window':>7} {'skipped':>8} {'median':>6}"]
    for r in cal.rows:
        mark = "*" if r.mv == cal.mv_star else " "
        blocks = f"{r.block_exceed:.2f}/{r.n_blocks}" if r.block_exceed is not None else "-"
        se = f"{r.rmse_se:7.4f}" if r.rmse_se is not None else f"{'-':>7}"
        evt_thr = f"{r.threshold_evt:16.2f}" if r.threshold_evt is not None else f"{'-':>16}"
        lines.append(f"{mark:2}{r.mv:5.2f} {r.t_prior:8.0f} {r.t_fit:8.1f} {r.rmse:8.4f} {se} "
                     f"{r.max_z:8.2f} {r.max_z_sustained:12.2f} {evt_thr} {blocks:>9} {r.n_segments:9d} "
                     f"{r.train_window or cal.train_window:7d} {_skipped(r, cal):>8} "
                     f"{r.score_window or cal.score_window_at(r.mv):6d}")
    lines.append(f"MV* = {cal.mv_star:g}   T* = {cal.t_star:.0f} samples (fitted {cal.t_star_fit:.1f})   "
                 f"threshold = {cal.threshold:.2f}")
    if cal.sizing is not None:
        z = cal.sizing
        lines.append(f"sizing (periods of each rake): window {z['train']:.2f}, horizon {z['horizon']:.2f}, refit "
                     f"{z['refit']:.2f}, skip " + (f"data-driven 1..{z['transient_cap']:g}" if z['transient'] else
                                                    f"{z['skip']:.2f}")
                     + f"; blind at MV* <= {cal.blind_samples(cal.cr, cal.av, cal.mv_star)} samples "
                       f"(start_skip + train_window)")
    return "\n".join(lines)
