"""BPES workflow (paper fig. S4 / text S8) as a pure state machine, plus a raster baseline.

Pure library: a planner never moves anything. `next_action()` returns what to do (a `Rake` or
`Done`); the caller executes it (the arm service, or `run_exploration` against an in-process
`RakeWorld`) and hands the result back with `report(RakeOutcome)`.

Explorer rules (text S8, with the choices this implementation makes explicit):
1. x_init is assumed object-free: the first rake penetrates there and heads for a random goal in
   the search area (at least `min_first_goal_m` away).
2. Rake reaches its goal without jamming: a 0 at every ~1 cm raked sample; the probe stays in the
   GM; next start = current position, next goal = the EI suggestion of bayes_opt.
3. Jamming alarm on a forward rake: the arm stops; a 7 at the stop x_p (samples within 5 mm of the
   stop are not recorded as 0). Start and goal are swapped: the penetration candidate x_e is the
   previous goal, pushed along x_p->goal to at least shadow_length + sensing_radius + 1 cm past x_p
   (the safety shadow; clipped to the search area) and the new goal is the previous start. The
   probe leaves the GM, moves overhead, penetrates at x_e and rakes back towards x_p's side.
4. Penetration at x_e fails (or x_e fails the safety check): x_e moves `step_m` towards the goal;
   once x_e is within `xp_range_m` of x_p the swap is abandoned and the explorer restarts (rule 6).
5. Alarm on the swapped (return) rake: the object is bracketed on that line; a 7 is recorded and
   the explorer restarts (rule 6) instead of ping-ponging on the same line.
6. Restart: leave the GM and penetrate at x_init (restart="init", the paper's choice) or at one
   of the `restart_pool` safe, already raked points nearest to the probe (restart="nearest",
   default: a raked point is physically known free), the one whose rake scores best (below).
Goals: the EI suggestion of bayes_opt, clipped by the safety rule, if at least `keep_fraction` of
the rake survives the clip; otherwise the candidate goal (random grid cells) whose clipped rake has
the largest EI summed along its swept axis - a slide, not travel, is the budget.
Every goal and penetration point passes `SafetyPolicy` (services/explorer/safety.py): a goal is
clipped so the swept band stops at the edge of a likely-object region (the detector is armed, so
exploring towards it is allowed, traversing it is not); an unsafe penetration is never commanded.
A slide is one penetrated rake, start to stop/goal; `max_slides` bounds them, and `max_actions`
(penetration attempts included) bounds the loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from scipy.stats import norm

from .outline import OUTLINE_FRACTION, object_mask, outlines
from .presence_map import PRESENCE, MapConfig, PresenceMap, half_level_radius
from .safety import SafetyPolicy
from shared.map_grid import round_cells, round_xy

XY = tuple[float, float]
# Expected sensing range per material: rod centre to object surface at a GRAINS alarm (MV 0.3,
# CR 2 cm, AV 1 cm, 4 cm deep). Sand: median gap at the stop of SimWorld alarms near objects,
# 2.7 cm, + the rod radius 0.5 cm, rounded to 3 cm; the others scaled by their jamming length
# against sand's (services/sim/materials.py). The value of ExplorerConfig.presence_offset_m.
PRESENCE_OFFSET_M = {"sand": 0.03, "cat_litter": 0.032, "cassia_seed": 0.02, "soybean": 0.013}
# Restart candidates scanned (nearest first) for `restart_pool` that admit a rake: with a blind
# stretch only points deep inside raked ground do, often far from the probe.
RESTART_SCAN = 60
# With a blind stretch a rake must start along raked ground: besides random cells, goals on the
# area's edge every 360/N_EDGE_DIRECTIONS degrees around the start (the admissible cone is narrow).
N_EDGE_DIRECTIONS = 24
OUTLINE_RUN_STEP_M = 0.002   # sampling of the free run ahead of a presence point (outline_points)
MIN_PATH_EI = 1e-3     # EI summed along a rake (target units x m) below which it explores nothing new


@dataclass(frozen=True)
class Rake:
    """Rake from start towards goal with the detector armed; penetrate first if penetrate_at."""
    start: XY
    goal: XY
    kind: Literal["spiral", "linear"] = "spiral"
    penetrate_at: XY | None = None
    reason: str = ""


@dataclass(frozen=True)
class Done:
    reason: str


Action = Rake | Done


@dataclass(frozen=True)
class RakeOutcome:
    """What the world reports for one Rake action.

    penetrated: False if the penetration at penetrate_at failed (nothing was raked then).
    alarm: jamming detected (the arm stopped at stop_xy). path_xy_samples: positions every ~1 cm
    of raking, start to stop. collided: the probe touched an object (must never happen).
    heading: unit direction of the probe's motion at the stop (the jamming wedge faces it), if known.
    """
    penetrated: bool
    alarm: bool
    stop_xy: XY
    path_xy_samples: list[XY] = field(default_factory=list)
    collided: bool = False
    heading: XY | None = None


class RakeWorld(Protocol):
    """Anything that can execute explorer actions: the oracle, the granular simulator, the arm."""

    def rake(self, start: XY, goal: XY, kind: str) -> RakeOutcome: ...

    def penetrate(self, xy: XY) -> bool: ...


@dataclass(frozen=True)
class ExplorerConfig:
    bounds: tuple[tuple[float, float], tuple[float, float]]
    x_init: XY
    max_slides: int = 20
    # Done as soon as the map holds this many outlines (a "find it" mission: the rest of the slide
    # budget is saved); 0 = rake the whole budget, mapping as much as it can.
    until_outlines: int = 0
    kind: Literal["spiral", "linear"] = "spiral"
    cr: float = 0.02                 # spiral radius used for the swept-band check
    step_m: float = 0.02             # x_e step towards the goal after a failed penetration
    xp_range_m: float = 0.04         # x_e this close to x_p: abandon the swap
    min_first_goal_m: float = 0.10
    restart: Literal["nearest", "init"] = "nearest"
    n_goal_candidates: int = 96
    keep_fraction: float = 0.5       # BO goal kept if the safety clip leaves this much of it
    restart_pool: int = 8            # restart points with an admissible rake scored (nearest first)
    max_actions_per_slide: int = 4
    # Where a 7 goes: the stop point advanced by this much along the heading at the stop (the
    # expected sensing range: rod centre to object surface, see PRESENCE_OFFSET_M), so presence
    # marks the object, not the probe's stop several cm before it. 0 = at the stop (the paper).
    presence_offset_m: float = 0.0
    # Where the outline puts a confirmed alarm's 7: a further outline_extent_m along the heading.
    # The 7 at the sensed surface draws a blob of radius half_level_radius (3.4 cm for the default
    # map) above the outline threshold, half of it on the rod's side, where the rod has just raked;
    # moved on by that radius, the blob one alarm draws starts at the surface it sensed and covers
    # what lies behind it. None = half_level_radius(map, OUTLINE_FRACTION). The map itself (EI and
    # safety) keeps every 7 at the surface: moving it would let rakes closer to the object.
    # Measured post hoc on 8 recorded explorations (20 slides, MV 0.2: sandbox seeds 0-3, cassia
    # and random1-3 at seed 0; the outline does not steer the rakes): mean IoU 0.326 with the 7 at
    # the surface, 0.380 moved on by the radius, 0.373 moved at most half the free run ahead
    # (outline_points) with confirmation on either point (0.389 on the outline points only, but
    # that split the demo's pair of alarms, 7 cm apart at the surface). Two brick-free sandbox
    # explorations raised no alarm at all.
    outline_extent_m: float | None = None
    # Outline evidence (EI and safety use every alarm; the outline only alarms that pass these):
    # an alarm is confirmed when another alarm, from a rake approaching at least
    # confirm_angle_deg away from its heading, put its 7 or its outline point (outline_points)
    # within confirm_radius_m of this one's (one object's size: bench objects are 4-8 cm). A false
    # alarm (fresh wake, a grain-collision burst) is not repeated from another direction; an object
    # is. Alarms raised with the rod within wall_influence_m of the container (`container`, the
    # sandbox's inner walls, None = unknown) are the wall's (its failure wedge reaches ~2 rake
    # depths) and never outline anything.
    # Wake exits: loosened (raked) ground drags ~35 % less than undisturbed ground, so a rod leaving
    # an earlier rake's band sees its force step up by half within a revolution, which the detector
    # cannot tell from jamming (measured: 8 of 15 object-free rakes crossing a band alarmed, most
    # just past it). An alarm whose rod was on earlier raked ground (within wake_radius_m of it)
    # during the last wake_lookback_m of axis advance is a "wake alarm": its 7 enters the map
    # (safety and EI treat it as any alarm: it may be an object) but two wake alarms never confirm
    # each other for the outline. 0 turns it off.
    wake_lookback_m: float = 0.03
    wake_radius_m: float = 0.01
    explore_unconfirmed: bool = False   # rakes may explore into unconfirmed alarms (_Planner._refresh)
    confirm_radius_m: float = 0.08
    confirm_angle_deg: float = 20.0
    container: tuple[tuple[float, float], tuple[float, float]] | None = None
    wall_influence_m: float = 0.08
    # Free margin (safety.py): with `container` known, the ground between the search area and the
    # walls moved in by wall_clearance_m is assumed object-free (the paper puts the objects inside
    # the search area). The rod centre keeps wall_clearance_m from the walls (its surface 5 mm;
    # the sim profile's arm workspace ends 8 mm from the bed's edges: the swept-band check samples
    # the spiral's circle at 8 points, up to 1.5 mm inside the true circle). 2.5 cm, measured: the
    # margin's run-ups no longer fit the blind stretch (sandbox IoU 0.19 and 0.0 on two seeds).
    free_margin: bool = True
    wall_clearance_m: float = 0.01
    margin_spacing_m: float = 0.02   # restart candidates along the free margin, this far apart
    # Longest rake (start to goal; 0 = no limit). The detector's threshold grows with the length it
    # scores (one calibrated false-alarm rate per rake), so a long rake senses later: unlimited
    # rakes through the sandbox (to 35 cm) at MV 0.2 reached an object undetected in 2 of 3 bench
    # seeds; 20 cm: none, and the best IoU (15 cm: lower IoU, more slides spent on short moves).
    max_rake_m: float = 0.20
    seed: int = 0
    map: MapConfig = MapConfig()


def free_frame(config: ExplorerConfig) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The container moved in by the wall clearance, if the free margin is in use."""
    if not config.free_margin or config.container is None:
        return None
    (x0, x1), (y0, y1) = config.container
    c = config.wall_clearance_m
    return ((x0 + c, x1 - c), (y0 + c, y1 - c))


