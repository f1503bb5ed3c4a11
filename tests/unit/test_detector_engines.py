"""GP engines: the Fourier fast engine reproduces sklearn's periodic GP exactly (posterior, LML, alarms)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.jamming_detector.core import DetectorConfig, run_trace
from services.jamming_detector.engines import (FourierPeriodicEngine, Hyper, HyperBounds, SklearnEngine,
                                               fourier_weights, initial_hyper)
from services.jamming_detector.synthetic import synthetic_trace

FS = 62.5
PERIOD = 44.1          # samples: eq. S2 at CR = AV = 0.005 m, MV 0.5


def _window(n=400, seed=0, jitter=0.0):
    tr = synthetic_trace(n, PERIOD, FS, seed=seed, spikes=2, time_jitter=jitter)
    return tr.t_s, tr.f_xy


@pytest.mark.parametrize("length_scale", [0.1, 0.35, 1.0, 4.0, 10.0])
def test_fourier_series_reproduces_exp_sine_squared(length_scale):
    w, _, tail = fourier_weights(length_scale)
    assert tail <= 1e-13
    assert abs(1.0 - w.sum()) <= 1e-12
    tau = np.linspace(-3.0, 3.0, 1001)      # lags in periods
    exact = np.exp(-2.0 * np.sin(np.pi * tau) ** 2 / length_scale ** 2)
    series = np.cos(2 * np.pi * np.outer(tau, np.arange(len(w)))) @ w
    assert np.max(np.abs(series - exact)) <= 1e-12


HYPERS = [
    Hyper(0.8, 0.7, PERIOD / FS * 1.01, 0.02, 0.5),
    Hyper(2.0, 0.15, PERIOD / FS * 0.97, 0.005, 1.0),     # sharp kernel: ~60 harmonics
    Hyper(0.3, 5.0, PERIOD / FS, 0.2, 1e-4),              # nearly sinusoidal, noisy
    Hyper(0.8, 0.7, PERIOD / FS, 0.02, 0.5, trend_var=0.05),   # with the linear drift term
]


@pytest.mark.parametrize("hyper", HYPERS)
@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_posteriors_match_sklearn(hyper, jitter):
    t, y = _window(jitter=jitter)
    t_new = t[-1] + np.arange(1, 301) / FS
    fast, skl = FourierPeriodicEngine(), SklearnEngine()
    assert fast.fit(t, y, hyper, optimize=False) == hyper
    skl.fit(t, y, hyper, optimize=False)
    mf, sf = fast.predict(t_new)
    ms, ss = skl.predict(t_new)
    assert np.max(np.abs(mf - ms) / np.abs(ms)) < 1e-6
    assert np.max(np.abs(sf - ss) / ss) < 1e-6
    assert fast.lml_ == pytest.approx(skl.lml_, rel=1e-8)


@pytest.mark.parametrize("trend_var", [0.0, 0.05])
def test_lml_gradient_matches_finite_differences(trend_var):
    t, y = _window(300, seed=3)
    tc, yc = t - t.mean(), y - y.mean()
    eng = FourierPeriodicEngine()
    theta = HYPERS[0].to_log()
    _, grad = eng.log_marginal_likelihood(theta, tc, yc, trend_var=trend_var)
    for i in range(5):
        e = np.zeros(5)
        e[i] = 1e-6
        up = eng.log_marginal_likelihood(theta + e, tc, yc, grad=False, trend_var=trend_var)[0]
        down = eng.log_marginal_likelihood(theta - e, tc, yc, grad=False, trend_var=trend_var)[0]
        assert grad[i] == pytest.approx((up - down) / 2e-6, rel=1e-4, abs=1e-4)


def test_fast_optimiser_reaches_sklearn_optimum_and_respects_bounds():
    t, y = _window(300, seed=5)
    bounds = HyperBounds.for_window(y, PERIOD / FS)
    init = initial_hyper(y, PERIOD / FS, bounds)
    fast = FourierPeriodicEngine()
    h = fast.fit(t, y, init, bounds=bounds, scan_period=True)
    assert fast.optimizer_ok_
    for value, (lo, hi) in zip(h.to_log(), bounds.log_list()):
        assert lo - 1e-9 <= value <= hi + 1e-9
    assert abs(h.period_s * FS / (PERIOD * 0.99) - 1) < 0.02          # synthetic true period
    skl = SklearnEngine()
    skl.fit(t, y, h, bounds=bounds)                                   # sklearn from the fast optimum
    assert skl.lml_ <= fast.lml_ + 1e-3 * abs(fast.lml_)


def test_failed_optimisation_keeps_warm_start(monkeypatch):
    import scipy.optimize

    def broken(*a, **k):
        raise RuntimeError("optimiser exploded")

    monkeypatch.setattr(scipy.optimize, "minimize", broken)
    t, y = _window(300)
    bounds = HyperBounds.for_window(y, PERIOD / FS)
    init = bounds.clip(HYPERS[0])
    eng = FourierPeriodicEngine()
    h = eng.fit(t, y, init, bounds=bounds)
    assert not eng.optimizer_ok_
    assert np.allclose(h.to_log(), init.to_log())
    mu, sigma = eng.predict(t[-1] + np.arange(1, 11) / FS)
    assert np.all(np.isfinite(mu)) and np.all(sigma > 0)


def test_both_engines_give_the_same_alarms():
    tr = synthetic_trace(1400, PERIOD, FS, seed=7, ramp_start=1000, ramp_gain=0.8)
    hyper = Hyper(0.8, 0.7, PERIOD * 0.99 / FS, 0.006, 0.5)      # the synthetic trace's true period
    cfg = DetectorConfig(threshold=4.0, period_prior_s=PERIOD / FS, fs=FS, train_window=300, horizon=150,
                         refit_every=150, optimize=False, init_hyper=hyper)
    fast = run_trace(tr.t_s, tr.f_xy, cfg, FourierPeriodicEngine())
    skl = run_trace(tr.t_s, tr.f_xy, cfg, SklearnEngine())
    assert fast.alarm_index is not None and fast.alarm_index >= 1000
    assert fast.predictions[0].hyper.trend_var > 0           # the default drift term, in both engines
    assert fast.alarm_index == skl.alarm_index
    scored = np.isfinite(fast.z)
    assert np.array_equal(scored, np.isfinite(skl.z))
    assert np.max(np.abs(fast.z[scored] - skl.z[scored])) < 1e-6 * max(1.0, np.max(np.abs(skl.z[scored])))
    assert np.array_equal(fast.z[scored] > 4.0, skl.z[scored] > 4.0)
    assert math.isclose(fast.max_stat, skl.max_stat, rel_tol=1e-6)
