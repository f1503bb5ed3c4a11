"""The raster (lawnmower) baseline planner, same interface as the BPES explorer."""
from __future__ import annotations

import numpy as np

from .safety import SafetyPolicy
from .actions import Action, Done, Rake, RakeOutcome
from .config import ExplorerConfig
from .planner import _Planner, _dist, _xy


class RasterPlanner(_Planner):
    """Lawnmower baseline: `max_slides` parallel rakes alternating +x / -x, same interface.

    The spiral sweeps 2*CR to the left of its axis, so band k = [b_k, b_k + 2CR] with
    b_k = ymin + k*(H - 2CR)/(n - 1) is raked along y = b_k going +x (k even) or along
    y = b_k + 2CR going -x (k odd): the bands tile the area and alternate sides meet each object
    from both directions. Each line penetrates at its start. Same map and safety rule as the
    explorer: an unsafe start moves along the line in 1 cm steps, a goal is clipped, a line with
    nothing left is skipped. An alarm ends the line (a 7 at the stop); the next line follows.
    """

    def __init__(self, config: ExplorerConfig, safety: SafetyPolicy | None = None):
        super().__init__(config, safety)
        (xmin, xmax), (ymin, ymax) = config.bounds
        n = config.max_slides
        band = 2 * config.cr if config.kind == "spiral" else 0.0
        span = max(ymax - ymin - band, 0.0)
        bottoms = [ymin + (span * k / (n - 1) if n > 1 else span / 2) for k in range(n)]
        self.lines = [((xmin, b), (xmax, b)) if k % 2 == 0 else ((xmax, b + band), (xmin, b + band))
                      for k, b in enumerate(bottoms)]
        self._line = 0

    def _plan_line(self) -> Action:
        c = self.config
        while self._line < len(self.lines):
            start, end = (np.asarray(p, dtype=float) for p in self.lines[self._line])
            self._line += 1
            u = (end - start) / max(float(np.hypot(*(end - start))), 1e-12)
            p = start
            while float(np.hypot(*(end - p))) >= self.safety.min_rake_m:
                if self.safety.check_penetration(p).ok and not any(_dist(p, f) < 0.01 for f in self.failed_penetrations):
                    # raster lines start at the area's edge, assumed free like x_init: no blind rule
                    goal = self.safety.clip_rake(_xy(p), _xy(end), c.kind, c.cr, blind_rule=False)
                    if goal is not None:
                        return Rake(_xy(p), goal, c.kind, penetrate_at=_xy(p), reason=f"raster line {self._line}")
                p = p + 0.01 * u
        return Done("raster lines exhausted")

    def _plan_first(self) -> Action:
        return self._plan_line()

    def _after_rake(self, action: Rake, outcome: RakeOutcome) -> Action:
        return self._plan_line()

    def _after_failed_penetration(self, action: Rake) -> Action:
        return self._plan_line()
