"""Presence map of buried objects: a GP over 2-D positions, driven by bayes_opt 3.x (paper text S7).

Pure library (numpy, scikit-learn, bayes_opt). Observations are 0 (raked there, no jamming) and
7 (jamming alarm: an object is within sensing range of that point). After each update the GP is
fitted once (inside `BayesianOptimization.suggest`, which also yields the expected-improvement
suggestion) and the mean / variance are predicted once on a fixed grid with `fit_gp=False`; every
later query (safety checks, plots, serialisation) reads those cached grids.

Choices (why):
- Kernel: C * RBF + White with FIXED hyperparameters (optimizer=None). The paper uses the SE
  kernel; fixing l ~ 3 cm (the sensing range) keeps suggest() cheap and deterministic and avoids
  the collapse to a tiny length scale that noisy 0/7 targets cause (see docs: libraries.md).
  C = 3.5**2 gives a prior std of half the presence value; the white noise absorbs 0 and 7 lying
  1 cm apart (which is what a raking stop produces).
- normalize_y=False: the prior mean is 0 = "no object", so unexplored space reads as absent in
  the mean and as uncertain in the variance, like the paper's Fig. 5.
- Thinning: zeros are kept one per 1 cm cell (the paper reports one per cm of raking); if more
  than `max_zero_obs` remain the cell is coarsened (1.5, 2, 3 cm) so fit and suggest stay bounded.
  Presence points (7) are never thinned. The optimiser is rebuilt from the thinned set at every
  update (bayes_opt cannot forget points), seeded with `seed + update_index` for determinism.
- Estimate mean (`estimate_mean`): the same GP posterior mean (same kernel, same thinned zeros)
  with only a chosen subset of the presence points, in closed form with numpy, optionally placed
  elsewhere than in the map. The explorer drives EI and safety with every alarm at the sensed
  surface (conservative) but outlines from confirmed ones only, each moved `half_level_radius`
  past the surface (workflow.py: an isolated 7's blob then starts where the alarm sensed it).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from shared.messages import ABSENCE, PRESENCE   # noqa: F401 (re-exported: the map's observation values)


ZERO_CELLS_M = (0.01, 0.015, 0.02, 0.03)
RAKED_PATH_STEP_M = 0.002


@dataclass(frozen=True)
class GridSpec:
    """Cell-centred grid: x = x0 + i*dx (i < nx), y = y0 + j*dx (j < ny). Arrays are [ny, nx]."""
    x0: float
    y0: float
    dx: float
    nx: int
    ny: int

    @classmethod
    def over(cls, bounds: tuple[tuple[float, float], tuple[float, float]], dx: float = 0.005) -> "GridSpec":
        (xmin, xmax), (ymin, ymax) = bounds
        nx = int(np.floor((xmax - xmin) / dx + 1e-9)) + 1
        ny = int(np.floor((ymax - ymin) / dx + 1e-9)) + 1
        return cls(float(xmin), float(ymin), float(dx), nx, ny)

    @property
    def xs(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.nx)

    @property
    def ys(self) -> np.ndarray:
        return self.y0 + self.dx * np.arange(self.ny)

    def points(self) -> np.ndarray:
        """All cell centres, shape (ny*nx, 2), row-major like the [ny, nx] arrays."""
        gx, gy = np.meshgrid(self.xs, self.ys)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def index_of(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Nearest cell (j, i) of each point, clipped to the grid."""
        p = np.atleast_2d(np.asarray(xy, dtype=float))
        i = np.clip(np.rint((p[:, 0] - self.x0) / self.dx).astype(int), 0, self.nx - 1)
        j = np.clip(np.rint((p[:, 1] - self.y0) / self.dx).astype(int), 0, self.ny - 1)
        return j, i

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "dx": self.dx, "nx": self.nx, "ny": self.ny}


@dataclass(frozen=True)
class MapConfig:
    length_scale_m: float = 0.03
    signal_var: float = 3.5 ** 2
    noise_var: float = 0.5
    xi: float = 0.1                 # EI exploration margin, in target units (0..7)
    grid_dx_m: float = 0.005
    max_zero_obs: int = 400


