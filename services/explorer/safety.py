"""Safety rule of the explorer: never penetrate, or rake through, where an object is likely.

Pure library (numpy, scipy.ndimage). All checks read the presence map's cached grids.

Rule (onboard autonomy must never hit what it looks for):
- "Likely object": posterior mean > LIKELY_FRACTION * 7 (= 2.1; deliberately below the 3.5 outline
  threshold, so safety is more conservative than the estimate), or a cell enclosed by such cells.
- Penetration at p is allowed only if (a) p is in the search area, (b) no likely-object cell lies
  within `sensing_radius` of p, and (c) p is not in the unexplored "shadow" of a proximity point:
  an alarm at x_p while raking along u says an object is within sensing range AHEAD of x_p, but
  not how far it extends, so the capsule x_p -> x_p + shadow_length*u (radius sensing_radius) is
  denied while the GP variance there is still above `explored_var_fraction` of the prior (a place
  that has been raked is known free even if it is behind an alarm).
- A rake (always run with the detector armed) may explore TOWARD a likely region but not through
  it: its goal is clipped to the last axis point whose swept area (the spiral's circle of radius
  CR beside the axis, or the line itself) is still below the likely threshold and inside the
  search area. The search area is kept away from the container walls on purpose (text S8: the
  walls load the failure wedge like an object), so a band leaving it counts as a likely region:
  the rod stays where an alarm means an object. Every alarm's segment from its stop to its
  presence point (the sensed surface) counts as likely for rakes within `alarm_capsule_m`, whatever
  the mean there (docs/explorer.md, "Alarm capsules"). A rake starting in
  a likely region (right after an alarm) is allowed only if it leaves it within sensing_radius of
  travel. Rakes shorter than `min_rake_m` after clipping are denied.
- Blind stretch: the GRAINS detector scores nothing before its first training window is full
  (start skip + window samples: 40 s, i.e. `blind_m` of axis advance, 8.6 cm for a CR 2 cm,
  AV 1 cm spiral at MV 0.3; a warm-started calibration: 3 revolutions, 3 cm). A rake may therefore only begin on ground already known free: the
  band its first `blind_m` sweeps must be explored (GP variance below `explored_var_fraction` of
  the prior) and not on a likely object (next to one is fine: the rod only occupies its band), and
  the rake must reach `min_rake_m` past the blind
  stretch. Only the explorer's very first rake from x_init is exempt (the paper's assumption that
  x_init is free, extended to that one rake's blind stretch); later rakes from x_init are not (in
  the cassia bench a restart fan from x_init swept its box, 9 cm away, blind and hit it).
  `blind_m` = 0 turns the rule off (an oracle detector).
- Free margin (`free_frame`): the paper sets the search area inside the sandbox, away from its
  walls, and states that the buried objects lie in the search area (text S8). Ground outside the
  search area but inside `free_frame` (the container's inner walls moved in by a wall clearance)
  is therefore assumed object-free, like x_init: a rake may penetrate there and run its blind
  stretch there, so that the detector is scoring when the rod enters the search area. This is
  what lets a rake approach an object from any side (with straight spiral rakes of one width, a
  blind stretch on raked ground only admits continuations of earlier rakes). Once a rake has
  entered the search area, leaving it again still counts as a likely region (the walls' wedge).
  `free_frame` None: nothing outside the search area is assumed free.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .presence_map import PRESENCE, PresenceMap, segment_distance

LIKELY_FRACTION = 0.3
ROD_RIM_M = 0.0035        # the rod's radius (5 mm) less 1.5 mm: 1 cm path chords cut 0.6 mm into a CR 2 cm loop
RAKED_RASTER_M = 0.001    # cell of the raked-ground distance raster (near_raked's exact prefilter)
BLIND_CHUNK = 16          # rod positions in the first batch of blind-stretch checks (then doubling; early exit between)
_RING8 = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)      # the swept circle's 8 probes (_probes)
_ANG8 = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
# the rod's centre and 8 rim points (blind_stretch_free)
_ROD_DISC = np.vstack([[0.0, 0.0], ROD_RIM_M * np.column_stack([np.cos(_ANG8), np.sin(_ANG8)])])
_LINSPACE: dict[int, np.ndarray] = {}
_ROD_OFFSETS: dict[tuple, tuple[np.ndarray, np.ndarray | None]] = {}


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class Shadow:
    """Region ahead of a proximity point x_p along the unit rake direction u."""
    xp: tuple[float, float]
    u: tuple[float, float]


@dataclass
class SafetyPolicy:
    sensing_radius: float = 0.03
    likely_fraction: float = LIKELY_FRACTION
    shadow_length: float = 0.12
    explored_var_fraction: float = 0.5
    min_rake_m: float = 0.02
    axis_step_m: float = 0.005
    blind_m: float = 0.0
    # A blind rod position is on raked ground if its whole disc (centre and 8 rim points) lies in
    # the earlier rod's swept discs: each point within swept_radius_m (the rod radius) of an earlier
    # rod position (the 1 cm path samples, densified along their chords). Raked ground is known
    # free exactly where the rod swept, and it may pass an object by a millimetre (the spiral senses
    # little sideways): testing the centre only against 5 mm let a restart's blind stretch run 5 mm
    # beside an earlier band that had passed the sandbox brick 1 mm away, and it hit it.
    swept_radius_m: float = 0.005
    av: float = 0.01                 # spiral advance per turn (the blind rod path)
    free_frame: tuple[tuple[float, float], tuple[float, float]] | None = None
    shadows: list[Shadow] = field(default_factory=list)
    # Where an alarm put the object (the stop -> its presence point, along the heading at the stop)
    # stays likely for rakes within this radius (m), whatever the map's mean says there: the rake's
    # own zeros behind the stop pull the mean down, and a later band from another side passed the
    # stop a few mm off and hit (cassia bench). 0 turns it off.
    alarm_capsule_m: float = 0.01
    capsules: list[tuple[tuple[float, float], tuple[float, float]]] = field(default_factory=list)

    # -- per-update precomputation --------------------------------------------------------------
    def refresh(self, pmap: PresenceMap, rake_mean: np.ndarray | None = None) -> None:
        """Derive the likely masks once per map update: penetrations from the map's mean (every
        alarm), rakes from `rake_mean` if given (the explorer's confirmed alarms), else the same."""
        self._map = pmap
        likely = ndimage.binary_fill_holes(pmap.mean > self.likely_fraction * PRESENCE)
        self._near_likely = ndimage.binary_dilation(likely, structure=_disc(self.sensing_radius, pmap.grid.dx))
        if rake_mean is not None:
            likely = ndimage.binary_fill_holes(np.asarray(rake_mean) > self.likely_fraction * PRESENCE)
        self._likely = likely | self._capsule_mask(pmap.grid)
        raked = pmap.raked_points
        self._raked_tree = cKDTree(raked) if len(raked) else None
        self._update_raked_raster(pmap)

    def near_raked(self, pts, radius: float) -> np.ndarray:
        """Per point: an already raked path (as of the last refresh) passes within radius."""
        p = np.atleast_2d(np.asarray(pts, dtype=float))
        if self._raked_tree is None:
            return np.zeros(len(p), dtype=bool)
        if radius == self.swept_radius_m and getattr(self, "_rr", None) is not None:
            return self._near_swept(p)
        d, _ = self._raked_tree.query(p, distance_upper_bound=radius)
        return np.isfinite(d)

    # -- raked-ground raster: an exact prefilter of near_raked(swept_radius_m) -----------------------
    # Cell centres c every RAKED_RASTER_M hold D(c), the distance to the nearest raked point (inf
    # beyond swept_radius_m + 2 cells). A point q of cell c is within |q - c| <= half a diagonal of
    # it, so D(c) + that < r says "near" and D(c) - that > r "not near" for certain; only the thin
    # band between asks the KD-tree. The raster grows with the raked paths (one KD query of the new
    # path's cells per rake), so the blind-stretch checks mostly cost an array lookup.
    def _update_raked_raster(self, pmap: PresenceMap) -> None:
        paths = pmap.raked_paths
        h = RAKED_RASTER_M
        rr = getattr(self, "_rr", None)
        if rr is None or rr["map"] is not pmap or rr["done"] > len(paths):
            frame = self.free_frame if self.free_frame is not None else pmap.bounds
            pad = 0.03
            x0, y0 = frame[0][0] - pad, frame[1][0] - pad
            nx = int(np.ceil((frame[0][1] + pad - x0) / h)) + 1
            ny = int(np.ceil((frame[1][1] + pad - y0) / h)) + 1
            rr = self._rr = {"map": pmap, "done": 0, "x0": x0, "y0": y0, "d": np.full((ny, nx), np.inf)}
        d = rr["d"]
        reach = self.swept_radius_m + 2 * h
        for path in paths[rr["done"]:]:
            if len(path) == 0:
                continue
            lo = np.floor((path.min(axis=0) - reach - (rr["x0"], rr["y0"])) / h).astype(int)
            hi = np.ceil((path.max(axis=0) + reach - (rr["x0"], rr["y0"])) / h).astype(int)
            i0, j0 = max(lo[0], 0), max(lo[1], 0)
            i1, j1 = min(hi[0], d.shape[1] - 1), min(hi[1], d.shape[0] - 1)
            if i1 < i0 or j1 < j0:
                continue
            gx, gy = np.meshgrid(rr["x0"] + h * np.arange(i0, i1 + 1), rr["y0"] + h * np.arange(j0, j1 + 1))
            dist, _ = cKDTree(path).query(np.column_stack([gx.ravel(), gy.ravel()]), distance_upper_bound=reach)
            sub = d[j0:j1 + 1, i0:i1 + 1]
            np.minimum(sub, dist.reshape(sub.shape), out=sub)
        rr["done"] = len(paths)

    def _near_swept(self, p: np.ndarray) -> np.ndarray:
        rr, h, r = self._rr, RAKED_RASTER_M, self.swept_radius_m
        d = rr["d"]
        i = np.rint((p[:, 0] - rr["x0"]) / h)
        j = np.rint((p[:, 1] - rr["y0"]) / h)
        inside = (i >= 0) & (i < d.shape[1]) & (j >= 0) & (j < d.shape[0])
        dc = np.full(len(p), np.nan)
        dc[inside] = d[j[inside].astype(int), i[inside].astype(int)]
        # the point's offset from its cell centre, exactly (not a bound): tighter than half a diagonal
        off = np.hypot(p[:, 0] - (rr["x0"] + h * i), p[:, 1] - (rr["y0"] + h * j)) + 1e-12
        near = dc + off < r
        unsure = ~(near | (dc - off > r))         # nan (outside the raster) is unsure too
        if unsure.any():
            dist, _ = self._raked_tree.query(p[unsure], distance_upper_bound=r)
            near[unsure] = np.isfinite(dist)
        return near

    @property
    def likely_mask(self) -> np.ndarray:
        return self._likely

    def add_capsule(self, stop, presence) -> None:
        """Keep the segment stop -> presence point (and alarm_capsule_m around it) likely for rakes."""
        self.capsules.append(((float(stop[0]), float(stop[1])), (float(presence[0]), float(presence[1]))))

    def _capsule_mask(self, grid) -> np.ndarray:
        mask = np.zeros((grid.ny, grid.nx), dtype=bool)
        if self.alarm_capsule_m <= 0 or not self.capsules:
            return mask
        pts = grid.points()
        for a, b in self.capsules:
            near = segment_distance(pts, np.asarray(a), np.asarray(b)) <= self.alarm_capsule_m
            mask |= near.reshape(grid.ny, grid.nx)
        return mask

    def add_shadow(self, xp, u) -> None:
        u = np.asarray(u, dtype=float)
        n = float(np.hypot(*u))
        if n > 0:
            self.shadows.append(Shadow((float(xp[0]), float(xp[1])), (float(u[0] / n), float(u[1] / n))))

    def in_shadow(self, xy) -> bool:
        p = np.asarray(xy, dtype=float)
        for s in self.shadows:
            d = p - np.asarray(s.xp)
            t = float(np.clip(d @ np.asarray(s.u), 0.0, self.shadow_length))
            if np.hypot(*(d - t * np.asarray(s.u))) <= self.sensing_radius:
                return True
        return False

    # -- checks -------------------------------------------------------------------------------
    def in_free_margin(self, pts) -> np.ndarray:
        """Per point: outside the search area but inside `free_frame` (assumed object-free)."""
        p = np.atleast_2d(np.asarray(pts, dtype=float))
        if self.free_frame is None:
            return np.zeros(len(p), dtype=bool)
        (fx0, fx1), (fy0, fy1) = self.free_frame
        in_frame = (p[:, 0] >= fx0) & (p[:, 0] <= fx1) & (p[:, 1] >= fy0) & (p[:, 1] <= fy1)
        return in_frame & ~self._in_area(p)

    def _in_area(self, p: np.ndarray) -> np.ndarray:
        (xmin, xmax), (ymin, ymax) = self._map.bounds
        tol = self._map.grid.dx / 2
        return (p[:, 0] >= xmin - tol) & (p[:, 0] <= xmax + tol) & (p[:, 1] >= ymin - tol) & (p[:, 1] <= ymax + tol)

    def check_penetration(self, xy) -> Verdict:
        pmap = self._map
        if not pmap.in_bounds(xy) and not self.in_free_margin(xy)[0]:
            return Verdict(False, "outside the search area and its free margin")
        j, i = pmap.grid.index_of(xy)
        if self._near_likely[j[0], i[0]]:
            return Verdict(False, "object likely within sensing radius")
        if self.in_shadow(xy) and float(pmap.var_at(xy)[0]) > self.explored_var_fraction * pmap.prior_var:
            return Verdict(False, "unexplored shadow of a proximity point")
        return Verdict(True)

    def _axis(self, start, goal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, g = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        length = float(np.hypot(*(g - s)))
        n_pts = max(2, int(np.ceil(length / self.axis_step_m)) + 1)
        return s, g, s + np.linspace(0.0, 1.0, n_pts)[:, None] * (g - s)

    def swept_likely(self, start, goal, kind: str, cr: float) -> tuple[np.ndarray, np.ndarray]:
        """Axis points start->goal and whether each one's swept area touches a likely cell or
        leaves the search area (before the band first lies wholly inside the area, the free
        margin does not count as leaving it: the approach from outside)."""
        axis, hit, _ = self._swept_many(np.asarray(start, dtype=float), np.asarray(goal, dtype=float)[None, :], kind, cr)
        return axis, hit

    def _swept_many(self, s: np.ndarray, goals: np.ndarray, kind: str, cr: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """swept_likely of the rakes s->goal for every goal at once: (axis points, hit) of all the
        rakes concatenated, and the offsets (len(goals) + 1) of each rake's points in them. Every
        point is computed with the same float operations as the one-rake version (same decisions)."""
        grid = self._map.grid
        d = goals - s
        lengths = np.hypot(d[:, 0], d[:, 1])
        n_pts = [max(2, int(np.ceil(float(n) / self.axis_step_m)) + 1) for n in lengths]
        offsets = np.concatenate([[0], np.cumsum(n_pts)])
        rake = np.repeat(np.arange(len(goals)), n_pts)
        t = np.concatenate([_linspace01(n) for n in n_pts])
        axis = s + t[:, None] * d[rake]
        # probes (_probes): the axis, and for a spiral 8 points of the circle it sweeps (radius CR,
        # centred CR to the left of the axis); a zero-length rake has only its axis
        probes = [axis]
        swept = np.zeros(len(axis), dtype=bool)
        if kind == "spiral":
            swept = (lengths != 0)[rake]
            if swept.any():
                u = (d / np.where(lengths == 0, 1.0, lengths)[:, None])[rake]   # 0 for a zero-length rake
                left = np.column_stack([-u[:, 1], u[:, 0]])
                centre = axis + left * cr
                probes += [centre + cr * (np.cos(a) * u + np.sin(a) * left) for a in _RING8]
        pts = np.concatenate(probes)
        j, i = grid.index_of(pts)
        area = self._in_area(pts).reshape(len(probes), -1)
        margin = area | self.in_free_margin(pts).reshape(len(probes), -1)
        lik = (self._likely[j, i].reshape(len(probes), -1) & area)
        if len(probes) > 1:   # the circle's probes of a zero-length rake do not count
            lik[1:] &= swept
            area[1:] |= ~swept
            margin[1:] |= ~swept
        likely = lik.any(axis=0)
        inside = area.all(axis=0)
        in_margin = margin.all(axis=0)
        # a rake from inside the area has entered it at once; one from the margin once its band is in
        c = np.cumsum(inside)
        entered = (c - np.concatenate([[0], c[offsets[1:-1] - 1]])[rake]) > 0
        entered |= bool(self._in_area(s[None, :])[0])
        hit = likely | ~inside & (entered | ~in_margin)
        return axis, hit, offsets

    def blind_stretch_free(self, start, goal, kind: str, cr: float) -> bool:
        """True if the band swept by the first blind_m of start->goal is explored (a raked path
        within swept_radius_m of every rod position of the trochoid) and free (none on a likely
        cell). Next to
        a likely region is fine: the rod only occupies its band. Raked ground just outside the
        search area counts: the first rake from x_init may sweep such a band, and the detector
        raises nothing (no wall alarm) while blind. So does the free margin (`free_frame`)."""
        s, g = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        return bool(self._blind_free_many(s, g[None, :], kind, cr)[0])

    def _blind_free_many(self, s: np.ndarray, ends: np.ndarray, kind: str, cr: float) -> np.ndarray:
        """blind_stretch_free of s->end for every end at once. The rod positions are checked in
        path order, a chunk at a time, and a rake is dropped at its first failing chunk: most
        candidate directions leave raked ground within a few cm (same verdicts as all at once)."""
        d = ends - s
        lengths = np.hypot(d[:, 0], d[:, 1])
        free = np.ones(len(ends), dtype=bool)
        if self.blind_m <= 0:
            return free
        todo = np.flatnonzero(lengths != 0)
        grid = self._map.grid
        for adv in np.unique(np.minimum(lengths[todo], self.blind_m)):
            group = todo[np.minimum(lengths[todo], self.blind_m) == adv]
            along, across = _rod_offsets(float(adv), kind, cr, self.av)
            u = d[group] / lengths[group][:, None]
            left = np.column_stack([-u[:, 1], u[:, 0]])
            alive = np.arange(len(group))
            c0, size, m = 0, BLIND_CHUNK, len(along)
            while c0 < m and len(alive):
                c1, size = c0 + size, 2 * size      # most die in the first chunk: start small
                # the rod positions c0:c1 of the live rakes, as _rod_path computes them
                p = s + along[None, c0:c1, None] * u[alive, None, :]
                if across is not None:
                    p = p + across[None, c0:c1, None] * left[alive, None, :]
                c0 = c1
                a, c = p.shape[:2]
                flat = p.reshape(-1, 2)
                margin = self.in_free_margin(flat)
                j, i = grid.index_of(flat)
                bad = self._likely[j, i] & ~margin
                need = ~margin & ~bad
                if need.any():
                    disc = (flat[need][:, None, :] + _ROD_DISC[None, :, :]).reshape(-1, 2)
                    bad[need] = ~self.near_raked(disc, self.swept_radius_m).reshape(-1, len(_ROD_DISC)).all(axis=1)
                alive = alive[~bad.reshape(a, c).any(axis=1)]
            ok = np.zeros(len(group), dtype=bool)
            ok[alive] = True
            free[group] = ok
        return free

    def clip_rake(self, start, goal, kind: str = "spiral", cr: float = 0.02,
                  blind_rule: bool = True) -> tuple[float, float] | None:
        """The goal clipped to the safe part of start->goal, or None if the rake is denied.
        `blind_rule=False` skips the blind-stretch rule (the first rake from x_init only)."""
        return self.clip_rakes(start, [goal], kind, cr, blind_rule)[0]

    def clip_rakes(self, start, goals, kind: str = "spiral", cr: float = 0.02,
                   blind_rule: bool = True) -> list[tuple[float, float] | None]:
        """clip_rake of start->goal for every goal, in one pass (the planner scores ~160 candidate
        goals per start: one vectorised sweep and one batch of KD queries instead of a loop)."""
        s = np.asarray(start, dtype=float)
        goals = np.asarray(goals, dtype=float).reshape(-1, 2)
        out: list[tuple[float, float] | None] = [None] * len(goals)
        if len(goals) == 0:
            return out
        axis, hit, offsets = self._swept_many(s, goals, kind, cr)
        blind = blind_rule and self.blind_m > 0
        # Every rake at once (segment reductions, not a Python loop per goal): a rake starting on a
        # hit may step off it within the sensing radius (k = its first free point); it then runs to
        # the point before its first hit from k on (or to its goal).
        first, n = offsets[:-1], np.diff(offsets)
        rake = np.repeat(np.arange(len(goals)), n)
        pos = np.arange(len(hit)) - first[rake]
        big = np.iinfo(np.int64).max
        first_free = np.minimum.reduceat(np.where(hit, big, pos), first)
        starts_hit = hit[first]
        denied = starts_hit & ((first_free == big) | (first_free * self.axis_step_m > self.sensing_radius))
        k = np.where(starts_hit & ~denied, first_free, 0)
        entering = np.minimum.reduceat(np.where(hit & (pos >= k[rake]), pos, big), first)
        last = np.where(entering == big, n - 1, entering - 1)
        ok = ~denied & (last >= 0)
        end = axis[first + np.where(ok, last, 0)]
        d = end - axis[first]
        length = np.hypot(d[:, 0], d[:, 1])
        ok &= ~(length < self.min_rake_m)
        if blind:
            ok &= ~(length < self.blind_m + self.min_rake_m)
        kept = np.flatnonzero(ok)
        free = self._blind_free_many(axis[0], end[kept], kind, cr) if blind and len(kept) else np.ones(len(kept), bool)
        for r, f in zip(kept, free):
            if f:
                out[r] = (float(end[r, 0]), float(end[r, 1]))
        return out


def blind_advance_m(unscored_samples: int, kind: str, cr: float, av: float, mv: float, fs: float) -> float:
    """Axis advance of a rake before the detector scores its first sample (start skip + window)."""
    from shared.trajectory import period_prior_samples, speed_m_s

    if kind == "spiral":
        return unscored_samples / period_prior_samples(cr, av, mv, fs) * av
    return unscored_samples / fs * speed_m_s(mv)


def _probes(axis: np.ndarray, s: np.ndarray, g: np.ndarray, kind: str, cr: float) -> list[np.ndarray]:
    """Points standing for the area swept beside each axis point: the axis, and for a spiral
    8 points of the circle it sweeps (radius CR, centred CR to the left of the axis)."""
    length = float(np.hypot(*(g - s)))
    if kind != "spiral" or length == 0:
        return [axis]
    u = (g - s) / length
    left = np.array([-u[1], u[0]])
    centre = axis + left * cr
    return [axis] + [centre + cr * (np.cos(a) * u + np.sin(a) * left)
                     for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]


def _linspace01(n: int) -> np.ndarray:
    """np.linspace(0.0, 1.0, n), cached (read-only): the axis fractions of an n-point rake."""
    t = _LINSPACE.get(n)
    if t is None:
        t = _LINSPACE[n] = np.linspace(0.0, 1.0, n)
        t.flags.writeable = False
    return t


def _rod_offsets(advance_m: float, kind: str, cr: float, av: float = 0.01,
                 step_m: float = 0.002) -> tuple[np.ndarray, np.ndarray | None]:
    """_rod_path's offsets along the axis and to its left (None: a straight rake), cached: the
    rod position k of a rake s->g is s + along[k] u + across[k] left, computed as _rod_path does."""
    key = (advance_m, kind, cr, av, step_m)
    hit = _ROD_OFFSETS.get(key)
    if hit is not None:
        return hit
    if kind != "spiral":
        out = (np.linspace(0.0, advance_m, max(2, int(advance_m / step_m) + 1)), None)
    else:
        theta = np.arange(0.0, 2 * np.pi * advance_m / av + 1e-12, step_m / cr)
        out = (av / (2 * np.pi) * theta + cr * np.sin(theta), cr * (1.0 - np.cos(theta)))
    if len(_ROD_OFFSETS) > 64:
        _ROD_OFFSETS.clear()
    _ROD_OFFSETS[key] = out
    return out


def _rod_path(s: np.ndarray, g: np.ndarray, advance_m: float, kind: str, cr: float,
              av: float = 0.01, step_m: float = 0.002) -> np.ndarray:
    """Rod positions (every ~step_m) over the first advance_m of a rake: the spiral's trochoid
    (shared.trajectory: along = av/2pi theta + CR sin theta, across = CR (1 - cos theta), to the
    left), or the axis."""
    u = (g - s) / float(np.hypot(*(g - s)))
    left = np.array([-u[1], u[0]])
    if kind != "spiral":
        t = np.linspace(0.0, advance_m, max(2, int(advance_m / step_m) + 1))
        return s + np.outer(t, u)
    theta = np.arange(0.0, 2 * np.pi * advance_m / av + 1e-12, step_m / cr)
    along = av / (2 * np.pi) * theta + cr * np.sin(theta)
    across = cr * (1.0 - np.cos(theta))
    return s + np.outer(along, u) + np.outer(across, left)


def _disc(radius: float, dx: float) -> np.ndarray:
    r = int(np.ceil(radius / dx))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) * dx * dx <= radius * radius + 1e-12
