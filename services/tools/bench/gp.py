"""`grains bench gp`: sklearn vs the fast Fourier engine on the same windows, in one run.

Data: synthetic periodic |F_xy| traces (services.jamming_detector.synthetic), period = eq. S2 prior
at CR 0.02, AV 0.01, MV 0.5 (176 samples). Figures:
  * per window size: fit and predict time of both engines at identical hyperparameters (the fast
    engine's optimum on that window), max |d mu| and max |d sigma| (absolute N and relative);
  * full hyperparameter optimisation: fast engine at the online window (default 2000), cold start
    (period scan + L-BFGS-B) and warm start (previous window's hyper), vs sklearn's own optimiser at
    a smaller window (default 1000; its O(n^3) fit at 2000 takes tens of seconds);
  * the detector's hot path (observe) per sample.
Progress lines on stderr.
"""
from __future__ import annotations

import sys
import time


def bench_gp_arguments(parser) -> None:
    parser.add_argument("--windows", default="300,500,1000",
                        help="comma-separated window sizes for the side-by-side comparison")
    parser.add_argument("--n", type=int, default=3, help="windows per size (median times reported)")
    parser.add_argument("--horizon", type=int, default=1000, help="prediction points")
    parser.add_argument("--fast-window", type=int, default=2000, help="window of the fast full optimisation")
    parser.add_argument("--sklearn-window", type=int, default=1000, help="window of the sklearn full optimisation")
    parser.add_argument("--seed", type=int, default=0)


def _log(msg: str) -> None:
    print(f"[bench gp] {msg}", file=sys.stderr, flush=True)


def _timed(fn, *a, **kw):
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0


