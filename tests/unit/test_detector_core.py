"""Detector core: alarms on jamming ramps only, never before the first window or on the start
transient; robust to NaN, spikes, jitter and dropped samples; split refit API."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.jamming_detector.core import Detector, DetectorConfig, despike, run_trace, sustained_max
from services.jamming_detector.engines import FourierPeriodicEngine
from services.jamming_detector.synthetic import synthetic_trace

FS = 62.5
PERIOD = 44.1          # samples: eq. S2 at CR = AV = 0.005 m, MV 0.5
N, M = 300, 150        # window, horizon
FIRST_SCORED = N // 4 + N


def config(threshold=6.0, **kw) -> DetectorConfig:
    kw = {"train_window": N, "horizon": M, "refit_every": 100, **kw}
    return DetectorConfig(threshold=threshold, period_prior_s=PERIOD / FS, fs=FS, **kw)


def test_for_rake_uses_eq_s2_prior():
    from shared.trajectory import period_prior_samples

    cfg = DetectorConfig.for_rake(4.0, cr=0.005, av=0.005, mv=0.5, train_window=N, horizon=M, refit_every=M)
    assert cfg.period_prior_s == pytest.approx(period_prior_samples(0.005, 0.005, 0.5) / 62.5)
    assert cfg.skip == N // 4 and cfg.min_samples == N // 4 + N + 1


def test_no_alarm_on_clean_periodic_data():
    tr = synthetic_trace(1800, PERIOD, FS, seed=11)
    res = run_trace(tr.t_s, tr.f_xy, config())
    assert res.alarm_index is None
    assert res.n_scored == 1800 - FIRST_SCORED
    z = res.z[np.isfinite(res.z)]
    assert 0.7 < math.sqrt(np.mean(z * z)) < 1.5        # a calibrated GP: z ~ N(0, 1)


def test_alarm_on_injected_jamming_ramp():
    tr = synthetic_trace(1800, PERIOD, FS, seed=12, ramp_start=1300, ramp_gain=0.6)
    res = run_trace(tr.t_s, tr.f_xy, config())
    assert res.alarm_index is not None
    assert 1300 <= res.alarm_index <= 1300 + 2 * FS     # within 2 s of the onset
    assert res.alarm_t_s == pytest.approx(tr.t_s[res.alarm_index])


def test_nothing_scored_or_alarmed_before_the_first_window():
    tr = synthetic_trace(FIRST_SCORED + 50, PERIOD, FS, seed=13)
    x = tr.f_xy.copy()
    x[: FIRST_SCORED] += 50.0                   # would alarm at once if it were scored
    det = Detector(config(threshold=0.5, min_consecutive=1))
    decisions = [det.update(v, t) for v, t in zip(x, tr.t_s)]
    assert not any(d.trained or d.alarm for d in decisions[:FIRST_SCORED])
    assert all(d.trained for d in decisions[FIRST_SCORED:])
    assert det.needs_refit() is False


def test_start_transient_never_alarms():
    # Static friction at the start: +8 N decaying over ~60 samples (paper Fig. 4-A/B).
    tr = synthetic_trace(1500, PERIOD, FS, seed=14, transient=8.0, transient_tau=30)
    res = run_trace(tr.t_s, tr.f_xy, config(threshold=6.0))
    assert res.alarm_index is None
    assert np.all(np.isnan(res.z[:FIRST_SCORED]))


def test_nan_samples_are_skipped_and_counted():
    tr = synthetic_trace(1500, PERIOD, FS, seed=15, nan_count=40)
    t = tr.t_s.copy()
    t[[500, 900]] = np.nan
    res = run_trace(t, tr.f_xy, config())
    assert res.stats["invalid"] == 42
    assert res.alarm_index is None
    assert np.isnan(res.z[500]) and np.isnan(res.z[900])
    assert res.stats["unscored"] == 0             # dropouts do not run a horizon out


def test_single_sample_spikes_need_consecutive_exceedances():
    tr = synthetic_trace(1500, PERIOD, FS, seed=16, spikes=6, spike_height=3.0)
    assert run_trace(tr.t_s, tr.f_xy, config(min_consecutive=2)).alarm_index is None
    assert run_trace(tr.t_s, tr.f_xy, config(min_consecutive=1)).alarm_index is not None


def test_jittered_and_dropped_samples_use_time_not_index():
    tr = synthetic_trace(2200, PERIOD, FS, seed=17, time_jitter=0.15, ramp_start=1700)
    keep = np.random.default_rng(0).random(2200) > 0.05          # 5 % of samples lost
    keep[1700] = True
    t, x = tr.t_s[keep], tr.f_xy[keep]
    res = run_trace(t, x, config())
    onset = int(np.flatnonzero(np.flatnonzero(keep) == 1700)[0])
    assert res.alarm_index is not None and res.alarm_index >= onset
    assert res.alarm_t_s - t[onset] < 2.0
    clean = run_trace(t[:onset], x[:onset], config())
    assert clean.alarm_index is None


def test_drift_is_absorbed_by_the_trend_term():
    tr = synthetic_trace(1800, PERIOD, FS, seed=23, drift_n_per_s=0.03)
    with_trend = run_trace(tr.t_s, tr.f_xy, config())
    without = run_trace(tr.t_s, tr.f_xy, config(trend=False))
    z_with = with_trend.z[np.isfinite(with_trend.z)]
    z_without = without.z[np.isfinite(without.z)]
    assert abs(np.mean(z_with)) < 0.2 < np.mean(z_without)
    assert with_trend.alarm_index is None


def test_out_of_order_timestamps_are_skipped():
    det = Detector(config())
    det.observe(5.0, 1.0)
    d = det.observe(5.0, 0.5)
    assert not d.trained and det.n_out_of_order == 1


def test_force_drop_alarms_only_two_sided():
    tr = synthetic_trace(1500, PERIOD, FS, seed=18, ramp_start=1100, ramp_gain=-0.8)
    assert run_trace(tr.t_s, tr.f_xy, config()).alarm_index is None
    two = run_trace(tr.t_s, tr.f_xy, config(two_sided=True))
    assert two.alarm_index is not None and two.alarm_index >= 1100


def test_split_api_matches_synchronous_update():
    tr = synthetic_trace(1200, PERIOD, FS, seed=19, ramp_start=900)
    sync = Detector(config())
    zs = [sync.update(x, t).z for x, t in zip(tr.f_xy, tr.t_s)]
    split = Detector(config())
    zsplit = []
    for x, t in zip(tr.f_xy, tr.t_s):
        zsplit.append(split.observe(x, t).z)
        if split.needs_refit():
            window = split.take_window()
            assert not split.needs_refit()          # one refit in flight at a time
            split.install(split.refit(window))
    assert np.allclose(zs, zsplit, equal_nan=True)
    assert sync.first_alarm.index == split.first_alarm.index
    assert split.n_refits == sync.n_refits > 1


def test_stale_prediction_is_ignored_and_horizon_expires():
    tr = synthetic_trace(FIRST_SCORED + 3 * M, PERIOD, FS, seed=20)
    det = Detector(config(refit_every=M))
    i = 0
    while not det.needs_refit():
        det.observe(tr.f_xy[i], tr.t_s[i])
        i += 1
    old_window = det.take_window()
    old = det.refit(old_window)
    det.install(old)
    for _ in range(M):
        det.observe(tr.f_xy[i], tr.t_s[i])
        i += 1
    newer = det.refit(det.take_window())
    det.install(newer)
    det.install(det.refit(old_window))             # a late, older result must not replace it
    assert det.prediction is newer
    # No more refits: samples past the horizon (plus its slack) are not scored.
    decisions = [det.observe(tr.f_xy[j], tr.t_s[j]) for j in range(i, i + 2 * M)]
    assert all(d.trained for d in decisions[: M])
    assert not any(d.trained for d in decisions[-M // 2:])
    assert det.n_unscored > 0


class _BrokenEngine(FourierPeriodicEngine):
    def __init__(self, fail_always: bool):
        super().__init__()
        self.fail_always = fail_always

    def fit(self, t, y, init_hyper, *, bounds=None, optimize=True, scan_period=False):
        if optimize or self.fail_always:
            raise np.linalg.LinAlgError("boom")
        return super().fit(t, y, init_hyper, optimize=False)


def test_refit_failures_fall_back_and_never_raise():
    tr = synthetic_trace(900, PERIOD, FS, seed=21)
    res = run_trace(tr.t_s, tr.f_xy, config(), _BrokenEngine(fail_always=False))
    assert res.n_scored > 0 and res.stats["fit_failures"] > 0
    assert all(not p.optimized for p in res.predictions)
    res = run_trace(tr.t_s, tr.f_xy, config(), _BrokenEngine(fail_always=True))
    assert res.n_scored == 0 and res.alarm_index is None


def test_despike_removes_glitches_but_keeps_the_pattern():
    tr = synthetic_trace(600, PERIOD, FS, seed=22, noise=0.02)
    y = tr.f_xy.copy()
    y[[100, 333]] += 5.0
    clean = despike(y)
    assert abs(clean[100] - tr.clean[100]) < 0.3 and abs(clean[333] - tr.clean[333]) < 0.3
    others = np.setdiff1d(np.arange(600), [100, 333])
    assert np.max(np.abs(clean[others] - y[others])) < 0.1


def test_sustained_max():
    s = np.array([1.0, 5.0, 2.0, 4.0, 4.5, np.nan, 3.0])
    assert sustained_max(s, 1) == 5.0
    assert sustained_max(s, 2) == 4.0
    assert sustained_max(s, 3) == 3.0        # NaN dropped: min(4.0, 4.5, 3.0)


def test_config_validation():
    with pytest.raises(ValueError):
        config(refit_every=M + 1)
    with pytest.raises(ValueError):
        config(optimize=False)


def test_median_score_ignores_impulsive_spikes_but_not_a_ramp():
    # Grain collisions: isolated samples far above the pattern (soybean: z 10-90).
    tr = synthetic_trace(1800, PERIOD, FS, seed=21)
    x = tr.f_xy.copy()
    x[[700, 701, 1000, 1400]] += 5.0                      # ~60 noise sigmas, one pair
    raw = run_trace(tr.t_s, x, config(threshold=6.0, min_consecutive=1))
    med = run_trace(tr.t_s, x, config(threshold=6.0, min_consecutive=1, score_window=5))
    assert raw.alarm_index == 700
    assert med.alarm_index is None
    scored = np.isfinite(med.stat)
    assert np.all(med.stat[scored] <= np.nanmax(raw.stat))
    ramp = synthetic_trace(1800, PERIOD, FS, seed=12, ramp_start=1300, ramp_gain=0.6)
    a_raw = run_trace(ramp.t_s, ramp.f_xy, config(min_consecutive=1)).alarm_index
    a_med = run_trace(ramp.t_s, ramp.f_xy, config(min_consecutive=1, score_window=5)).alarm_index
    # same threshold: the median waits for the ramp itself (not its noise) to cross, < 0.5 s later
    assert a_raw is not None and a_med is not None and 0 <= a_med - a_raw <= 30


@pytest.mark.parametrize("m", [3, 4, 5, 17])
def test_median_score_is_numpys_median_of_the_last_m(m):
    # the hot path's median is hand-rolled; it must be np.median's value, NaN included
    rng = np.random.default_rng(m)
    det = Detector(config(score_window=m))
    z = list(rng.standard_normal(400) * rng.uniform(0.1, 50.0, 400))
    z[200] = math.nan
    for i, v in enumerate(z):
        got = det._score(v)
        if i + 1 < m:
            assert math.isnan(got)
        else:
            want = float(np.median(z[i + 1 - m:i + 1]))
            assert got == want or (math.isnan(got) and math.isnan(want))


def test_fit_guard_refits_a_bad_warm_start_from_the_prior():
    from services.jamming_detector.core import TrainingWindow
    from services.jamming_detector.engines import Hyper

    tr = synthetic_trace(N, PERIOD, FS, seed=22)
    # A warm start in the wrong period mode with the pattern in the noise term (a flat mean).
    bad = Hyper(signal_var=1e-4, length_scale=5.0, period_s=PERIOD * 1.2 / FS, noise_var=0.5, const_var=0.1)
    for guard, fixed in ((False, False), (True, True)):
        det = Detector(config(fit_guard=guard))
        pred = det.refit(TrainingWindow(tr.t_s, tr.f_xy, N, bad))
        good_period = abs(pred.hyper.period_s * FS / (PERIOD * 0.99) - 1) < 0.02
        assert good_period == fixed
        assert det.n_cold_refits == int(guard)


def test_period_sizing_is_the_papers_counts_at_mv_02_and_the_same_periods_at_every_mv():
    from services.jamming_detector.core import PAPER_PERIOD_SAMPLES, PeriodSizing
    from shared.trajectory import period_prior_samples

    fixed = PeriodSizing(transient=False)
    assert fixed.samples(PAPER_PERIOD_SAMPLES) == dict(train_window=2000, horizon=1000, refit_every=250,
                                                       start_skip=500, transient_period=0, transient_cap=None)
    for mv in (0.3, 0.5, 0.7):
        t = period_prior_samples(0.02, 0.01, mv)
        n = PeriodSizing().samples(t)
        assert n["train_window"] / t == pytest.approx(2000 / PAPER_PERIOD_SAMPLES, rel=0.01)
        assert n["horizon"] / t == pytest.approx(1000 / PAPER_PERIOD_SAMPLES, rel=0.01)
        assert n["transient_period"] == round(t) and n["start_skip"] == 0
    tiny = PeriodSizing().samples(20.0)                   # floors keep a fast rake's fit well posed
    assert tiny["train_window"] == 256 and tiny["horizon"] == 64
    with pytest.raises(ValueError):
        PeriodSizing(train=0.0)


@pytest.mark.parametrize("tau_periods", [0.5, 1.5])
def test_data_driven_skip_waits_for_the_level_to_stop_falling(tau_periods):
    # A transient decaying with advance (tau in periods of the rake) and one decaying in time give
    # the detector the same kind of data: it only looks at the per-period mean level.
    p = round(PERIOD)
    cfg = config(start_skip=p, transient_period=p, transient_cap=12 * p)
    tr = synthetic_trace(1800, PERIOD, FS, seed=21, transient=3.0, transient_tau=int(tau_periods * PERIOD))
    res = run_trace(tr.t_s, tr.f_xy, cfg)
    skipped = res.stats["skipped"]
    left = 3.0 * math.exp(-skipped / (tau_periods * PERIOD))
    assert p <= skipped < 12 * p
    assert left < 0.1                                     # the excess left is near the noise (0.08 N)
    assert res.alarm_index is None and np.all(np.isnan(res.z[: skipped + N]))
    flat = run_trace(tr.t_s, synthetic_trace(1800, PERIOD, FS, seed=21).f_xy, cfg)
    assert flat.stats["skipped"] < skipped and flat.stats["skipped"] <= 2 * p
    capped = run_trace(tr.t_s, tr.f_xy, config(start_skip=p, transient_period=p, transient_cap=p + 5))
    assert capped.stats["skipped"] == p + 5 if skipped > p + 5 else capped.stats["skipped"] == skipped


def test_fixed_skip_is_reported_like_the_data_driven_one():
    tr = synthetic_trace(900, PERIOD, FS, seed=22)
    assert run_trace(tr.t_s, tr.f_xy, config()).stats["skipped"] == N // 4


def test_growing_first_window_scores_after_w0_with_a_fixed_kernel():
    from services.jamming_detector.engines import Hyper

    w0 = int(round(PERIOD))
    tr = synthetic_trace(1800, PERIOD, FS, seed=5)
    # the kernel a calibration fitted (here: a full-window fit of another seed of the same pattern)
    ref = run_trace(*(lambda r: (r.t_s, r.f_xy))(synthetic_trace(1800, PERIOD, FS, seed=6)), config())
    kernel = ref.predictions[-1].hyper
    cfg = config(start_skip=w0, first_window=w0, optimize=False, init_hyper=kernel)
    assert (cfg.first_fit, cfg.blind_samples, cfg.min_samples) == (w0, 2 * w0, 2 * w0 + 1)
    det = Detector(cfg)
    sizes, first_scored = [], None
    for i in range(len(tr.f_xy)):
        d = det.observe(tr.f_xy[i], tr.t_s[i])
        if d.trained and first_scored is None:
            first_scored = i
        if det.needs_refit():
            w = det.take_window()
            sizes.append(len(w.y))
            assert np.all(np.diff(w.t) > 0)              # oldest first, in order while growing
            det.install(det.refit(w))
    assert first_scored == 2 * w0                         # the third revolution
    assert sizes[0] == w0 and sizes[-1] == N
    grow = [s for s in sizes if s < N]
    assert np.all(np.diff(grow) == w0)                    # refitted every W0 samples while growing
    assert det.hyper.period_s == kernel.period_s and det.hyper.noise_var == kernel.noise_var   # kernel fixed
    res = run_trace(tr.t_s, tr.f_xy, cfg)
    z = res.z[np.isfinite(res.z)]
    assert res.alarm_index is None and res.n_scored == 1800 - 2 * w0
    assert 0.7 < math.sqrt(np.mean(z * z)) < 1.5
    ramp = synthetic_trace(1000, PERIOD, FS, seed=5, ramp_start=300, ramp_gain=1.0)
    assert run_trace(ramp.t_s, ramp.f_xy, cfg).alarm_index >= 300
    with pytest.raises(ValueError, match="first_window"):
        config(first_window=5)
    with pytest.raises(ValueError, match="first_window"):
        config(first_window=N + 1)