def _dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def _xy(p) -> XY:
    return (float(p[0]), float(p[1]))


class _Planner:
    """Shared bookkeeping: map, safety, budgets, observations, serialisation."""

    def __init__(self, config: ExplorerConfig, safety: SafetyPolicy | None = None):
        self.config = config
        self.map = PresenceMap(config.bounds, config.map, seed=config.seed)
        self.safety = safety if safety is not None else SafetyPolicy()
        if self.safety.free_frame is None:     # the config says where the free margin is
            self.safety.free_frame = free_frame(config)
        self.rng = np.random.default_rng(config.seed)
        self.slides_done = 0
        self.actions_done = 0
        self.collisions = 0
        self.failed_penetrations: list[XY] = []
        self.paths: list[list[XY]] = []
        self.planned: list[tuple[XY, XY]] = []   # (start, goal) of every slide, as planned
        self.alarm_headings: list[XY] = []       # unit approach direction of each presence point
        self.alarm_stops: list[XY] = []
        self.wake_alarm: list[bool] = []         # per presence point: raised just after raked ground
        self._refresh()
        self._pending: Action | None = None

    @property
    def max_actions(self) -> int:
        return self.config.max_slides * self.config.max_actions_per_slide

    def _refresh(self) -> None:
        self.map.update()
        # explore_unconfirmed: rakes (armed, scoring) may explore into an unconfirmed alarm's
        # region, as the issue allows; a real object alarms again, a false alarm is refuted by
        # zeros. Off by default: at MV 0.2 it raised the sandbox IoU (0.0 -> 0.40 and 0.34 on two
        # seeds) but two bench rakes (cassia, random2) reached an object undetected. Penetrations
        # keep every alarm's region either way (safety.py).
        self.safety.refresh(self.map)
        if self.config.explore_unconfirmed:   # confirmation reads the refreshed raked ground
            # the confirmed 7s where the map has them, at the sensed surface (not the outline's)
            self.safety.refresh(self.map, rake_mean=self.map.estimate_mean(self.confirmed_presence()))

    def next_action(self) -> Action:
        if self.slides_done >= self.config.max_slides:
            self._pending = Done("slide budget used")
        elif self.actions_done >= self.max_actions:
            self._pending = Done("action budget used")
        elif self._pending is None:
            self._pending = self._plan_first()
        return self._pending

    def _record(self, action: Rake, outcome: RakeOutcome) -> None:
        """Observations of a penetrated rake: 0 every ~1 cm raked, 7 at an alarm stop."""
        self.slides_done += 1
        self.planned.append((_xy(action.start), _xy(action.goal)))
        self.collisions += int(outcome.collided)
        samples = [s for s in outcome.path_xy_samples
                   if not outcome.alarm or _dist(s, outcome.stop_xy) > 0.005]
        self.paths.append([_xy(p) for p in outcome.path_xy_samples] + [_xy(outcome.stop_xy)])
        wake = outcome.alarm and self.left_raked_ground(action, outcome)
        self.map.add_absence(samples if samples else np.zeros((0, 2)))
        self.map.add_raked_path(samples)
        if outcome.alarm:
            self.wake_alarm.append(bool(wake))
            self.map.add_presence(self.presence_point(action, outcome))
            u = outcome.heading if outcome.heading is not None else np.subtract(action.goal, action.start)
            n = max(float(np.hypot(*u)), 1e-12)
            self.alarm_headings.append((float(u[0] / n), float(u[1] / n)))
            self.alarm_stops.append(_xy(outcome.stop_xy))
            self.safety.add_shadow(outcome.stop_xy, np.subtract(action.goal, action.start))
        self._refresh()

    def left_raked_ground(self, action: Rake, outcome: RakeOutcome) -> bool:
        """The rod was on earlier rakes' ground within the last wake_lookback_m of axis advance
        before the alarm (call before this rake's own path is added)."""
        c = self.config
        if c.wake_lookback_m <= 0 or not outcome.path_xy_samples:
            return False
        u = np.subtract(action.goal, action.start)
        u = u / max(float(np.hypot(*u)), 1e-12)
        path = np.asarray(outcome.path_xy_samples + [outcome.stop_xy], dtype=float)
        along = (path - np.asarray(action.start)) @ u
        recent = path[along >= along[-1] - c.wake_lookback_m]
        return bool(self.safety.near_raked(recent, c.wake_radius_m).any())

    def presence_point(self, action: Rake, outcome: RakeOutcome) -> XY:
        """Where an alarm's 7 is recorded: the stop advanced by presence_offset_m along the heading
        at the stop (the rake axis if unknown), kept inside the search area."""
        off = self.config.presence_offset_m
        u = outcome.heading if outcome.heading is not None else np.subtract(action.goal, action.start)
        n = float(np.hypot(*u))
        if off <= 0 or n == 0:
            return _xy(outcome.stop_xy)
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        p = np.asarray(outcome.stop_xy, dtype=float) + off * np.asarray(u, dtype=float) / n
        return (float(np.clip(p[0], xmin, xmax)), float(np.clip(p[1], ymin, ymax)))

    def report(self, outcome: RakeOutcome) -> None:
        action = self._pending
        if not isinstance(action, Rake):
            raise RuntimeError("report() without a pending Rake from next_action()")
        self.actions_done += 1
        if not outcome.penetrated:   # a continuation re-penetrates at its start on an arm that retracts
            self.failed_penetrations.append(_xy(action.penetrate_at if action.penetrate_at is not None
                                                else action.start))
            self._pending = self._after_failed_penetration(action)
            return
        self._record(action, outcome)
        n = self.config.until_outlines
        if n > 0 and len(self.outlines()) >= n:
            self._pending = Done(f"outlined: {n} outline(s) after {self.slides_done} slide(s)")
            return
        self._pending = self._after_rake(action, outcome)

    # -- estimate and serialisation -----------------------------------------------------------
    def near_wall(self, xy) -> bool:
        box = self.config.container
        if box is None:
            return False
        (x0, x1), (y0, y1) = box
        return min(xy[0] - x0, x1 - xy[0], xy[1] - y0, y1 - xy[1]) < self.config.wall_influence_m

    def confirmed_presence(self, points: list[XY] | None = None) -> list[int]:
        """Indices of the presence points the outline uses (see ExplorerConfig: confirmation).
        Two alarms meet if their presence points (the sensed surfaces) or their outline points
        (`points`, default outline_points(): where each puts the object) lie within the radius:
        alarms from two sides of one object sense surfaces far apart but put it in one place."""
        c = self.config
        surface = self.map.presence_points
        inner = self.outline_points() if points is None else points
        ok = [not self.near_wall(s) for s in self.alarm_stops]
        cos_min = math.cos(math.radians(c.confirm_angle_deg))

        def meet(k: int, j: int) -> bool:
            return (ok[j] and j != k and not (self.wake_alarm[k] and self.wake_alarm[j])
                    and min(_dist(surface[k], surface[j]), _dist(inner[k], inner[j])) <= c.confirm_radius_m
                    and float(np.dot(self.alarm_headings[k], self.alarm_headings[j])) <= cos_min)
        return [k for k in range(len(surface)) if ok[k] and any(meet(k, j) for j in range(len(surface)))]

    def outline_points(self) -> list[XY]:
        """Each presence point moved further along its alarm's heading (inside the search area):
        where the outline's 7s go (see ExplorerConfig.outline_extent_m). The move is at most half
        the free run ahead (the stretch before ground a rod has raked, where no object is): two
        alarms bracketing a small object from opposite sides sensed surfaces close together, and
        moved the full extent each 7 would land on the other rake's zeros (the demo's two alarms
        then drew no outline at all)."""
        c = self.config
        extent = half_level_radius(c.map, OUTLINE_FRACTION) if c.outline_extent_m is None else c.outline_extent_m
        (xmin, xmax), (ymin, ymax) = c.bounds
        steps = np.arange(0.0, 2 * extent + 1e-9, OUTLINE_RUN_STEP_M)
        out = []
        for p, u in zip(self.map.presence_points, self.alarm_headings):
            p, u = np.asarray(p, dtype=float), np.asarray(u, dtype=float)
            move = extent
            if extent > 0:
                raked = self.safety.near_raked(p + steps[:, None] * u, self.safety.swept_radius_m)
                if raked.any():
                    move = min(extent, float(steps[int(np.argmax(raked))]) / 2)
            q = p + move * u
            out.append((float(np.clip(q[0], xmin, xmax)), float(np.clip(q[1], ymin, ymax))))
        return out

    def estimate_mean(self) -> np.ndarray:
        """The outline's posterior mean: every zero, confirmed presence points only, each at its
        outline point."""
        return self._estimate()[1]

    def _estimate(self) -> tuple[list[int], np.ndarray]:
        """(confirmed presence indices, outline mean), the outline points searched once."""
        points = self.outline_points()
        confirmed = self.confirmed_presence(points)
        return confirmed, self.map.estimate_mean(confirmed, points)

    def outlines(self) -> list[np.ndarray]:
        return outlines(self.estimate_mean(), self.map.grid)

    def object_mask(self) -> np.ndarray:
        return object_mask(self.estimate_mean())

    def map_update(self, encoding: Literal["list", "f16"] = "list") -> dict:
        """Plain-dict map message (the service wraps it in a pydantic model)."""
        pts, y = self.map.observations()
        confirmed, mean = self._estimate()
        polygons = outlines(mean, self.map.grid)
        if encoding == "list":
            mean, var = round_cells(self.map.mean).tolist(), round_cells(self.map.var).tolist()
        elif encoding == "f16":   # little-endian float16, row-major [ny, nx], as hex: ~4 chars/cell
            mean = self.map.mean.astype("<f2").tobytes().hex()
            var = self.map.var.astype("<f2").tobytes().hex()
        else:
            raise ValueError(f"unknown encoding {encoding!r}")
        return {
            "grid": self.map.grid.to_dict(),
            "encoding": encoding,
            "mean": mean,
            "var": var,
            "slides_done": self.slides_done,
            "max_slides": self.config.max_slides,
            "outlines": [round_xy(p).tolist() for p in polygons],
            "outline_threshold": OUTLINE_FRACTION * PRESENCE,
            "observations": int(len(y)),
            "presence_points": [list(p) for p in self.map.presence_points],
            "confirmed_presence": confirmed,
            "collisions": self.collisions,
        }

    # -- hooks --------------------------------------------------------------------------------
    def _plan_first(self) -> Action:
        raise NotImplementedError

    def _after_rake(self, action: Rake, outcome: RakeOutcome) -> Action:
        raise NotImplementedError

    def _after_failed_penetration(self, action: Rake) -> Action:
        raise NotImplementedError


