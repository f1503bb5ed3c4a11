"""Raking trajectories (spiral and linear) and the periodicity prior of the paper's eq. S2.

Pure library: numpy only. Used by the arm driver (waypoints at the control rate), the simulator
(the probe's path), the detector (the period prior T of the current rake) and the calibration.

The spiral is a trochoid: linear advance along start->goal plus a circle of radius CR, advancing
AV metres per revolution:
    p(theta) = start + u * (a*theta + CR*sin(theta)) + n * CR * (1 - cos(theta)),  a = AV / (2 pi)
with u the unit vector towards the goal and n its left normal. The probe starts at `start`,
moving forward, and ends at `goal` after |goal - start| / AV revolutions. The path is followed at
constant path speed V0 * MV (the UR speed slider of the paper; V0 = 0.08968 m/s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

V0_M_S = 0.08968          # path speed at MV = 1 (paper, text S4)
FS_FT_HZ = 62.5           # F/T sampling rate used by the paper
CONTROL_RATE_HZ = 500.0   # UR e-Series RTDE rate

TrajectoryKind = Literal["spiral", "linear"]


def speed_m_s(mv: float) -> float:
    """Path speed for a motion-velocity setting MV in (0, 1]."""
    if not 0.0 < mv <= 1.0:
        raise ValueError(f"MV must be in (0, 1], got {mv}")
    return V0_M_S * mv


def revolution_length_m(cr: float, av: float, n: int = 4096) -> float:
    """Arc length of one revolution of the trochoid (circle CR advancing AV per turn)."""
    if cr <= 0 or av <= 0:
        raise ValueError("CR and AV must be positive")
    a = av / (2 * math.pi)
    theta = np.linspace(0.0, 2 * math.pi, n + 1)
    # |dp/dtheta| = sqrt((a + CR cos)^2 + (CR sin)^2) = sqrt(a^2 + CR^2 + 2 a CR cos)
    integrand = np.sqrt(a * a + cr * cr + 2 * a * cr * np.cos(theta))
    return float(np.trapezoid(integrand, theta))


def period_prior_samples(cr: float, av: float, mv: float, fs: float = FS_FT_HZ) -> float:
    """Eq. S2: T = |path(CR, AV)| / (V0 * MV) * f_s, in samples (not rounded)."""
    return revolution_length_m(cr, av) / speed_m_s(mv) * fs


def period_prior(cr: float, av: float, mv: float, fs: float = FS_FT_HZ) -> dict:
    """The figures `grains trajectory --json` prints."""
    return {
        "period_samples": round(period_prior_samples(cr, av, mv, fs)),
        "period_samples_exact": period_prior_samples(cr, av, mv, fs),
        "revolution_length_m": revolution_length_m(cr, av),
        "speed_m_s": speed_m_s(mv),
        "period_s": revolution_length_m(cr, av) / speed_m_s(mv),
        "fs_hz": fs,
    }


@dataclass(frozen=True)
class TrajectorySpec:
    kind: TrajectoryKind
    start: tuple[float, float]
    goal: tuple[float, float]
    mv: float
    cr: float = 0.02
    av: float = 0.01

    @property
    def length_to_goal_m(self) -> float:
        return math.dist(self.start, self.goal)


@dataclass
class Waypoints:
    """A time-parameterised path: arrays of equal length."""
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    vx_m_s: np.ndarray
    vy_m_s: np.ndarray
    s_m: np.ndarray          # arc length travelled
    progress: np.ndarray     # 0..1 along start->goal (projection on the axis)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0

    def __len__(self) -> int:
        return len(self.t_s)


def _axes(start, goal) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    s = np.asarray(start, dtype=float)
    g = np.asarray(goal, dtype=float)
    d = g - s
    length = float(np.hypot(*d))
    if length <= 0:
        raise ValueError("start and goal coincide")
    u = d / length
    n = np.array([-u[1], u[0]])
    return s, u, n, length


def _spiral_xy(spec: TrajectorySpec, theta: np.ndarray) -> np.ndarray:
    s, u, n, _ = _axes(spec.start, spec.goal)
    a = spec.av / (2 * math.pi)
    along = a * theta + spec.cr * np.sin(theta)
    across = spec.cr * (1.0 - np.cos(theta))
    return s[None, :] + along[:, None] * u[None, :] + across[:, None] * n[None, :]


def waypoints(spec: TrajectorySpec, rate_hz: float = CONTROL_RATE_HZ) -> Waypoints:
    """Waypoints at `rate_hz` following the path at constant speed V0*MV."""
    v = speed_m_s(spec.mv)
    s0, u, n, length = _axes(spec.start, spec.goal)
    if spec.kind == "linear":
        duration = length / v
        t = np.arange(0.0, duration, 1.0 / rate_hz)
        t = np.append(t, duration) if (len(t) == 0 or t[-1] < duration) else t
        sarc = v * t
        xy = s0[None, :] + sarc[:, None] * u[None, :]
        vel = np.tile(u * v, (len(t), 1))
        vel[-1] = 0.0
        progress = sarc / length
        return Waypoints(t, xy[:, 0], xy[:, 1], vel[:, 0], vel[:, 1], sarc, progress)
    if spec.kind != "spiral":
        raise ValueError(f"unknown trajectory kind {spec.kind!r}")
    if spec.cr <= 0 or spec.av <= 0:
        raise ValueError("CR and AV must be positive")
    theta_end = 2 * math.pi * length / spec.av
    # Dense theta grid -> cumulative arc length -> invert at equal arc-length steps.
    n_dense = max(2048, int(theta_end / (2 * math.pi) * 2048))
    theta = np.linspace(0.0, theta_end, n_dense + 1)
    a = spec.av / (2 * math.pi)
    speed_theta = np.sqrt(a * a + spec.cr ** 2 + 2 * a * spec.cr * np.cos(theta))
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed_theta[1:] + speed_theta[:-1]) * np.diff(theta))])
    total = float(arc[-1])
    duration = total / v
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    if t[-1] < duration:
        t = np.append(t, duration)
    sarc = np.minimum(v * t, total)
    th = np.interp(sarc, arc, theta)
    xy = _spiral_xy(spec, th)
    dth = v / np.interp(th, theta, speed_theta)   # dtheta/dt
    dx = (a + spec.cr * np.cos(th)) * dth
    dy = (spec.cr * np.sin(th)) * dth
    vel = dx[:, None] * u[None, :] + dy[:, None] * n[None, :]
    vel[-1] = 0.0
    progress = ((xy - s0[None, :]) @ u) / length
    return Waypoints(t, xy[:, 0], xy[:, 1], vel[:, 0], vel[:, 1], sarc, progress)
