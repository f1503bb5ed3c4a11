"""Offline calibration (Table 2): per-MV RMSE of z-scores and its bootstrap error, MV* (paper argmin
or one-SE tie rule), threshold (paper max z, or the EVT quantile of the per-rake maximum)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from services.jamming_detector.calibration import (Calibration, CalibrationRow, CalibrationRun, block_exceedance,
                                                   calibrate, choose_mv_star, cluster_peaks, evt_threshold, extremal_index,
                                                   fit_tail, format_table, path_score_window,
                                                   rake_alarm_probability)
from services.jamming_detector.core import run_trace
from services.jamming_detector.synthetic import synthetic_trace
from shared.trajectory import period_prior_samples

CR = AV = 0.005            # short periods (31..110 samples) so 300-sample windows hold several
MVS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
CLEAN_MV = 0.4
N, M = 300, 150
LENGTH = N // 4 + N + 4 * M


def object_free_run(mv: float, seed: int, clean: bool) -> CalibrationRun:
    tr = synthetic_trace(LENGTH, period_prior_samples(CR, AV, mv), seed=seed, noise=0.08)
    f = tr.f_xy
    if not clean:
        # A drag pattern that keeps changing (fig. S3 randomness): the amplitude jumps every 130
        # samples, so a window never quite predicts the next segment.
        rng = np.random.default_rng(seed + 100)
        gain = rng.uniform(0.5, 1.5, LENGTH // 130 + 1)[np.arange(LENGTH) // 130]
        f = f + (gain - 1.0) * (tr.clean - 5.0)
    return CalibrationRun(mv=mv, t_s=tr.t_s, f_xy=f, source=f"synthetic-{mv}")


@pytest.fixture(scope="module")
def runs():
    return [object_free_run(mv, seed=i, clean=(mv == CLEAN_MV)) for i, mv in enumerate(MVS)]


@pytest.fixture(scope="module")
def cal(runs):
    return calibrate(runs, CR, AV, train_window=N, horizon=M, material="synthetic sand")


def test_calibration_picks_the_cleanest_mv(cal):
    assert [r.mv for r in cal.rows] == list(MVS)
    assert cal.mv_star == CLEAN_MV
    best = min(cal.rows, key=lambda r: r.rmse)
    assert best.mv == CLEAN_MV
    others = [r.rmse for r in cal.rows if r.mv != CLEAN_MV]
    assert best.rmse < 0.8 * min(others)


def test_threshold_and_period_come_from_mv_star(cal):
    row = next(r for r in cal.rows if r.mv == cal.mv_star)
    assert cal.threshold_rule == "evt" and cal.threshold == row.threshold_evt
    assert cal.threshold == pytest.approx(cal.threshold_for(cal.mv_star))
    assert cal.threshold_for(cal.mv_star, rake_span=20000) > cal.threshold     # longer rake, higher max
    assert row.max_z_sustained <= row.max_z
    assert all(r.rmse_se is not None and r.rmse_se > 0 for r in cal.rows)
    assert cal.t_star == pytest.approx(period_prior_samples(CR, AV, CLEAN_MV))
    assert abs(cal.t_star_fit / (0.99 * cal.t_star) - 1) < 0.05     # synthetic true period
    assert all(r.n_segments == 4 and r.n_scored == 4 * M for r in cal.rows)
    assert (cal.cr, cal.av, cal.train_window, cal.horizon, cal.refit_every) == (CR, AV, N, M, M)
    assert cal.start_skip == N // 4 and cal.engine == "fast"


def test_detector_with_calibrated_threshold_is_silent_on_calibration_data(cal, runs):
    assert cal.score_window == 5 and cal.detector_config(CR, AV, cal.mv_star).score_window == 5
    run = next(r for r in runs if r.mv == cal.mv_star)
    cfg = cal.detector_config(CR, AV, cal.mv_star)
    res = run_trace(run.t_s, run.f_xy, cfg)
    assert res.alarm_index is None
    # The same rake continued into a jamming ramp: silent on the calibrated part, alarm on the ramp.
    ramp = synthetic_trace(LENGTH + 300, period_prior_samples(CR, AV, cal.mv_star), seed=MVS.index(CLEAN_MV),
                           noise=0.08, ramp_start=LENGTH, ramp_gain=1.0)
    assert np.allclose(ramp.f_xy[:LENGTH], run.f_xy)
    assert run_trace(ramp.t_s, ramp.f_xy, cfg).alarm_index >= LENGTH


def test_paper_rules_threshold_is_plain_max_z_at_argmin_rmse(runs):
    cal1 = calibrate(runs[2:4], CR, AV, train_window=N, horizon=M, min_consecutive=1, threshold_margin=0.5,
                     score_window=1, threshold_rule="paper", mv_rule="paper")
    row = next(r for r in cal1.rows if r.mv == cal1.mv_star)
    assert row.mv == min(cal1.rows, key=lambda r: r.rmse).mv
    assert row.max_z_sustained == row.max_z
    assert cal1.threshold == pytest.approx(row.max_z + 0.5)
    assert cal1.threshold_for(row.mv) == cal1.threshold


def test_one_standard_error_rule_prefers_the_slowest_tied_mv():
    def row(mv, rmse, se):
        return CalibrationRow(mv, 100.0, 100.0, rmse, 4.0, 4.0, 10, 1000, rmse_se=se)
    rows = [row(0.2, 1.30, 0.05), row(0.3, 1.13, 0.04), row(0.5, 1.10, 0.04), row(0.7, 1.12, 0.04)]
    assert choose_mv_star(rows, "paper").mv == 0.5
    assert choose_mv_star(rows).mv == 0.3                  # 1.13 <= 1.10 + 0.04; 0.2 is worse
    assert choose_mv_star([row(0.2, 1.30, 0.01), row(0.5, 1.10, 0.01)]).mv == 0.5
    # a tiny standard error (many samples) still ties an RMSE within 5 % of the best
    assert choose_mv_star([row(0.4, 1.14, 0.01), row(0.7, 1.10, 0.01)]).mv == 0.4


def test_evt_threshold_controls_the_per_rake_false_alarm_rate():
    # iid N(0,1) "calibration" (20 000 samples) -> threshold for the max over 2000 samples at alpha 5 %,
    # checked on 400 fresh 2000-sample rakes. Exact value: Phi^-1((0.95)^(1/2000)) = 4.39.
    rng = np.random.default_rng(3)
    tail = fit_tail([rng.standard_normal(10000), rng.standard_normal(10000)])
    assert tail["theta"] > 0.8 and tail["xi"] >= 0.0
    thr = evt_threshold(tail, 2000, 0.05)
    assert 4.2 < thr < 5.0                                  # xi >= 0: on the conservative side
    rate = float(np.mean(rng.standard_normal((400, 2000)).max(axis=1) > thr))
    assert rate <= 0.08
    assert evt_threshold(tail, 2000, 0.01) > thr and evt_threshold(tail, 200, 0.05) < thr
    exceed, blocks = block_exceedance([rng.standard_normal(10000)], 2000, thr)
    assert blocks == 5 and 0.0 <= exceed <= 1.0


def _bumps(rng, n: int, rate: float = 0.004, scale: float = 0.8) -> np.ndarray:
    """Low noise with triangular excursions (Poisson `rate` per sample) 3-30 samples wide, their
    peaks 1 + Exp(scale): the max over n samples exceeds x > 1 with 1 - exp(-rate n e^-(x-1)/scale)."""
    x = 0.3 * rng.standard_normal(n)
    k = rng.poisson(rate * n)
    for p, h, w in zip(rng.integers(0, n, k), 1.0 + rng.exponential(scale, k), rng.integers(3, 31, k)):
        a, b = max(0, p - w // 2), min(n, p + w // 2 + 1)
        x[a:b] = np.maximum(x[a:b], h * (1 - np.abs(np.arange(a, b) - p) / (w / 2 + 1)))
    return x


def test_evt_threshold_counts_excursions_not_samples():
    # A wide excursion holds many samples above u but far fewer above a high level: the per-sample
    # tail falls faster than the peaks' tail, so a threshold from it (theta at u) alarms too often.
    # The excursion model holds alpha; the exact threshold here is 1 + 0.8 ln(4 / -ln 0.95) = 4.49.
    rng = np.random.default_rng(5)
    tail = fit_tail([_bumps(rng, 12000) for _ in range(8)], run=5)
    thr = evt_threshold(tail, 1000, 0.05)
    assert 4.1 < thr < 4.9
    maxima = np.array([_bumps(rng, 1000).max() for _ in range(2000)])
    assert 0.025 <= float(np.mean(maxima > thr)) <= 0.08
    per_sample = {k: v for k, v in tail.items() if k != "rate"}      # a file from before the excursion model
    assert float(np.mean(maxima > evt_threshold(per_sample, 1000, 0.05))) > 0.1
    assert rake_alarm_probability(tail, thr, 1000) == pytest.approx(0.05)


def test_cluster_peaks_join_exceedances_closer_than_the_run():
    x = np.array([0, 3, 0, 4, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 2.5, 0])
    assert cluster_peaks([x], 2.0, 1).tolist() == [3, 4, 5, 2.5]
    assert cluster_peaks([x], 2.0, 3).tolist() == [4, 5, 2.5]       # 3 and 4 are 2 apart, 4 and 5 four
    assert cluster_peaks([x], 2.0, 4).tolist() == [5, 2.5]
    assert cluster_peaks([x, x], 2.0, 10).tolist() == [5, 5]        # never across runs


def test_extremal_index_sees_clusters():
    isolated = [np.array([10, 50, 90, 200, 260, 400])]
    clustered = [np.array([10, 11, 12, 50, 51, 52, 90, 91, 92, 200, 201, 202])]
    assert extremal_index(isolated) == pytest.approx(1.0)
    assert 0.2 < extremal_index(clustered) < 0.5


def test_save_load_round_trip(cal, tmp_path):
    path = tmp_path / "cal.json"
    cal.save(path)
    data = json.loads(path.read_text())
    for key in ("material", "rows", "mv_star", "t_star", "threshold", "cr", "av", "fs", "train_window",
                "horizon", "engine", "created"):
        assert key in data
    assert Calibration.load(path) == cal


def test_table_lists_every_mv_and_marks_the_choice(cal):
    text = format_table(cal)
    lines = text.splitlines()
    assert sum(line.startswith("* ") for line in lines) == 1
    assert f"MV* = {CLEAN_MV:g}" in text
    assert len(lines) == 2 + len(MVS) + 1


def test_runs_too_short_or_missing_are_rejected():
    with pytest.raises(ValueError, match="no calibration runs"):
        calibrate([], CR, AV)
    short = object_free_run(0.5, seed=0, clean=True)
    short = CalibrationRun(0.5, short.t_s[:N], short.f_xy[:N], "short.csv")
    with pytest.raises(ValueError, match="short.csv: 300 valid samples, need at least 376"):
        calibrate([short], CR, AV, train_window=N, horizon=M)


def test_repeated_mv_runs_are_pooled():
    a, b = object_free_run(0.5, 1, True), object_free_run(0.5, 2, True)
    cal = calibrate([a, b], CR, AV, train_window=N, horizon=M)
    assert len(cal.rows) == 1 and cal.rows[0].n_segments == 8


def test_period_sizing_scores_every_mv_with_the_same_periods_and_rakes_get_their_own(tmp_path):
    from services.jamming_detector.core import PeriodSizing

    sizing = PeriodSizing(train=6.0, horizon=3.0, refit=1.0, min_train=64, min_horizon=16)
    sized = calibrate([object_free_run(mv, seed=i, clean=True) for i, mv in enumerate((0.3, 0.6))], CR, AV,
                      sizing=sizing, material="synthetic sand")
    for r in sized.rows:
        n = sizing.samples(r.t_prior)
        assert (r.train_window, r.horizon, r.start_skip) == (n["train_window"], n["horizon"], n["start_skip"])
        assert all(n["start_skip"] <= s <= n["transient_cap"] for s in r.skipped)
    star = sizing.samples(sized.t_star)
    assert (sized.train_window, sized.horizon, sized.start_skip) == (star["train_window"], star["horizon"],
                                                                      star["transient_cap"])   # most skipped
    assert sized.skip_cap_periods == sizing.transient_cap
    assert sized.blind_samples(CR, AV, sized.mv_star) == sized.start_skip + sized.train_window
    sized.save(tmp_path / "c.json")
    back = Calibration.load(tmp_path / "c.json")
    cfg = back.detector_config(2 * CR, AV, 0.6)           # another spiral: the window calibrated at MV 0.6,
    n = sizing.samples(period_prior_samples(CR, AV, 0.6))  # the transient rule on its own period
    own = sizing.samples(period_prior_samples(2 * CR, AV, 0.6))
    assert (cfg.train_window, cfg.horizon, cfg.refit_every) == (n["train_window"], n["horizon"], n["refit_every"])
    assert (cfg.transient_period, cfg.transient_cap) == (own["transient_period"], own["transient_cap"])


def test_a_score_window_over_a_path_grows_as_the_rake_slows(runs, tmp_path):
    """`score_path_mm` at every MV (score_path_xi None): each MV's median covers the same probe path
    (5 mm: 5 samples at MV 0.7, 17 at MV 0.2), in calibration and online."""
    assert [path_score_window(5.0, mv, 62.5, 5) for mv in MVS] == [17, 11, 9, 7, 5, 5]
    assert path_score_window(5.0, 0.05, 62.5, 5) == 17          # capped: a longer median lags the precursor
    cal = calibrate(runs, CR, AV, train_window=N, horizon=M, material="synthetic sand", score_path_mm=5.0,
                    score_path_xi=None)
    assert cal.score_path_mm == 5.0 and cal.score_window == 5
    assert [r.score_window for r in cal.rows] == [path_score_window(5.0, r.mv, cal.fs, 5) for r in cal.rows]
    for r in cal.rows:
        assert cal.detector_config(0.01, 0.01, r.mv).score_window == r.score_window
    d = cal.to_dict()                 # a file from before: its window at every MV
    d.pop("score_path_mm")
    d.pop("score_path_xi")
    for r in d["rows"]:
        r.pop("score_window")
    (tmp_path / "old.json").write_text(json.dumps(d))
    old = Calibration.load(tmp_path / "old.json")
    assert {old.detector_config(0.01, 0.01, mv).score_window for mv in MVS} == {5}


def test_files_without_a_sizing_keep_their_sample_counts(cal, tmp_path):
    d = cal.to_dict()
    d.pop("sizing")
    for r in d["rows"]:
        for k in ("train_window", "horizon", "start_skip", "skipped"):
            r.pop(k)
    (tmp_path / "old.json").write_text(json.dumps(d))
    old = Calibration.load(tmp_path / "old.json")
    cfg = old.detector_config(0.01, 0.01, 0.7)
    assert (cfg.train_window, cfg.horizon, cfg.skip, cfg.transient_period) == (N, M, N // 4, 0)


def test_an_upload_with_a_broken_sizing_is_rejected(cal):
    from services.jamming_detector.calibration_store import CalibrationRejected, validate_calibration
    from services.jamming_detector.core import PeriodSizing

    good = {**cal.to_dict(), "material": "sand", "sizing": PeriodSizing().as_dict()}
    assert validate_calibration(good, "sand").skip_cap_periods == PeriodSizing().transient_cap
    for bad in ({**PeriodSizing().as_dict(), "train": -1.0}, {"windows": 3}):
        with pytest.raises(CalibrationRejected, match="unusable detector settings"):
            validate_calibration({**good, "sizing": bad}, "sand")


def test_a_rake_gets_its_mv_rows_threshold_for_its_length():
    cal = Calibration.load("deploy/calibration/soybean.json")
    row = next(r for r in cal.rows if r.mv == 0.3)
    assert row.score_window != next(r for r in cal.rows if r.mv == cal.mv_star).score_window
    blind = cal.blind_samples(0.02, 0.01, 0.3)
    assert cal.scored_span("spiral", 0.05, 0.02, 0.01, 0.3) == 0          # ends blind
    short = cal.scored_span("spiral", 0.10, 0.02, 0.01, 0.3)
    long_ = cal.scored_span("spiral", 0.30, 0.02, 0.01, 0.3)
    assert short < cal.rake_span < long_
    assert long_ == int(0.30 / 0.01 * period_prior_samples(0.02, 0.01, 0.3, cal.fs)) - blind
    # the row's own threshold (its own score window's), not MV*'s, for a short rake and an unknown length
    for span in (short, None):
        cfg = cal.detector_config(0.02, 0.01, 0.3, scored_span=span)
        assert cfg.threshold == pytest.approx(row.threshold_evt) and cfg.score_window == row.score_window
    t_long = cal.detector_config(0.02, 0.01, 0.3, scored_span=long_).threshold
    assert t_long == pytest.approx(cal.threshold_for(0.3, rake_span=long_)) and t_long > row.threshold_evt
    # an MV without a row of its own: the file's threshold, raised by MV*'s tail for a long rake
    assert cal.detector_config(0.02, 0.01, 0.25, scored_span=short).threshold == cal.threshold
    assert cal.detector_config(0.02, 0.01, 0.25, scored_span=long_).threshold == pytest.approx(
        cal.threshold_for(cal.mv_star, rake_span=long_))
    assert cal.info().rows[1].threshold == pytest.approx(row.threshold_evt)


def test_warm_start_scores_from_the_fourth_revolution_with_the_calibrated_kernel(tmp_path):
    from services.jamming_detector.calibration import WarmStart

    runs = [object_free_run(mv, seed=i, clean=True) for i, mv in enumerate((0.3, 0.6))]
    warm = calibrate(runs, CR, AV, train_window=N, horizon=M, warm_start=WarmStart(), material="synthetic sand")
    assert warm.blind_periods == 3.0 and warm.skip_cap_periods is None
    for r in warm.rows:
        assert set(r.hyper) == {"signal_var", "length_scale", "noise_var", "const_var", "period_ratio"}
        assert 0.95 < r.hyper["period_ratio"] < 1.02               # synthetic: 0.99 of the prior
        assert r.skipped == [int(round(2 * r.t_prior))] * 1
        assert r.n_segments > 4                                     # growing windows: more fits
    warm.save(tmp_path / "w.json")
    back = Calibration.load(tmp_path / "w.json")
    assert back == warm
    own = period_prior_samples(2 * CR, AV, 0.6)
    cfg = back.detector_config(2 * CR, AV, 0.6)                     # another spiral: its own revolutions
    assert (cfg.skip, cfg.first_window) == (round(2 * own), round(own)) and not cfg.optimize
    assert cfg.init_hyper.period_s == pytest.approx(warm.rows[1].hyper["period_ratio"] * own / 62.5)
    assert back.blind_samples(2 * CR, AV, 0.6) == round(2 * own) + round(own)
    assert back.detector_config(CR, AV, 0.4).init_hyper.length_scale == warm.rows[0].hyper["length_scale"]
    assert back.info().blind_periods == 3.0
    # silent on its own calibration run, alarms on the same rake continued into a jamming ramp
    mv = warm.mv_star
    cfg = warm.detector_config(CR, AV, mv)
    run = next(r for r in runs if r.mv == mv)
    assert run_trace(run.t_s, run.f_xy, cfg).alarm_index is None
    ramp = synthetic_trace(LENGTH + 300, period_prior_samples(CR, AV, mv), seed=(0.3, 0.6).index(mv), noise=0.08,
                           ramp_start=LENGTH, ramp_gain=1.0)
    assert run_trace(ramp.t_s, ramp.f_xy, cfg).alarm_index >= LENGTH
    with pytest.raises(ValueError, match="warm_start"):
        from services.jamming_detector.core import PeriodSizing
        calibrate(runs, CR, AV, sizing=PeriodSizing(), warm_start=WarmStart())


def test_only_a_heavy_tailed_mv_gets_the_wider_median():
    """The default rule: an MV whose median-of-5 tail is heavy (xi > 0.25: bursts of a few samples,
    as soybean's at MV 0.2) is scored with the path rule's wider median; a light-tailed one keeps 5."""
    length = 6000                       # ~110 exceedances: enough for the tail's shape

    def run(mv, seed, bursts):
        tr = synthetic_trace(length, period_prior_samples(CR, AV, mv), seed=seed, noise=0.08)
        f, rng = tr.f_xy.copy(), np.random.default_rng(seed + 50)
        for start in rng.choice(np.arange(N, length - 8), size=bursts, replace=False):
            f[start:start + 5] += 0.05 * (1.0 + rng.pareto(1.0))       # 5-sample bursts, Pareto sizes
        return CalibrationRun(mv=mv, t_s=tr.t_s, f_xy=f, source=f"synthetic-{mv}")
    runs = [run(0.2, 0, 150), run(0.4, 1, 0)]
    plain = calibrate(runs, CR, AV, train_window=N, horizon=M, score_path_mm=None, score_path_xi=None)
    cal = calibrate(runs, CR, AV, train_window=N, horizon=M)
    heavy, light = plain.rows
    assert heavy.tail["xi"] > 0.25 >= light.tail["xi"]
    assert [r.score_window for r in cal.rows] == [17, 5]
    assert cal.rows[0].threshold_evt < heavy.threshold_evt / 10     # the bursts no longer set it
    assert cal.rows[1] == dataclasses.replace(light, score_window=5)
    assert cal.detector_config(0.01, 0.01, 0.2).score_window == 17
    assert cal.detector_config(0.01, 0.01, 0.4).score_window == 5