def decode_grid(message: dict, key: str) -> np.ndarray:
    """The [ny, nx] array `key` ("mean"/"var") of a map_update() dict."""
    g = message["grid"]
    if message["encoding"] == "list":
        return np.asarray(message[key], dtype=float)
    return np.frombuffer(bytes.fromhex(message[key]), dtype="<f2").astype(float).reshape(g["ny"], g["nx"])


class Explorer(_Planner):
    """The BOA-guided pre-touch exploration strategy (BPES)."""

    def __init__(self, config: ExplorerConfig, safety: SafetyPolicy | None = None):
        super().__init__(config, safety)
        self.phase: Literal["explore", "return"] = "explore"
        self.position: XY | None = None      # probe in the GM here, or None (out of the GM)
        self.x_p: XY | None = None
        self.x_e: XY | None = None
        self.swap_goal: XY | None = None
        self.penetrations: list[XY] = []

    # -- goals --------------------------------------------------------------------------------
    def ei_grid(self) -> np.ndarray:
        """Eq. S10 on the cached grids (same formula bayes_opt maximises), for fallback goals."""
        std = np.sqrt(np.maximum(self.map.var, 1e-12))
        a = self.map.mean - self.map.y_max - self.config.map.xi
        z = a / std
        return a * norm.cdf(z) + std * norm.pdf(z)

    def _goal_from(self, start: XY, blind_rule: bool = True) -> tuple[XY | None, float]:
        """(goal, score) for a rake from start: the BO suggestion if the safety clip keeps at least
        `keep_fraction` of it, else the candidate rake with the largest EI summed along its clipped
        axis (the information a slide buys; a slide, not travel, is the budget)."""
        c = self.config
        ei = self.ei_grid()
        s = self.map.suggestion
        if s is not None and _dist(start, s) >= self.safety.min_rake_m:
            clipped = self._clip(start, s, c.kind, c.cr, blind_rule)
            # kept unless the clip leaves a rake that buys nothing (over already explored ground)
            score = self._path_ei(ei, start, clipped) if clipped is not None else 0.0
            if (clipped is not None and _dist(start, clipped) >= c.keep_fraction * _dist(start, s)
                    and score > MIN_PATH_EI):
                return clipped, score
        pts = self.map.grid.points()
        goals = list(pts[self.rng.choice(len(pts), size=min(c.n_goal_candidates, len(pts)), replace=False)])
        if self.safety.blind_m > 0:
            goals += self._along_path_goals(start) + self._edge_goals(start)
        best, best_score = None, -np.inf
        for g in goals:
            clipped = self._clip(start, g, c.kind, c.cr, blind_rule)
            if clipped is None:
                continue
            score = self._path_ei(ei, start, clipped)
            if score > best_score:
                best, best_score = clipped, score
        return best, best_score

    def _along_path_goals(self, start: XY) -> list[XY]:
        """With a blind stretch, a rake must begin on raked ground, which mostly means along an
        earlier rake: goals on the area's edge along (and against) every earlier rake's axis."""
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        out = []
        for path in self.paths:
            d = np.subtract(path[-1], path[0])
            n = float(np.hypot(*d))
            if n < self.safety.min_rake_m:
                continue
            for u in (d / n, -d / n):
                t = min(((hi - p) / du if du > 0 else (lo - p) / du) for p, du, lo, hi in
                        ((start[0], u[0], xmin, xmax), (start[1], u[1], ymin, ymax)) if abs(du) > 1e-12)
                if t > self.safety.min_rake_m:
                    out.append(_xy(np.asarray(start) + t * u))
        return out

    def _edge_goals(self, start: XY) -> list[XY]:
        """Points where rays from start, N_EDGE_DIRECTIONS evenly spaced, leave the search area."""
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        out = []
        for a in np.linspace(0.0, 2 * np.pi, N_EDGE_DIRECTIONS, endpoint=False):
            u = (math.cos(a), math.sin(a))
            t = min(((hi - p) / du if du > 0 else (lo - p) / du) for p, du, lo, hi in
                    ((start[0], u[0], xmin, xmax), (start[1], u[1], ymin, ymax)) if abs(du) > 1e-12)
            if t > self.safety.min_rake_m:
                out.append(_xy(np.asarray(start) + t * np.asarray(u)))
        return out

    def _path_ei(self, ei: np.ndarray, start: XY, goal: XY) -> float:
        n = max(2, int(_dist(start, goal) / self.safety.axis_step_m) + 1)
        axis = np.asarray(start) + np.linspace(0.0, 1.0, n)[:, None] * np.subtract(goal, start)
        if self.config.kind == "spiral":   # the swept circle's centre, CR left of the axis
            u = np.subtract(goal, start) / max(_dist(start, goal), 1e-12)
            axis = axis + np.array([-u[1], u[0]]) * self.config.cr
        axis = axis[self._inside(axis)]    # the free margin is not mapped: nothing to learn there
        j, i = self.map.grid.index_of(axis)
        return float(ei[j, i].sum() * self.safety.axis_step_m)

    def _inside(self, pts: np.ndarray) -> np.ndarray:
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        return (pts[:, 0] >= xmin) & (pts[:, 0] <= xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] <= ymax)

    def _plan_first(self) -> Action:
        c = self.config
        (xmin, xmax), (ymin, ymax) = c.bounds
        for _ in range(100):
            g = _xy(self.rng.uniform([xmin, ymin], [xmax, ymax]))
            clipped = self._clip(c.x_init, g, c.kind, c.cr, blind_rule=False)
            if _dist(g, c.x_init) >= c.min_first_goal_m and clipped is not None:
                return Rake(_xy(c.x_init), clipped, c.kind, penetrate_at=_xy(c.x_init), reason="first goal at random")
        return Done("no admissible first goal from x_init")

    # -- transitions --------------------------------------------------------------------------
    def _after_rake(self, action: Rake, outcome: RakeOutcome) -> Action:
        if action.penetrate_at is not None:
            self.penetrations.append(_xy(action.penetrate_at))
        if not outcome.alarm:
            self.phase = "explore"
            self.position = _xy(outcome.stop_xy)
            goal, _ = self._goal_from(self.position)
            if goal is not None:
                return Rake(self.position, goal, self.config.kind, reason="EI suggestion")
            return self._restart("no admissible goal from the current position")
        self.position = None   # after an alarm the probe leaves the GM
        if self.phase == "return":
            self.phase = "explore"
            return self._restart("alarm on the return rake: object bracketed")
        self.x_p = _xy(outcome.stop_xy)
        self.swap_goal = _xy(action.start)
        self.x_e = self._pushed_candidate(self.x_p, action.goal)
        self.phase = "return"
        return self._next_swap_attempt(first=True)

    def _after_failed_penetration(self, action: Rake) -> Action:
        if self.phase == "return":
            self.x_e = self._step_towards_goal(self.x_e)
            return self._next_swap_attempt(first=False)
        return self._restart("penetration failed at the restart point")

    def _pushed_candidate(self, x_p: XY, goal: XY) -> XY:
        """The previous goal, moved along x_p->goal out of the alarm's shadow, inside the area."""
        u = np.subtract(goal, x_p)
        n = float(np.hypot(*u))
        if n == 0:
            return _xy(goal)
        u = u / n
        reach = max(n, self.safety.shadow_length + self.safety.sensing_radius + 0.01)   # 1 cm clear of it
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        frame = self.safety.free_frame
        if frame is not None:   # out into the free margin: the rake back starts scored at the area
            cr = self.config.cr if self.config.kind == "spiral" else 0.0
            (xmin, xmax), (ymin, ymax) = ((frame[0][0] + cr, frame[0][1] - cr), (frame[1][0] + cr, frame[1][1] - cr))
            reach = np.inf
        t_max = np.inf
        for p, d, lo, hi in ((x_p[0], u[0], xmin, xmax), (x_p[1], u[1], ymin, ymax)):
            if d > 0:
                t_max = min(t_max, (hi - p) / d)
            elif d < 0:
                t_max = min(t_max, (lo - p) / d)
        return _xy(np.asarray(x_p) + u * min(reach, t_max))

    def _step_towards_goal(self, x_e: XY) -> XY:
        d = np.subtract(self.swap_goal, x_e)
        n = float(np.hypot(*d))
        return _xy(self.swap_goal) if n <= self.config.step_m else _xy(np.asarray(x_e) + d / n * self.config.step_m)

    def _next_swap_attempt(self, first: bool) -> Action:
        """Penetrate at x_e (stepping it towards the goal past unsafe points) or give up."""
        c = self.config
        for _ in range(1000):   # bounded: each step moves step_m towards swap_goal
            if _dist(self.x_e, self.x_p) <= c.xp_range_m or _dist(self.x_e, self.swap_goal) < self.safety.min_rake_m:
                self.phase = "explore"
                return self._restart("x_e reached the range of x_p")
            if self.safety.check_penetration(self.x_e).ok and not self._failed_near(self.x_e):
                goal = self._clip(self.x_e, self.swap_goal, c.kind, c.cr)
                if goal is not None:
                    why = "swap after alarm" if first else "penetration retry one step towards the goal"
                    return Rake(self.x_e, goal, c.kind, penetrate_at=self.x_e, reason=why)
            self.x_e = self._step_towards_goal(self.x_e)
        self.phase = "explore"
        return self._restart("no penetration candidate on the swap line")

    def margin_points(self) -> list[XY]:
        """Restart candidates in the free margin: every `margin_spacing_m` along two rings, the
        free frame's edge moved in by CR (the spiral sweeps CR around its start) and half-way
        between it and the search area (a longer run-up is not always admissible)."""
        frame = self.safety.free_frame
        if frame is None:
            return []
        (fx0, fx1), (fy0, fy1) = frame
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        cr = self.config.cr if self.config.kind == "spiral" else 0.0
        out: list[XY] = []
        outer = (fx0 + cr, fx1 - cr, fy0 + cr, fy1 - cr)
        mid = tuple((a + b) / 2 for a, b in zip(outer, (xmin, xmax, ymin, ymax)))
        for x0, x1, y0, y1 in (outer, mid):
            if not (x1 > x0 and y1 > y0):
                continue
            for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
                n = max(1, int(_dist(a, b) / self.config.margin_spacing_m))
                out += [_xy(np.asarray(a) + (np.asarray(b) - np.asarray(a)) * k / n) for k in range(n)]
        # not in the margin's corners: a rod circling near two walls trains the detector on their
        # wedge load, and its inflated sigma let two corner starts reach an object undetected
        def corner(p):
            return not (xmin <= p[0] <= xmax) and not (ymin <= p[1] <= ymax)
        return [p for p in out if self.safety.in_free_margin(p)[0] and not corner(p)]

    def target_points(self, k: int = 6, separation_m: float = 0.03) -> list[XY]:
        """Where the next slide should go: the bayes_opt EI suggestion and the `k` largest EI
        cells at least `separation_m` apart."""
        ei = self.ei_grid().ravel()
        pts = self.map.grid.points()
        out = [] if self.map.suggestion is None else [_xy(self.map.suggestion)]
        for idx in np.argsort(-ei):
            if len(out) > k or ei[idx] <= 0:
                break
            if all(_dist(pts[idx], q) >= separation_m for q in out):
                out.append(_xy(pts[idx]))
        return out

    def _through_goals(self, start: XY, targets: list[XY]) -> list[XY]:
        """Goals of rakes from start at each target: the target, and where the ray start->target
        leaves the search area (one slide explores as far as the safety clip lets it)."""
        (xmin, xmax), (ymin, ymax) = self.config.bounds
        out = []
        for t in targets:
            d = np.subtract(t, start)
            n = float(np.hypot(*d))
            if n < self.safety.min_rake_m:
                continue
            u = d / n
            far = min(((hi - p) / du if du > 0 else (lo - p) / du) for p, du, lo, hi in
                      ((start[0], u[0], xmin, xmax), (start[1], u[1], ymin, ymax)) if abs(du) > 1e-12)
            out.append(t)
            if far > n:
                out.append(_xy(np.asarray(start) + far * u))
        return out

    def _clip(self, start, goal, kind: str, cr: float, blind_rule: bool = True) -> XY | None:
        """The safety clip of start->goal, the goal first brought within max_rake_m of start."""
        d = _dist(start, goal)
        m = self.config.max_rake_m
        if m > 0 and d > m:
            goal = _xy(np.asarray(start) + (np.asarray(goal) - np.asarray(start)) * (m / d))
        return self.safety.clip_rake(start, goal, kind, cr, blind_rule)

    def _repeats(self, start: XY, goal: XY, tol_m: float = 0.01) -> bool:
        """A rake like one already raked (start and end within tol_m): a slide that learns nothing
        new (the EI at a clipped goal next to a likely region does not fall by raking up to it)."""
        return any(_dist(start, s) <= tol_m and _dist(goal, g) <= 2 * tol_m for s, g in self.planned)

    def _failed_near(self, xy: XY, radius: float = 0.01) -> bool:
        return any(_dist(xy, f) < radius for f in self.failed_penetrations)

    def restart_candidates(self) -> list[XY]:
        """Penetration points for a restart, best first (x_init first when restart == "init")."""
        c = self.config
        visited = [c.x_init] + self.penetrations + [p for path in self.paths for p in path]
        if c.restart == "init":
            order = [c.x_init] + self.penetrations[:1]
        else:
            here = self.paths[-1][-1] if self.paths else c.x_init
            # one raked point per 2 cm cell (first visited) is enough candidates and spreads them
            # over all raked ground, so the far ones that admit a blind stretch are scanned too
            cells: dict[tuple[int, int], XY] = {}
            for p in visited:
                cells.setdefault((int(p[0] // 0.02), int(p[1] // 0.02)), p)
            order = sorted(cells.values(), key=lambda p: _dist(p, here))
        return [_xy(p) for p in order]

    def _restart(self, why: str) -> Action:
        """Leave the GM; penetrate at the best safe candidate: the free margin's points, aimed at
        the EI targets (target_points), and the first `restart_pool` admissible raked points."""
        self.position = None
        best, best_score = None, -np.inf
        c = self.config
        margin = self.margin_points()
        if margin:
            ei = self.ei_grid()
            targets = self.target_points()
            for p in margin:
                if self._failed_near(p) or not self.safety.check_penetration(p).ok:
                    continue
                for g in self._through_goals(p, targets):
                    clipped = self._clip(p, g, c.kind, c.cr)
                    if clipped is None or self._repeats(p, clipped):
                        continue
                    score = self._path_ei(ei, p, clipped)
                    if score > best_score:
                        best, best_score = (p, clipped), score
        admissible = 0
        for p in self.restart_candidates()[:RESTART_SCAN]:
            if admissible >= self.config.restart_pool:
                break
            if self._failed_near(p) or not self.safety.check_penetration(p).ok:
                continue
            goal, score = self._goal_from(p)
            admissible += int(goal is not None)
            if goal is not None and score > best_score and not self._repeats(p, goal):
                best, best_score = (p, goal), score
        if best is None:
            return Done(f"no safe restart ({why})")
        return Rake(best[0], best[1], self.config.kind, penetrate_at=best[0], reason=f"restart: {why}")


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


def run_exploration(planner: _Planner, world: RakeWorld, max_steps: int = 1000, on_rake=None) -> dict:
    """Drive a planner against an in-process world until Done; returns a small summary.
    `on_rake(action, outcome, slides_before)` is called after every rake is reported (benchmarks)."""
    reason = "step cap"
    for _ in range(max_steps):
        action = planner.next_action()
        if isinstance(action, Done):
            reason = action.reason
            break
        if action.penetrate_at is not None and not world.penetrate(action.penetrate_at):
            planner.report(RakeOutcome(penetrated=False, alarm=False, stop_xy=action.penetrate_at))
            continue
        before = planner.slides_done
        outcome = world.rake(action.start, action.goal, action.kind)
        planner.report(outcome)
        if on_rake is not None:
            on_rake(action, outcome, before)
    return {"slides": planner.slides_done, "actions": planner.actions_done, "done": reason,
            "alarms": len(planner.map.presence_points), "failed_penetrations": len(planner.failed_penetrations)}
