"""Synthetic |F_xy| traces of a spiral rake, for tests and benches until recorded/simulated data exist.

A periodic drag pattern (a few harmonics of the revolution period) on a mean level, plus Gaussian
noise, optional static-friction start transient, single-sample spikes, slow drift, timestamp jitter,
NaN dropouts and a jamming ramp (force growing as (t - t_ramp)^power after `ramp_start`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SyntheticTrace:
    t_s: np.ndarray
    f_xy: np.ndarray
    clean: np.ndarray          # pattern without noise, spikes, ramp
    ramp_start: int | None


def synthetic_trace(n: int, period_samples: float, fs: float = 62.5, *, seed: int = 0,
                    base: float = 5.0, amplitude: float = 1.0, noise: float = 0.08,
                    harmonics: tuple[tuple[int, float, float], ...] = ((1, 1.0, 0.0), (2, 0.45, 1.1), (3, 0.2, 2.3)),
                    true_period_factor: float = 0.99, transient: float = 0.0, transient_tau: int = 120,
                    spikes: int = 0, spike_height: float = 2.0, drift_n_per_s: float = 0.0,
                    time_jitter: float = 0.0, nan_count: int = 0,
                    ramp_start: int | None = None, ramp_gain: float = 0.6, ramp_power: float = 1.5) -> SyntheticTrace:
    """`true_period_factor` < 1 mimics Table S2 (measured period ~1 % shorter than the prior).
    `ramp_gain` is the jamming force (N) added one second after ramp_start; `time_jitter` is the
    std of the timestamp noise as a fraction of 1/fs."""
    rng = np.random.default_rng(seed)
    i = np.arange(n, dtype=float)
    t = i / fs
    if time_jitter > 0:
        t = t + rng.normal(0.0, time_jitter / fs, n)
        t = np.sort(t)
    phase = 2 * np.pi * t / (period_samples * true_period_factor / fs)
    clean = np.full(n, base) + drift_n_per_s * t
    for k, amp, ph in harmonics:
        clean = clean + amplitude * amp * np.cos(k * phase + ph)
    if transient > 0:
        clean = clean + transient * np.exp(-i / transient_tau)
    f = clean + rng.normal(0.0, noise, n)
    if spikes > 0:
        where = rng.choice(n, size=spikes, replace=False)
        f[where] += spike_height * (0.7 + 0.6 * rng.random(spikes))
    if ramp_start is not None:
        dt_s = np.clip(t - t[ramp_start], 0.0, None)
        f = f + ramp_gain * dt_s ** ramp_power
    if nan_count > 0:
        f[rng.choice(n, size=nan_count, replace=False)] = np.nan
    return SyntheticTrace(t, f, clean, ramp_start)
