"""OracleWorld: a geometric stand-in for the granular world, implementing the RakeWorld protocol.

Pure library (numpy, matplotlib.path, shared.trajectory). Buried objects are polygons or circles
in the plane of the probe. The "detector" is an oracle on geometry: it alarms when the probe,
after `warmup_m` of path, comes within `sensing_distance` of an object, and the arm stops
`latency_m` of path later. A collision is any probe position with gap <= `probe_radius` before the
stop. A penetration fails (the probe cannot invade the GM, jamming under it) where the horizontal
gap is below `sensing_distance`; penetrating straight above an object (gap <= probe_radius) also
counts as a collision, since the probe tip meets its top. Used by unit tests and as the
deterministic baseline world of the explorer benchmark.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path

from shared.trajectory import TrajectorySpec, speed_m_s, waypoints

from .presence_map import segment_distance
from .workflow import RakeOutcome


@dataclass(frozen=True)
class Circle:
    center: tuple[float, float]
    radius: float


def square(center, side: float) -> np.ndarray:
    cx, cy = center
    h = side / 2
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


def signed_gap(points, shapes) -> np.ndarray:
    """Distance from each point to the nearest shape boundary, negative inside a shape."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    best = np.full(len(p), np.inf)
    for shape in shapes:
        if isinstance(shape, Circle):
            g = np.hypot(p[:, 0] - shape.center[0], p[:, 1] - shape.center[1]) - shape.radius
        else:
            poly = np.asarray(shape, dtype=float)
            d = np.min([segment_distance(p, poly[k], poly[(k + 1) % len(poly)]) for k in range(len(poly))], axis=0)
            g = np.where(Path(poly).contains_points(p), -d, d)
        best = np.minimum(best, g)
    return best


class OracleWorld:
    """Geometric RakeWorld. Counters: `collisions`, `rakes`, `penetrations`, `path_m`."""

    def __init__(self, shapes, sensing_distance: float = 0.03, probe_radius: float = 0.004,
                 latency_m: float = 0.005, warmup_m: float = 0.0, sample_spacing_m: float = 0.01,
                 cr: float = 0.02, av: float = 0.01, path_step_m: float = 0.001):
        self.shapes = list(shapes)
        self.sensing_distance = sensing_distance
        self.probe_radius = probe_radius
        self.latency_m = latency_m
        self.warmup_m = warmup_m
        self.sample_spacing_m = sample_spacing_m
        self.cr, self.av = cr, av
        self.path_step_m = path_step_m
        self.collisions = 0
        self.rakes = 0
        self.penetrations = 0
        self.path_m = 0.0
        self.trace: list[np.ndarray] = []   # every raked path, for plots

    def penetrate(self, xy) -> bool:
        self.penetrations += 1
        gap = float(signed_gap([xy], self.shapes)[0])
        if gap <= self.probe_radius:
            self.collisions += 1
        return gap >= self.sensing_distance

    def _path(self, start, goal, kind: str) -> tuple[np.ndarray, np.ndarray]:
        spec = TrajectorySpec(kind=kind, start=tuple(start), goal=tuple(goal), mv=1.0, cr=self.cr, av=self.av)
        wp = waypoints(spec, rate_hz=spec_rate(self.path_step_m))
        return np.column_stack([wp.x_m, wp.y_m]), wp.s_m

    def rake(self, start, goal, kind: str = "spiral") -> RakeOutcome:
        self.rakes += 1
        xy, s = self._path(start, goal, kind)
        gap = signed_gap(xy, self.shapes)
        sensed = np.flatnonzero((gap < self.sensing_distance) & (s >= self.warmup_m))
        alarm = len(sensed) > 0
        stop = len(xy) - 1 if not alarm else int(min(np.searchsorted(s, s[sensed[0]] + self.latency_m), len(xy) - 1))
        collided = bool((gap[: stop + 1] <= self.probe_radius).any())
        self.collisions += int(collided)
        self.path_m += float(s[stop])
        self.trace.append(xy[: stop + 1])
        marks = np.arange(0.0, s[stop] + 1e-12, self.sample_spacing_m)
        idx = np.minimum(np.searchsorted(s, marks), stop)
        return RakeOutcome(penetrated=True, alarm=alarm, stop_xy=(float(xy[stop, 0]), float(xy[stop, 1])),
                           path_xy_samples=[(float(x), float(y)) for x, y in xy[idx]], collided=collided)


def spec_rate(path_step_m: float, mv: float = 1.0) -> float:
    """Waypoint rate giving ~path_step_m between samples at path speed V0*MV."""
    return speed_m_s(mv) / path_step_m
