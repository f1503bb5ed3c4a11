"""GRAINS online detector core: z-score of each |F_xy| sample against a sliding-window periodic GP.

Pure library (numpy/scipy; sklearn only for the reference engine). The detector service wraps it.

Per sample x at time t (paper text S6):  z = (x - mu(t)) / sigma(t), with mu, sigma the predictive
mean and std of the GP trained on the last `train_window` valid samples (paper: 2000) and evaluated
over the next `horizon` samples (paper: 1000) at fit time. Choices where the paper is silent (the
reasoning and the measurements behind each: docs/detector.md):

* One-sided by default: alarm when z > threshold (jamming raises the drag); `two_sided` uses |z|.
* `min_consecutive` (default 2) scored samples in a row above threshold make an alarm (1 = the
  paper's rule); the calibration's threshold uses the same rule. Training windows are despiked.
* `score_window` m: the statistic is the median of the last m z-scores (1 = the paper's raw z).
* `fit_guard`: a fit much worse than the seasonal (phase-fold) mean is refitted from the prior.
* Start transient: the first `start_skip` valid samples are neither trained on nor scored; with
  `transient_period` the end of the transient is found in the data (at most `transient_cap`).
  Nothing is scored before the first window is trained.
* Growing first window (`first_window` W0 > 0): the first fit comes once W0 samples have trained,
  refits then come every min(refit_every, W0) samples on all trained samples until the window holds
  `train_window`; with the calibration's kernel (`init_hyper`, `optimize=False`) a short window only
  has to fix the level, trend and phase (docs/blind_stretch.md, "Warm start").
* Time, not index: the model uses t_s; predictions are interpolated at the real sample time.
* NaN/inf samples and non-increasing timestamps are skipped and counted.
* Drift: a linear trend term by default (`trend=False` is the paper's periodic + white kernel).
* Refit cadence: a new window every `refit_every` valid samples (default 250); refit_every <= horizon.

Hot path vs refit. `observe(x, t)` is O(1): interpolate the installed prediction, z-score, append
to a ring buffer. Refits are split so a service can run them in a background thread:
    if det.needs_refit(): w = det.take_window();  (thread) p = det.refit(w);  det.install(p)
`update(x, t)` does observe + a synchronous refit, for offline use, benches and tests.
Threading contract: observe/update/needs_refit/take_window/install from one thread; refit from at
most one other thread at a time (it touches only the engine and the window it is given).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from shared.trajectory import period_prior_samples
from services.jamming_detector.engines import (GPEngine, Hyper, HyperBounds, initial_hyper, make_engine,
                                               scan_period_fold)

DEFAULT_TRAIN_WINDOW = 2000
DEFAULT_HORIZON = 1000
DEFAULT_REFIT_EVERY = 250
DEFAULT_MIN_CONSECUTIVE = 2
DEFAULT_SCORE_WINDOW = 1
# Fit-quality guard: a fit whose in-sample residual variance exceeds this multiple of the seasonal
# (phase-fold) baseline's explains much less than a periodic mean would: refit from the prior.
FIT_GUARD_RATIO = 1.5


def default_refit_every(horizon: int) -> int:
    return max(1, min(DEFAULT_REFIT_EVERY, horizon))


# The paper's window, horizon, refit cadence and skip were chosen at MV 0.2 on the CR 0.02 m,
# AV 0.01 m calibration spiral, whose eq. S2 period is 438.6 samples (Table S2: 439).
PAPER_PERIOD_SAMPLES = period_prior_samples(0.02, 0.01, 0.2, 62.5)


@dataclass(frozen=True)
class PeriodSizing:
    """Window, horizon, refit cadence and start skip in periods of a prior T (eq. S2), so the detector
    learns from, predicts over and is blind for the same number of revolutions -- the same cm of
    advance (periods x AV) -- at every MV, instead of the paper's sample counts, which are
    4.6 / 2.3 / 1.1 periods only at MV 0.2 (11.4 cm of blind advance at MV 0.4, 20 cm at 0.7 on the
    calibration spiral). The GP learns a periodic mean, repeated once per revolution. The calibration
    sizes the window with its own spiral's period at each MV and an online rake reuses those sample
    counts (calibration.Calibration.detector_config: the z statistics also depend on the samples a
    window holds), while the transient rule uses the rake's own period. Defaults = the paper's counts at MV 0.2 (CR 0.02, AV 0.01). `transient`:
    the skip ends where the one-period mean stops falling (core module docstring): at least one
    period (the first of the two compared), at most `transient_cap` periods; otherwise a fixed
    `skip` periods (1.14: the paper's 500 samples at MV 0.2). Floors keep a fit
    well posed at fast rakes (few samples per period); ceilings bound the cost of slow ones."""
    train: float = DEFAULT_TRAIN_WINDOW / PAPER_PERIOD_SAMPLES      # 4.56
    horizon: float = DEFAULT_HORIZON / PAPER_PERIOD_SAMPLES         # 2.28
    refit: float = DEFAULT_REFIT_EVERY / PAPER_PERIOD_SAMPLES       # 0.57
    skip: float = 0.25 * DEFAULT_TRAIN_WINDOW / PAPER_PERIOD_SAMPLES  # 1.14 (fixed skip)
    transient: bool = True
    transient_cap: float = 5.0
    min_train: int = 256
    max_train: int = 4000
    min_horizon: int = 64

    def __post_init__(self):
        for name in ("train", "horizon", "refit", "skip", "transient_cap"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"sizing {name} must be a positive number of periods, got {v!r}")
        if not (isinstance(self.min_train, int) and 10 <= self.min_train <= self.max_train):
            raise ValueError("sizing needs integers 10 <= min_train <= max_train")
        if not (isinstance(self.min_horizon, int) and self.min_horizon >= 1):
            raise ValueError("sizing min_horizon must be an integer >= 1")

    def samples(self, period_samples: float) -> dict:
        """DetectorConfig sample counts for a rake whose prior period is `period_samples`
        (the paper's 2000 / 1000 / 250 at MV 0.2 on the calibration spiral)."""
        if not period_samples > 0:
            raise ValueError("period must be positive")
        window = int(min(max(round(self.train * period_samples), self.min_train), self.max_train))
        horizon = int(max(round(self.horizon * period_samples), self.min_horizon))
        refit = int(min(max(round(self.refit * period_samples), 1), horizon))
        p = int(round(period_samples))
        if self.transient:
            # No fixed skip: the rule compares the first two periods already, so at least one is skipped.
            p = min(p, window)
            return dict(train_window=window, horizon=horizon, refit_every=refit, start_skip=0,
                        transient_period=p, transient_cap=int(round(self.transient_cap * period_samples)))
        return dict(train_window=window, horizon=horizon, refit_every=refit,
                    start_skip=int(round(self.skip * period_samples)), transient_period=0, transient_cap=None)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PeriodSizing":
        return cls(**d)


@dataclass(frozen=True)
class DetectorConfig:
    threshold: float
    period_prior_s: float                 # eq. S2 prior of the current rake, in seconds
    fs: float = 62.5                      # nominal rate: sample times when none are given
    train_window: int = DEFAULT_TRAIN_WINDOW
    horizon: int = DEFAULT_HORIZON
    refit_every: int = DEFAULT_REFIT_EVERY
    start_skip: int | None = None         # None -> train_window // 4
    min_consecutive: int = DEFAULT_MIN_CONSECUTIVE
    two_sided: bool = False
    period_tolerance: float = 0.3         # fitted period within +-30 % of the prior
    optimize: bool = True                 # False: use init_hyper as is (tests, engine comparisons)
    init_hyper: Hyper | None = None       # cold-start hyper (None: estimated from the first window)
    despike_k: float | None = 6.0         # glitch threshold for training windows (noise sigmas), None: off
    trend: bool = True                    # linear-trend term for slow drift of the force level
    engine: str = "fast"
    score_window: int = DEFAULT_SCORE_WINDOW   # m: score the median of the last m z (1: raw z, the paper)
    fit_guard: bool = True                # refit from the prior when a fit explains less than a fold
    transient_period: int = 0             # P: data-driven end of the start transient (0: fixed start_skip)
    transient_cap: int | None = None      # most samples skipped with P > 0 (None: start_skip + 4 P)
    first_window: int = 0                 # W0: first fit after W0 trained samples, window growing (0: train_window)

    def __post_init__(self):
        if self.train_window < 10:
            raise ValueError(f"train_window must be >= 10 samples, got {self.train_window}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 sample, got {self.horizon}")
        if not 1 <= self.refit_every <= self.horizon:
            raise ValueError(f"refit_every must be in 1..horizon ({self.horizon}), got {self.refit_every}")
        if self.min_consecutive < 1:
            raise ValueError("min_consecutive must be >= 1")
        if self.score_window < 1:
            raise ValueError("score_window must be >= 1")
        if not (self.period_prior_s > 0 and self.fs > 0):
            raise ValueError("period prior and fs must be positive")
        if self.start_skip is not None and self.start_skip < 0:
            raise ValueError("start_skip must be >= 0")
        if not self.optimize and self.init_hyper is None:
            raise ValueError("optimize=False needs init_hyper")
        if self.transient_period < 0 or (self.transient_period and self.transient_period > self.train_window):
            raise ValueError("transient_period must be in 0..train_window")
        if self.transient_cap is not None and self.transient_cap < self.skip:
            raise ValueError("transient_cap must be >= start_skip")
        if self.first_window and not 10 <= self.first_window <= self.train_window:
            raise ValueError(f"first_window must be 0 or in 10..train_window ({self.train_window})")

    @property
    def skip(self) -> int:
        return self.train_window // 4 if self.start_skip is None else self.start_skip

    @property
    def max_skip(self) -> int:
        """Most valid samples skipped before training (== skip without the data-driven rule)."""
        if not self.transient_period:
            return self.skip
        return self.transient_cap if self.transient_cap is not None else self.skip + 4 * self.transient_period

    @property
    def first_fit(self) -> int:
        """Trained samples before the first fit (first_window, or the full window)."""
        return self.first_window or self.train_window

    @property
    def blind_samples(self) -> int:
        """Most valid samples of a rake before its first scored sample (skip at its cap + first fit)."""
        return self.max_skip + self.first_fit

    @property
    def min_samples(self) -> int:
        """Valid samples a trace needs for at least one scored sample."""
        return self.skip + self.first_fit + 1

    @classmethod
    def for_rake(cls, threshold: float, cr: float, av: float, mv: float, fs: float = 62.5, **kw) -> "DetectorConfig":
        from shared.trajectory import period_prior_samples

        return cls(threshold=threshold, period_prior_s=period_prior_samples(cr, av, mv, fs) / fs, fs=fs, **kw)


@dataclass(frozen=True, slots=True)
class Decision:
    index: int          # sample number in the rake (every sample counts, NaN included)
    t_s: float
    x: float
    z: float            # NaN when not scored
    mu: float
    sigma: float
    alarm: bool
    threshold: float
    trained: bool       # a prediction covered this sample and it was scored
    score: float = math.nan   # the detection statistic compared with the threshold (== z when score_window 1)


@dataclass(frozen=True)
class TrainingWindow:
    t: np.ndarray
    y: np.ndarray
    end_seq: int               # number of training samples appended when the window was taken
    init_hyper: Hyper | None   # warm start (previous fit), None on the first window


@dataclass(frozen=True)
class Prediction:
    t_last_train: float
    dt: float
    mu: np.ndarray             # at t_last_train + dt * (1..horizon + slack)
    sigma: np.ndarray
    hyper: Hyper
    end_seq: int
    fit_s: float
    predict_s: float
    optimized: bool            # False: optimisation failed or was off, hyper kept
    lml: float = float("nan")

    def at(self, t: float) -> tuple[float, float] | None:
        """(mu, sigma) at time t, or None when t is beyond the horizon."""
        u = (t - self.t_last_train) / self.dt - 1.0
        n = len(self.mu)
        if u > n - 0.5:
            return None
        if u <= 0.0:
            return float(self.mu[0]), float(self.sigma[0])
        i = int(u)
        if i >= n - 1:
            return float(self.mu[-1]), float(self.sigma[-1])
        f = u - i
        return (float(self.mu[i] + f * (self.mu[i + 1] - self.mu[i])),
                float(self.sigma[i] + f * (self.sigma[i + 1] - self.sigma[i])))


def despike(y: np.ndarray, k: float = 6.0) -> np.ndarray:
    """Remove single-sample glitches: a sample further than k noise sigmas from the mean of its two
    neighbours, and further than both neighbours are from theirs (a spike of height h gives h at
    itself, h/2 beside it), is replaced by that mean. The linear interpolation only misses the
    pattern by half its curvature per sample^2, so the peaks of the periodic pattern survive, where
    a running median would clip them; sigma is the robust spread (MAD) of the same residual."""
    y = np.asarray(y, dtype=float)
    if len(y) < 5:
        return y
    resid = y[1:-1] - 0.5 * (y[:-2] + y[2:])
    scale = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    if not scale > 0:
        return y
    a = np.abs(resid)
    spike = np.zeros(len(y), dtype=bool)
    spike[2:-2] = (a[1:-1] > k * scale) & (a[1:-1] > a[:-2]) & (a[1:-1] > a[2:])
    if not spike.any():
        return y
    out = y.copy()
    idx = np.flatnonzero(spike)
    out[idx] = 0.5 * (y[idx - 1] + y[idx + 1])
    return out


class Detector:
    """Sliding-window GP z-score detector for one rake (make a new one, or `reset()`, per rake)."""

    def __init__(self, config: DetectorConfig, engine: GPEngine | None = None):
        self.config = config
        self.engine = engine if engine is not None else make_engine(config.engine)
        self.reset()

    def reset(self) -> None:
        n = self.config.train_window
        self._buf_t = np.empty(n)
        self._buf_y = np.empty(n)
        self._pos = 0
        self._filled = 0
        self._seq = 0                      # samples appended to the training buffer
        self._index = 0                    # samples seen
        self._n_valid = 0
        self._last_t = -math.inf
        self._taken_seq: int | None = None
        self._in_flight = False
        self._run = 0
        self._recent_z: list[float] = []   # the last score_window z-scores
        self._training = False             # the start transient is over: valid samples train
        self._pre_t: list[float] = []      # skipped samples kept for the transient rule
        self._pre_y: list[float] = []
        self._pre_cum: list[float] = [0.0]
        self._level_tol = 0.0
        self.skipped: int | None = None    # valid samples skipped before training (None: still in it)
        self.prediction: Prediction | None = None
        self.hyper: Hyper | None = None
        self.first_alarm: Decision | None = None
        self.n_invalid = 0                 # NaN/inf samples or timestamps
        self.n_out_of_order = 0            # timestamps not after the previous valid one
        self.n_unscored = 0                # valid samples after the first fit with no prediction covering them
        self.n_refits = 0
        self.n_fit_failures = 0
        self.n_cold_refits = 0             # fits the guard sent back to the prior

    # -- hot path -----------------------------------------------------------------------------------
    def observe(self, x: float, t: float | None = None) -> Decision:
        cfg = self.config
        idx = self._index
        self._index += 1
        if t is None:
            t = idx / cfg.fs
        x = float(x)
        t = float(t)
        if not (math.isfinite(x) and math.isfinite(t)):
            self.n_invalid += 1
            return Decision(idx, t, x, math.nan, math.nan, math.nan, False, cfg.threshold, False)
        if t <= self._last_t:
            self.n_out_of_order += 1
            return Decision(idx, t, x, math.nan, math.nan, math.nan, False, cfg.threshold, False)
        self._last_t = t
        self._n_valid += 1
        z = mu = sigma = score = math.nan
        alarm = trained = False
        pred = self.prediction
        if pred is not None:
            ms = pred.at(t)
            if ms is None:
                self.n_unscored += 1
                self._run = 0
                self._recent_z.clear()
            else:
                mu, sigma = ms
                z = (x - mu) / sigma
                trained = True
                score = self._score(z)
                if math.isfinite(score):
                    stat = abs(score) if cfg.two_sided else score
                    self._run = self._run + 1 if stat > cfg.threshold else 0
                    alarm = self._run >= cfg.min_consecutive
        if self._training:
            self._append(t, x)
        elif self._n_valid > cfg.skip:
            self._end_of_transient(t, x)
        d = Decision(idx, t, x, z, mu, sigma, alarm, cfg.threshold, trained, score)
        if alarm and self.first_alarm is None:
            self.first_alarm = d
        return d

    def _append(self, t: float, x: float) -> None:
        n = self.config.train_window
        self._buf_t[self._pos] = t
        self._buf_y[self._pos] = x
        self._pos = (self._pos + 1) % n
        self._filled = min(self._filled + 1, n)
        self._seq += 1

    def _end_of_transient(self, t: float, x: float) -> None:
        """Called for each valid sample after start_skip until training begins (see the module
        docstring): fixed skip, or the first period whose mean no longer falls, or the cap."""
        cfg = self.config
        p = cfg.transient_period
        if not p:
            self._training, self.skipped = True, cfg.skip
            self._append(t, x)
            return
        self._pre_t.append(t)
        self._pre_y.append(x)
        c = self._pre_cum
        c.append(c[-1] + x)
        k = len(self._pre_y)             # samples held since start_skip
        if k == 2 * p:
            self._level_tol = self._level_tolerance(p)
        level_flat = k >= 2 * p and (c[k] - c[k - p]) - (c[k - p] - c[k - 2 * p]) >= -self._level_tol * p
        if level_flat or cfg.skip + k >= self.config.max_skip + p:
            start = k - p                # the last period (flat, or the cap reached) trains
            self.skipped = cfg.skip + start
            self._training = True
            for i in range(start, k):
                self._append(self._pre_t[i], self._pre_y[i])
            self._pre_t, self._pre_y, self._pre_cum = [], [], [0.0]

    def _level_tolerance(self, p: int) -> float:
        """Two standard errors of the difference of two p-sample means under the white measurement
        noise (its sigma from the robust spread of second differences, which the smooth periodic
        pattern barely enters): a smaller fall of the level is not distinguishable from none."""
        d2 = np.diff(np.asarray(self._pre_y), 2)
        sigma = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
        return 2.0 * sigma * math.sqrt(2.0 / p)

    def _score(self, z: float) -> float:
        """Median of the last m z-scores (m = score_window; NaN until m are scored in a row).

        Jamming is a sustained, growing excess; a grain collision is one or two impulsive samples
        (soybean: single samples at z 10-90 on object-free rakes). The median ignores up to
        (m-1)//2 such samples in its window, however large, while a mean of m lets a 90-sigma spike
        through at 90/m; a sustained excess passes the median within (m+1)//2 samples."""
        m = self.config.score_window
        if m == 1:
            return z
        buf = self._recent_z
        buf.append(z)
        if len(buf) > m:
            del buf[0]
        if len(buf) < m:
            return math.nan
        if any(v != v for v in buf):             # a NaN: numpy's answer (NaN), sorted() has none
            return float(np.median(buf))
        # sorted() on a handful of floats is ~50x cheaper than np.median per sample, same value
        # (the mean of the middle two for even m)
        s = sorted(buf)
        h = m // 2
        return s[h] if m % 2 else 0.5 * (s[h - 1] + s[h])

    def update(self, x: float, t: float | None = None) -> Decision:
        """observe + synchronous refit when due (offline / bench / tests)."""
        d = self.observe(x, t)
        if self.needs_refit():
            self.install(self.refit(self.take_window()))
        return d

    # -- refit (split API) ----------------------------------------------------------------------------
    def needs_refit(self) -> bool:
        cfg = self.config
        if self._in_flight or self._filled < cfg.first_fit:
            return False
        # a growing window is refitted at least every W0 samples: its early fits rest on few samples
        every = cfg.refit_every if self._filled >= cfg.train_window else min(cfg.refit_every, cfg.first_fit)
        return self._taken_seq is None or self._seq - self._taken_seq >= every

    def take_window(self) -> TrainingWindow:
        """Snapshot of the training buffer (oldest first); marks a refit in flight until install()."""
        if self._filled < self.config.first_fit:
            raise RuntimeError("training window not full yet")
        if self._filled < self.config.train_window:       # not wrapped yet: the buffer's head, in order
            t, y = self._buf_t[:self._filled].copy(), self._buf_y[:self._filled].copy()
        else:
            p = self._pos
            t = np.concatenate([self._buf_t[p:], self._buf_t[:p]])
            y = np.concatenate([self._buf_y[p:], self._buf_y[:p]])
        self._taken_seq = self._seq
        self._in_flight = True
        return TrainingWindow(t, y, self._seq, self.hyper)

    def refit(self, window: TrainingWindow) -> Prediction | None:
        """Fit the engine on the window and tabulate the next `horizon` samples. Never raises for
        bad data: falls back to the previous hyper without optimisation, then gives None."""
        cfg = self.config
        t0 = time.perf_counter()
        y = despike(window.y, cfg.despike_k) if cfg.despike_k else window.y
        dts = np.diff(window.t)
        dt = float(np.median(dts)) if len(dts) else 1.0 / cfg.fs
        if not (math.isfinite(dt) and dt > 0):
            dt = 1.0 / cfg.fs
        bounds = HyperBounds.for_window(y, cfg.period_prior_s, cfg.period_tolerance)
        cold = window.init_hyper is None
        if not cold:
            init = window.init_hyper
        elif cfg.init_hyper is not None:
            init = cfg.init_hyper
        else:
            init = initial_hyper(y, cfg.period_prior_s, bounds, window.t)
        trend_var = 0.0
        if cfg.trend:
            # Prior slope: one window std over half a window (a drift the data can confirm or not);
            # a growing window keeps the full window's span, so one revolution cannot fit a steep trend.
            span = float(window.t[-1] - window.t[0])
            if len(window.t) < cfg.train_window:
                span = max(span, (cfg.train_window - 1) * dt)
            half = max(0.5 * span, 1e-6)
            trend_var = max(float(np.var(y)), 1e-12) / half ** 2
        init = replace(init, trend_var=trend_var)
        optimized = cfg.optimize
        try:
            hyper = self.engine.fit(window.t, y, init, bounds=bounds, optimize=cfg.optimize, scan_period=cold)
            optimized = cfg.optimize and getattr(self.engine, "optimizer_ok_", True)
            if cfg.optimize and cfg.fit_guard and not self._fit_is_sane(window.t, y, bounds):
                hyper, optimized = self._refit_from_prior(window.t, y, bounds, trend_var, hyper, optimized)
        except Exception:
            self.n_fit_failures += 1
            optimized = False
            try:
                hyper = self.engine.fit(window.t, y, init, optimize=False)
            except Exception:
                return None
        t1 = time.perf_counter()
        # A little past the horizon, so NaN dropouts and clock jitter do not leave the last
        # samples of a horizon unscored when the refit cadence equals the horizon.
        grid = window.t[-1] + dt * np.arange(1, cfg.horizon + max(2, cfg.horizon // 10) + 1)
        try:
            mu, sigma = self.engine.predict(grid)
        except Exception:
            self.n_fit_failures += 1
            return None
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sigma))):
            self.n_fit_failures += 1
            return None
        sigma = np.maximum(sigma, 1e-9)
        return Prediction(float(window.t[-1]), dt, mu, sigma, hyper, window.end_seq, t1 - t0,
                          time.perf_counter() - t1, optimized, float(getattr(self.engine, "lml_", math.nan)))

    def _fit_is_sane(self, t: np.ndarray, y: np.ndarray, bounds: HyperBounds) -> bool:
        """The fitted GP mean explains the window at least about as well as the seasonal mean of
        the best period in the band (phase fold, a model-free periodic baseline). A GP much worse
        than that sits in a bad optimum: a flat mean with the pattern absorbed by the noise term,
        a too-long length scale, or a wrong period mode carried over by a warm start."""
        mean_fn = getattr(self.engine, "predict_mean", None)
        mu = mean_fn(t) if mean_fn is not None else self.engine.predict(t)[0]
        resid = float(np.mean((y - mu) ** 2))
        _, baseline = scan_period_fold(t, y, *bounds.period_s)
        return not resid > FIT_GUARD_RATIO * baseline

    def _refit_from_prior(self, t, y, bounds, trend_var: float, fitted: Hyper, fitted_ok: bool):
        """Cold fit (period scan from the prior band); the better of the two by marginal likelihood
        (same data, same model family) is kept, and the engine left in that state."""
        self.n_cold_refits += 1
        lml_fitted = float(getattr(self.engine, "lml_", math.nan))
        init = replace(initial_hyper(y, self.config.period_prior_s, bounds, t), trend_var=trend_var)
        cold = self.engine.fit(t, y, init, bounds=bounds, optimize=True, scan_period=True)
        cold_ok = getattr(self.engine, "optimizer_ok_", True)
        lml_cold = float(getattr(self.engine, "lml_", math.nan))
        if math.isfinite(lml_fitted) and not lml_cold >= lml_fitted:
            self.engine.fit(t, y, fitted, optimize=False)      # back to the warm fit's posterior
            return fitted, fitted_ok
        return cold, cold_ok

    def install(self, prediction: Prediction | None) -> None:
        """Make a refit's prediction current (None: the refit failed, keep the old one)."""
        self._in_flight = False
        if prediction is None:
            return
        if self.prediction is not None and prediction.end_seq <= self.prediction.end_seq:
            return
        self.prediction = prediction
        self.hyper = prediction.hyper
        self.n_refits += 1

    def stats(self) -> dict:
        return {"samples": self._index, "valid": self._n_valid, "skipped": self.skipped, "invalid": self.n_invalid,
                "out_of_order": self.n_out_of_order, "unscored": self.n_unscored, "refits": self.n_refits,
                "fit_failures": self.n_fit_failures, "cold_refits": self.n_cold_refits,
                "hyper": self.hyper.as_dict() if self.hyper else None}


@dataclass
class TraceResult:
    """Synchronous run of a detector over a whole recorded trace."""
    z: np.ndarray                  # per sample, NaN where not scored
    stat: np.ndarray               # the detection statistic (score, |score| two-sided), NaN where not scored
    alarm_index: int | None
    alarm_t_s: float | None
    max_stat: float                # NaN if nothing was scored
    n_scored: int
    predictions: list[Prediction] = field(default_factory=list)   # the ones that scored samples
    stats: dict = field(default_factory=dict)


def run_trace(t_s, x, config: DetectorConfig, engine: GPEngine | None = None) -> TraceResult:
    """Feed a recorded trace through a fresh detector (synchronous refits), whole trace scored."""
    t_s = np.asarray(t_s, dtype=float)
    x = np.asarray(x, dtype=float)
    if t_s.shape != x.shape:
        raise ValueError("t_s and x must have the same length")
    det = Detector(config, engine)
    z = np.full(len(x), np.nan)
    score = np.full(len(x), np.nan)
    preds: list[Prediction] = []
    for i in range(len(x)):
        d = det.observe(x[i], t_s[i])
        z[i] = d.z
        score[i] = d.score
        if d.trained and (not preds or preds[-1] is not det.prediction):
            preds.append(det.prediction)
        if det.needs_refit():
            det.install(det.refit(det.take_window()))
    stat = np.abs(score) if config.two_sided else score
    scored = np.isfinite(stat)
    fa = det.first_alarm
    return TraceResult(z=z, stat=stat, alarm_index=fa.index if fa else None, alarm_t_s=fa.t_s if fa else None,
                       max_stat=float(np.max(stat[scored])) if scored.any() else math.nan,
                       n_scored=int(scored.sum()), predictions=preds, stats=det.stats())


def held_statistic(stat: np.ndarray, run: int) -> np.ndarray:
    """The statistic an alarm rule with `run` consecutive exceedances compares with the threshold:
    the running minimum of `run` scored values (scored values only, in order; run = 1: itself)."""
    s = np.asarray(stat, dtype=float)
    s = s[np.isfinite(s)]
    if run <= 1 or len(s) < run:
        return s if run <= 1 else s[:0]
    from numpy.lib.stride_tricks import sliding_window_view

    return np.min(sliding_window_view(s, run), axis=1)


def sustained_max(stat: np.ndarray, run: int) -> float:
    """Largest value exceeded by `run` consecutive scored samples (NaNs dropped): the threshold
    below which a detector with min_consecutive=run would have alarmed (NaN: fewer samples)."""
    held = held_statistic(stat, run)
    return float(np.max(held)) if len(held) else math.nan


def with_overrides(config: DetectorConfig, **kw) -> DetectorConfig:
    """A copy of config with the non-None keyword values replaced."""
    return replace(config, **{k: v for k, v in kw.items() if v is not None})