class PresenceMap:
    """0/7 observations -> GP posterior on a grid, plus the EI suggestion of bayes_opt."""

    def __init__(self, bounds: tuple[tuple[float, float], tuple[float, float]],
                 config: MapConfig = MapConfig(), seed: int = 0):
        (xmin, xmax), (ymin, ymax) = bounds
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"empty search area {bounds}")
        self.bounds = ((float(xmin), float(xmax)), (float(ymin), float(ymax)))
        self.config = config
        self.seed = seed
        self.grid = GridSpec.over(self.bounds, config.grid_dx_m)
        self._grid_points = self.grid.points()
        self._zeros: dict[tuple[int, int], tuple[float, float]] = {}   # 1 cm cell -> first point
        self._presence: list[tuple[float, float]] = []
        self._confidence: list[float] = []    # per presence point, (0, 1]: how sure the alarm is of an object
        self._raked: list[np.ndarray] = []   # raked paths, densified: where the rod has been
        self.updates = 0
        self.mean = np.zeros((self.grid.ny, self.grid.nx))
        self.var = np.full((self.grid.ny, self.grid.nx), config.signal_var + config.noise_var)
        self.suggestion: tuple[float, float] | None = None
        self.y_max = ABSENCE   # best target so far: the y+ of expected improvement (eq. S10)
        self.zero_cell_m = ZERO_CELLS_M[0]

    # -- observations -------------------------------------------------------------------------
    def add_absence(self, points) -> None:
        """Zeros at raked positions (one per 1 cm cell is kept; later ones in a cell are dropped)."""
        for x, y in np.atleast_2d(np.asarray(points, dtype=float)).reshape(-1, 2):
            key = (int(np.floor(x / ZERO_CELLS_M[0])), int(np.floor(y / ZERO_CELLS_M[0])))
            self._zeros.setdefault(key, (float(x), float(y)))

    def add_presence(self, xy, confidence: float = 1.0) -> None:
        """A 7 at xy. `confidence` (0, 1] weighs it in estimate_mean (the outline); the map's own
        GP (EI, safety) takes every 7 at full value: an unsure alarm may still be an object."""
        if not 0.0 < confidence <= 1.0:
            raise ValueError(f"confidence {confidence} outside (0, 1]")
        self._presence.append((float(xy[0]), float(xy[1])))
        self._confidence.append(float(confidence))

    @property
    def presence_confidence(self) -> list[float]:
        return list(self._confidence)

    def add_raked_path(self, samples, step_m: float = RAKED_PATH_STEP_M) -> None:
        """Record where the rod went: one rake's samples in order, densified to step_m along the
        path so a distance to these points is (within step_m / 2) a distance to the path."""
        p = np.asarray(samples, dtype=float).reshape(-1, 2)
        if len(p) < 2:
            self._raked.append(p)
            return
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        marks = np.arange(0.0, s[-1] + 1e-12, step_m)
        self._raked.append(np.column_stack([np.interp(marks, s, p[:, 0]), np.interp(marks, s, p[:, 1])]))

    @property
    def raked_points(self) -> np.ndarray:
        """Points along every raked path (add_raked_path), shape (n, 2)."""
        return np.vstack(self._raked) if self._raked else np.zeros((0, 2))

    @property
    def raked_paths(self) -> tuple[np.ndarray, ...]:
        """The densified raked paths, in the order raked (only ever appended to)."""
        return tuple(self._raked)

    @property
    def presence_points(self) -> list[tuple[float, float]]:
        return list(self._presence)

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """The thinned set the GP is fitted on: (points (n, 2), targets (n,))."""
        zeros = np.array(list(self._zeros.values()), dtype=float).reshape(-1, 2)
        self.zero_cell_m = ZERO_CELLS_M[0]
        for cell in ZERO_CELLS_M[1:]:
            if len(zeros) <= self.config.max_zero_obs:
                break
            _, keep = np.unique(np.floor(zeros / cell).astype(int), axis=0, return_index=True)
            zeros = zeros[np.sort(keep)]
            self.zero_cell_m = cell
        if len(zeros) > self.config.max_zero_obs:   # still too many: even subsample
            zeros = zeros[np.linspace(0, len(zeros) - 1, self.config.max_zero_obs).astype(int)]
        ones = np.array(self._presence, dtype=float).reshape(-1, 2)
        pts = np.vstack([zeros, ones])
        y = np.concatenate([np.full(len(zeros), ABSENCE), np.full(len(ones), PRESENCE)])
        return pts, y

    # -- model --------------------------------------------------------------------------------
    def _optimizer(self):
        """bayes_opt's optimiser over the search area with the map's fixed kernel (gp_backend)."""
        from . import gp_backend   # bayes_opt + sklearn: 3 s of imports, paid by a map that is updated
        return gp_backend.optimizer(self.config, self.bounds, self.seed + self.updates)

    def update(self) -> None:
        """Fit once (via suggest), then predict mean/variance on the grid without refitting."""
        self.updates += 1
        pts, y = self.observations()
        self.y_max = float(y.max()) if len(y) else ABSENCE
        bo = self._optimizer()
        if len(y) == 0:
            s = bo.suggest()   # empty space: bayes_opt returns a random point
            self.suggestion = (float(s["x"]), float(s["y"]))
            return
        from .gp_backend import register_all
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # duplicate-point notices (allowed on purpose)
            register_all(bo, pts, y)
            s = bo.suggest()
        self.suggestion = (float(s["x"]), float(s["y"]))
        gp = getattr(bo, "_gp", None)
        if gp is not None:   # what bo.predict(fit_gp=False) does, without a dict per grid cell
            mean, std = gp.predict(self._grid_points, return_std=True)
        else:
            grid_params = [{"x": px, "y": py} for px, py in self._grid_points]
            mean, std = bo.predict(grid_params, return_std=True, fit_gp=False)
        shape = (self.grid.ny, self.grid.nx)
        self.mean = np.asarray(mean).reshape(shape)
        self.var = (np.asarray(std) ** 2).reshape(shape)

    def estimate_mean(self, keep_presence, points=None, weights=None) -> np.ndarray:
        """[ny, nx] posterior mean fitted on the thinned zeros and the presence points whose
        index (in `presence_points`) is in keep_presence; the kernel and noise of the map.
        `points` (one (x, y) per presence point, same order) places the 7s there instead. Each
        kept 7 enters as 7 x its confidence (add_presence): an unsure alarm draws a weaker blob,
        one that reaches the outline level only where other evidence adds to it. `weights` (one
        per presence point) replaces the confidences."""
        pts, y = self.observations()
        n_zero = int((y == ABSENCE).sum())
        if points is not None:
            moved = np.asarray(points, dtype=float).reshape(-1, 2)
            if len(moved) != len(self._presence):
                raise ValueError(f"{len(moved)} points for {len(self._presence)} presence points")
            pts = np.vstack([pts[:n_zero], moved])
        keep = set(int(k) for k in keep_presence)
        rows = np.r_[np.arange(n_zero), [n_zero + k for k in range(len(self._presence)) if k in keep]].astype(int)
        w = self._confidence if weights is None else [float(v) for v in weights]
        if len(w) != len(self._presence):
            raise ValueError(f"{len(w)} weights for {len(self._presence)} presence points")
        pts, y = pts[rows], y[rows] * np.r_[np.ones(n_zero), [w[k] for k in range(len(self._presence)) if k in keep]]
        if len(y) == 0 or not (y > 0).any():
            return np.zeros((self.grid.ny, self.grid.nx))
        c = self.config
        k_xx = c.signal_var * np.exp(-_sq_dist(pts, pts) / (2 * c.length_scale_m ** 2))
        alpha = np.linalg.solve(k_xx + (c.noise_var + 1e-8) * np.eye(len(y)), y)
        k_gx = c.signal_var * np.exp(-_sq_dist(self._grid_points, pts) / (2 * c.length_scale_m ** 2))
        return (k_gx @ alpha).reshape(self.grid.ny, self.grid.nx)

    # -- queries on the cached grids ----------------------------------------------------------
    def mean_at(self, xy) -> np.ndarray:
        j, i = self.grid.index_of(xy)
        return self.mean[j, i]

    def var_at(self, xy) -> np.ndarray:
        j, i = self.grid.index_of(xy)
        return self.var[j, i]

    def max_mean_within(self, xy, radius: float) -> float:
        """Largest posterior mean over grid cells within `radius` of xy (the cell of xy included)."""
        x, y = float(xy[0]), float(xy[1])
        d2 = (self._grid_points[:, 0] - x) ** 2 + (self._grid_points[:, 1] - y) ** 2
        near = d2 <= radius * radius
        own = float(self.mean_at((x, y))[0])
        return max(own, float(self.mean.ravel()[near].max())) if near.any() else own

    @property
    def prior_var(self) -> float:
        return self.config.signal_var + self.config.noise_var

    def in_bounds(self, xy, margin: float = 0.0) -> bool:
        (xmin, xmax), (ymin, ymax) = self.bounds
        return bool(xmin - margin <= xy[0] <= xmax + margin and ymin - margin <= xy[1] <= ymax + margin)


def half_level_radius(config: MapConfig, fraction: float) -> float:
    """Distance from an isolated presence point (no other observation near) at which the posterior
    mean falls to fraction * 7: the radius of the blob one alarm draws above that level.
    Peak 7 s2 / (s2 + noise), falling as exp(-r^2 / 2 l^2). 0 if the peak is below the level."""
    peak = PRESENCE * config.signal_var / (config.signal_var + config.noise_var)
    level = fraction * PRESENCE
    if not 0 < level < peak:
        return 0.0
    return float(config.length_scale_m * np.sqrt(2.0 * np.log(peak / level)))


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of p (n, 2) to the segment a-b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-18), 0.0, 1.0)
    return np.hypot(*(p - (a + t[:, None] * ab)).T)


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
