"""Grain-scale force fluctuations, generated in the displacement domain and averaged per sample.

Pure library (numpy). The fluctuations of granular drag are a property of how far
the rod has moved, not of time: force chains load and fail over a fraction of a grain diameter
(stick-slip, Albert et al. PRL 84:5122) with power-law distributed drops (Kahng et al. PRE 64,
2001; drops of up to 60 %, Hossain & Rognon 2020), and large grains hit the rod in discrete
collisions (paper text S4, fig. S3). Each sensor sample averages the fluctuation over the
displacement travelled during that sample, so at a fixed sampling rate a faster rake averages
more grain events per sample and reads smoother (paper text S4).

All series are relative (dimensionless) and multiply the mean drag.
"""
from __future__ import annotations

import math
from itertools import accumulate

import numpy as np

from services.sim.materials import Material

CELL_M = 5e-5            # displacement resolution of the fine series
CHUNK_CELLS = 1 << 15    # 1.6 m of travel per generated chunk


def _first_order(b0: float, pole: float, x: np.ndarray, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy.signal.lfilter([b0], [1, -pole], x, zi=zi), bit for bit (the same two products and sum
    per sample). Not scipy.signal: importing it takes half the sim's start-up (scipy.stats comes
    with it), over 20 s on a loaded 2-core machine; a chunk of 2^15 cells costs a few ms here."""
    bx = (b0 * np.asarray(x, dtype=float)).tolist()
    if not bx:
        return np.zeros(0), np.asarray(zi, dtype=float)
    y = np.fromiter(accumulate(bx[1:], lambda prev, v: v + pole * prev, initial=bx[0] + float(zi[0])),
                    dtype=float, count=len(bx))
    return y, np.array([pole * y[-1]])


def _power_law(rng, n: int, lo: float, hi: float, alpha: float) -> np.ndarray:
    """Samples of P(x) ~ x^-alpha on [lo, hi] (inverse CDF)."""
    u = rng.random(n)
    a = 1.0 - alpha
    return (lo ** a + u * (hi ** a - lo ** a)) ** (1.0 / a)


class _Sawtooth:
    """Stick-slip load of one force-chain population: linear loading, power-law drops."""

    def __init__(self, rng, spacing_m: float, drop_lo: float, drop_hi: float, alpha: float):
        self.rng, self.spacing = rng, spacing_m
        self.drop_lo, self.drop_hi, self.alpha = drop_lo, drop_hi, alpha
        self.load = spacing_m / 0.1   # near the steady mean load (spacing / mean drop)
        self.next_event = self.spacing * rng.gamma(2.0, 0.5)
        self.scale: tuple[float, float] | None = None  # (mean, sd) fixed by the first chunk

    def chunk(self, s0: float, n: int) -> np.ndarray:
        rng = self.rng
        s = s0 + CELL_M * (np.arange(n) + 0.5)
        s_end = s0 + CELL_M * n
        # events in (s0, s_end]: gamma(2)-spaced, i.e. more regular than Poisson
        parts, pos = [], self.next_event
        while pos <= s_end:
            k = int((s_end - pos) / self.spacing * 1.3) + 16
            e = pos + np.concatenate([[0.0], np.cumsum(self.spacing * rng.gamma(2.0, 0.5, k))])
            parts.append(e[:-1])
            pos = e[-1]
        ev = np.concatenate(parts) if parts else np.zeros(0)
        after = ev[ev > s_end]
        ev = ev[ev <= s_end]
        next_event = float(after[0]) if len(after) else pos
        drops = _power_law(rng, len(ev), self.drop_lo, self.drop_hi, self.alpha)
        # load just after each event: L+ = (L- )(1 - f); L- grows linearly (unit slope) in between
        load_after = np.empty(len(ev))
        load = self.load
        prev = s0
        for j in range(len(ev)):
            load = (load + (ev[j] - prev)) * (1.0 - drops[j])
            load_after[j] = load
            prev = ev[j]
        if len(ev) == 0:
            ev, load_after = np.array([s0]), np.array([self.load])
        idx = np.searchsorted(ev, s, side="right") - 1
        base_load = np.where(idx >= 0, load_after[np.maximum(idx, 0)], self.load)
        base_pos = np.where(idx >= 0, ev[np.maximum(idx, 0)], s0)
        values = base_load + (s - base_pos)
        self.load = load + (s_end - prev)
        self.next_event = next_event
        if self.scale is None:
            self.scale = (float(values.mean()), float(values.std()) or 1.0)
        return (values - self.scale[0]) / self.scale[1]


class _Collisions:
    """Discrete grain collisions: Poisson in displacement, heavy-tailed sizes, short decay."""

    def __init__(self, rng, spacing_m: float, width_m: float, pareto_a: float):
        self.rng, self.rate_per_cell = rng, CELL_M / spacing_m
        self.pole = math.exp(-CELL_M / max(width_m, CELL_M))
        self.pareto_a = pareto_a
        self.state = np.zeros(1)
        self.scale: tuple[float, float] | None = None

    def chunk(self, n: int) -> np.ndarray:
        counts = self.rng.poisson(self.rate_per_cell, n)
        imp = np.zeros(n)
        nz = np.nonzero(counts)[0]
        if len(nz):
            sizes = self.rng.pareto(self.pareto_a, counts[nz].sum()) + 1.0
            np.add.at(imp, np.repeat(nz, counts[nz]), sizes)
        out, self.state = _first_order(1.0 - self.pole, self.pole, imp, self.state)
        if self.scale is None:
            sd = float(out.std()) or 1.0
            self.scale = (float(out.mean()), sd)
        return (out - self.scale[0]) / self.scale[1]


class _Coloured:
    """Ornstein-Uhlenbeck process in displacement (correlation length `corr_m`), unit SD."""

    def __init__(self, rng, corr_m: float):
        self.rng = rng
        self.a = math.exp(-CELL_M / corr_m)
        self.state = np.zeros(1)

    def chunk(self, n: int) -> np.ndarray:
        w = self.rng.normal(0.0, math.sqrt(1.0 - self.a * self.a), n)
        out, self.state = _first_order(1.0, self.a, w, self.state)
        return out


class GrainNoise:
    """Relative drag, lateral and jamming fluctuations as functions of the rod's travelled path."""

    def __init__(self, material: Material, rng: np.random.Generator):
        d = material.grain_d_m
        self.material = material
        self._stick = _Sawtooth(rng, spacing_m=0.6 * d, drop_lo=0.03, drop_hi=0.6, alpha=1.6)
        self._coll = _Collisions(rng, spacing_m=0.35 * d, width_m=0.05 * d, pareto_a=2.2)
        self._slow = _Coloured(rng, corr_m=6.0 * d)
        self._lat = _Coloured(rng, corr_m=2.0 * d)
        self._lat_coll = _Collisions(rng, spacing_m=0.5 * d, width_m=0.05 * d, pareto_a=2.2)
        self._jam = _Sawtooth(rng, spacing_m=2.0 * d, drop_lo=0.05, drop_hi=0.6, alpha=1.3)
        self._lat_sign = rng.choice([-1.0, 1.0], size=1 << 12)
        self._cum = [np.zeros(1), np.zeros(1), np.zeros(1)]  # cumulative sums: drag, lateral, jam
        self._n = 0

    def _extend(self, need_cells: int) -> None:
        m = self.material
        while self._n < need_cells:
            n = CHUNK_CELLS
            s0 = self._n * CELL_M
            drag = (m.stick_slip_rel * self._stick.chunk(s0, n)
                    + m.collision_rel * self._coll.chunk(n)
                    + 0.5 * m.stick_slip_rel * self._slow.chunk(n))
            sign = self._lat_sign[(np.arange(n) // 64) % len(self._lat_sign)]
            lat = 0.5 * (m.stick_slip_rel * self._lat.chunk(n)
                         + m.collision_rel * sign * (self._lat_coll.chunk(n) + 0.5))
            jam = self._jam.chunk(s0, n)
            for k, series in enumerate((drag, lat, jam)):
                self._cum[k] = np.concatenate([self._cum[k], self._cum[k][-1] + np.cumsum(series)])
            self._n += n

    def window(self, s0: float, s1: float) -> tuple[float, float, float]:
        """Mean (drag, lateral, jam) fluctuation over the travelled path interval [s0, s1]."""
        i0 = int(s0 / CELL_M)
        i1 = int(s1 / CELL_M)
        if i1 >= self._n:
            self._extend(i1 + 1)
        if i1 <= i0:
            i1 = i0 + 1
        span = i1 - i0
        c = self._cum
        return ((c[0][i1] - c[0][i0]) / span, (c[1][i1] - c[1][i0]) / span, (c[2][i1] - c[2][i0]) / span)
