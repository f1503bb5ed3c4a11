"""Model of an FT300-class 6-axis force/torque sensor: noise, bias, slow drift, quantisation.

Pure library (numpy). `FTSensorModel.measure(true_wrench6, t_s)` turns the true wrench at the
probe (fx, fy, fz in N, tx, ty, tz in N m) into one reading. Robotiq FT300: ~0.1 N force noise,
~0.005 N m torque noise, streams at 100 Hz (the paper logged at 62.5 Hz).
"""
from __future__ import annotations

import math

import numpy as np

FORCE_NOISE_N = 0.1
TORQUE_NOISE_NM = 0.005
FORCE_QUANTUM_N = 0.01
TORQUE_QUANTUM_NM = 0.001
BIAS_FORCE_N = 0.15         # residual offset after the tare at start-up (per axis SD)
BIAS_TORQUE_NM = 0.005
DRIFT_FORCE_N_PER_SQRT_S = 0.006   # thermal random walk: ~0.05 N after a minute
DRIFT_TORQUE_NM_PER_SQRT_S = 0.0003


class FTSensorModel:
    def __init__(self, rate_hz: float = 62.5, seed: int = 0,
                 force_noise_n: float = FORCE_NOISE_N, torque_noise_nm: float = TORQUE_NOISE_NM,
                 force_quantum_n: float = FORCE_QUANTUM_N, torque_quantum_nm: float = TORQUE_QUANTUM_NM):
        if rate_hz <= 0:
            raise ValueError("rate must be positive")
        self.rate_hz = float(rate_hz)
        self._rng = np.random.default_rng(seed)
        self.noise_sd = np.array([force_noise_n] * 3 + [torque_noise_nm] * 3)
        self.quantum = np.array([force_quantum_n] * 3 + [torque_quantum_nm] * 3)
        self.bias = self._rng.normal(0.0, 1.0, 6) * np.array([BIAS_FORCE_N] * 3 + [BIAS_TORQUE_NM] * 3)
        self._drift_sd = np.array([DRIFT_FORCE_N_PER_SQRT_S] * 3 + [DRIFT_TORQUE_NM_PER_SQRT_S] * 3)
        self._drift = np.zeros(6)
        self._last_t: float | None = None

    @property
    def offset(self) -> np.ndarray:
        """Current bias + drift (what a tare would remove)."""
        return self.bias + self._drift

    def measure(self, true_wrench6, t_s: float) -> np.ndarray:
        w = np.asarray(true_wrench6, dtype=float)
        if self._last_t is not None and t_s > self._last_t:
            self._drift += self._rng.normal(0.0, 1.0, 6) * self._drift_sd * math.sqrt(t_s - self._last_t)
        self._last_t = t_s
        raw = w + self.bias + self._drift + self._rng.normal(0.0, 1.0, 6) * self.noise_sd
        return np.round(raw / self.quantum) * self.quantum