def bench_gp(args) -> dict:
    """sklearn vs fast Fourier-feature GP engine: fit/predict times, posterior agreement."""
    import numpy as np

    from services.jamming_detector.calibration import CALIBRATION_SCORE_WINDOW
    from services.jamming_detector.core import Detector, DetectorConfig
    from services.jamming_detector.engines import FourierPeriodicEngine, HyperBounds, SklearnEngine, initial_hyper
    from services.jamming_detector.synthetic import synthetic_trace
    from shared.trajectory import period_prior_samples

    fs = 62.5
    prior = period_prior_samples(0.02, 0.01, 0.5, fs)
    windows = [int(w) for w in str(args.windows).split(",") if w.strip()]
    n_total = max(windows + [args.fast_window, args.sklearn_window]) * (args.n + 1) + args.horizon
    trace = synthetic_trace(n_total, prior, fs, seed=args.seed, spikes=n_total // 500)
    t_all, y_all = trace.t_s, trace.f_xy
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731

    def window(size: int, k: int):
        a = k * size
        t, y = t_all[a: a + size], y_all[a: a + size]
        t_new = t[-1] + np.arange(1, args.horizon + 1) / fs
        return t, y, t_new

    comparison = []
    for size in windows:
        rows = {"fast_fit_s": [], "fast_predict_s": [], "sklearn_fit_s": [], "sklearn_predict_s": []}
        d_mu = d_sigma = rel_mu = rel_sigma = 0.0
        for k in range(args.n):
            t, y, t_new = window(size, k)
            bounds = HyperBounds.for_window(y, prior / fs)
            hyper = FourierPeriodicEngine().fit(t, y, initial_hyper(y, prior / fs, bounds, t), bounds=bounds,
                                                scan_period=True)
            fast, skl = FourierPeriodicEngine(), SklearnEngine()
            _, tf = _timed(fast.fit, t, y, hyper, optimize=False)
            (mf, sf), tfp = _timed(fast.predict, t_new)
            _, ts = _timed(skl.fit, t, y, hyper, optimize=False)
            (ms, ss), tsp = _timed(skl.predict, t_new)
            rows["fast_fit_s"].append(tf)
            rows["fast_predict_s"].append(tfp)
            rows["sklearn_fit_s"].append(ts)
            rows["sklearn_predict_s"].append(tsp)
            d_mu = max(d_mu, float(np.max(np.abs(mf - ms))))
            d_sigma = max(d_sigma, float(np.max(np.abs(sf - ss))))
            rel_mu = max(rel_mu, float(np.max(np.abs(mf - ms) / np.abs(ms))))
            rel_sigma = max(rel_sigma, float(np.max(np.abs(sf - ss) / ss)))
        row = {"window": size, "horizon": args.horizon, **{k: med(v) for k, v in rows.items()},
               "max_abs_d_mu_N": d_mu, "max_abs_d_sigma_N": d_sigma,
               "max_rel_d_mu": rel_mu, "max_rel_d_sigma": rel_sigma}
        _log(f"window {size}: fast fit {row['fast_fit_s']*1e3:.1f} ms, sklearn fit {row['sklearn_fit_s']*1e3:.1f} ms, "
             f"max rel d mu {rel_mu:.1e}, d sigma {rel_sigma:.1e}")
        comparison.append(row)

    # Full optimisation: fast engine at the online window, cold then warm (next window).
    t, y, _ = window(args.fast_window, 0)
    bounds = HyperBounds.for_window(y, prior / fs)
    fast = FourierPeriodicEngine()
    hyper_cold, t_cold = _timed(fast.fit, t, y, initial_hyper(y, prior / fs, bounds, t), bounds=bounds,
                                scan_period=True)
    evals_cold, lml_cold = fast.n_evals_, fast.lml_
    t2, y2, _ = window(args.fast_window, 1)
    bounds2 = HyperBounds.for_window(y2, prior / fs)
    _, t_warm = _timed(fast.fit, t2, y2, hyper_cold, bounds=bounds2)
    _log(f"fast full fit at {args.fast_window}: cold {t_cold:.3f} s, warm {t_warm:.3f} s")

    # sklearn's own optimiser vs the fast one from the same start, at a smaller window.
    ts_, ys_, _ = window(args.sklearn_window, 0)
    bs = HyperBounds.for_window(ys_, prior / fs)
    init = initial_hyper(ys_, prior / fs, bs, ts_)
    skl = SklearnEngine()
    _log(f"sklearn full fit at {args.sklearn_window} ...")
    hyper_skl, t_skl = _timed(skl.fit, ts_, ys_, init, bounds=bs)
    fast_s = FourierPeriodicEngine()
    hyper_fs, t_fs = _timed(fast_s.fit, ts_, ys_, init, bounds=bs)
    _log(f"sklearn full fit {t_skl:.2f} s vs fast {t_fs:.3f} s (same start, no period scan)")

    # Hot path: observe() against an installed prediction, raw z (the paper) and the calibrations'
    # median-of-m score (what the deployed detector runs).
    def hot_path_s(score_window: int) -> float:
        cfg = DetectorConfig(threshold=1e9, period_prior_s=prior / fs, fs=fs, train_window=args.fast_window,
                             horizon=args.horizon, refit_every=args.horizon, score_window=score_window)
        det = Detector(cfg)
        n_hot = cfg.skip + cfg.train_window + args.horizon
        for i in range(cfg.skip + cfg.train_window):
            det.update(y_all[i], t_all[i])
        return _timed(lambda: [det.observe(y_all[i], t_all[i])
                               for i in range(cfg.skip + cfg.train_window, n_hot)])[1]

    t_hot = hot_path_s(1)
    t_hot_m = hot_path_s(CALIBRATION_SCORE_WINDOW)

    return {
        "period_prior_samples": prior,
        "comparison_identical_hyper": comparison,
        "fast_full_fit": {"window": args.fast_window, "cold_s": t_cold, "cold_lml_evals": evals_cold,
                          "warm_s": t_warm, "warm_lml_evals": fast.n_evals_, "lml": lml_cold,
                          "period_samples": hyper_cold.period_s * fs, "hyper": hyper_cold.as_dict()},
        "sklearn_full_fit": {"window": args.sklearn_window, "fit_s": t_skl, "lml": skl.lml_,
                             "period_samples": hyper_skl.period_s * fs},
        "fast_full_fit_same_window": {"window": args.sklearn_window, "fit_s": t_fs, "lml": fast_s.lml_,
                                      "period_samples": hyper_fs.period_s * fs},
        "observe_us_per_sample": t_hot / args.horizon * 1e6,
        "observe_us_per_sample_median_score": t_hot_m / args.horizon * 1e6,
        "median_score_window": CALIBRATION_SCORE_WINDOW,
    }
