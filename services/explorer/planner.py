"""The planners' shared evidence bookkeeping (`_Planner`): the presence map, the safety rule,
budgets, observations, alarm confirmation and wake alarms, outlines, serialisation."""
from __future__ import annotations

import math
from typing import Literal

import numpy as np

from .outline import OUTLINE_FRACTION, object_mask, outlines
from .presence_map import PRESENCE, PresenceMap, half_level_radius
from .safety import SafetyPolicy
from .actions import Action, Done, Rake, RakeOutcome, XY
from .config import ExplorerConfig, free_frame
from shared.map_grid import round_cells, round_xy


# Restart candidates scanned (nearest first) for `restart_pool` that admit a rake: with a blind
# stretch only points deep inside raked ground do, often far from the probe.
RESTART_SCAN = 60


# With a blind stretch a rake must start along raked ground: besides random cells, goals on the
# area's edge every 360/N_EDGE_DIRECTIONS degrees around the start (the admissible cone is narrow).
N_EDGE_DIRECTIONS = 24


OUTLINE_RUN_STEP_M = 0.002   # sampling of the free run ahead of a presence point (outline_points)


MIN_PATH_EI = 1e-3     # EI summed along a rake (target units x m) below which it explores nothing new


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
            self._pending = self._settle(self._plan_first())
        return self._pending

    def _settle(self, action: Action) -> Action:
        """The planned action as it will be sent (the BPES explorer re-checks its rakes' goals)."""
        return action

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
            presence = self.presence_point(action, outcome)
            self.map.add_presence(presence, self.alarm_confidence(outcome, bool(wake)))
            self.safety.add_capsule(outcome.stop_xy, presence)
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

    def alarm_confidence(self, outcome: RakeOutcome, wake: bool) -> float:
        """How sure an alarm is of an object, (0, 1]: the product of
        - the detector's margin: score / threshold from 1 (margin_floor) to full_margin (1); unknown: 1;
        - a wake alarm (left_raked_ground): wake_confidence;
        - the wall: from 1 with the rod wall_influence_m from the container to wake_confidence at half
          that distance and closer (the wall's failure wedge loads the rod like an object).
        The outline confirms an alarm and weighs its 7 by the combined confidence of the alarms that
        agree with it (outline_support); docs/explorer.md, "Alarm confidence"."""
        c = self.config
        conf = 1.0
        m = outcome.alarm_margin
        if m is not None and math.isfinite(m) and c.full_margin > 1.0:
            t = min(max((m - 1.0) / (c.full_margin - 1.0), 0.0), 1.0)
            conf *= c.margin_floor + (1.0 - c.margin_floor) * t
        if wake:
            conf *= c.wake_confidence
        wall = self.wall_distance(outcome.stop_xy)
        if wall < c.wall_influence_m:
            half = c.wall_influence_m / 2
            t = min(max((wall - half) / half, 0.0), 1.0)
            conf *= c.wake_confidence + (1.0 - c.wake_confidence) * t
        return float(min(max(conf, 0.01), 1.0))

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
            self._pending = self._settle(self._after_failed_penetration(action))
            return
        self._record(action, outcome)
        n = self.config.until_outlines
        if n > 0 and len(self.outlines()) >= n:
            self._pending = Done(f"outlined: {n} outline(s) after {self.slides_done} slide(s)")
            return
        self._pending = self._settle(self._after_rake(action, outcome))

    # -- estimate and serialisation -----------------------------------------------------------
    def wall_distance(self, xy) -> float:
        """Distance from xy to the container's nearest inner wall (inf: container unknown)."""
        box = self.config.container
        if box is None:
            return math.inf
        (x0, x1), (y0, y1) = box
        return float(min(xy[0] - x0, x1 - xy[0], xy[1] - y0, y1 - xy[1]))

    def near_wall(self, xy) -> bool:
        return self.wall_distance(xy) < self.config.wall_influence_m

    def confirmed_presence(self, points: list[XY] | None = None) -> list[int]:
        """Indices of the presence points the outline uses (outline_support)."""
        return sorted(self.outline_support(points))

    def outline_support(self, points: list[XY] | None = None) -> dict[int, float]:
        """Confirmed presence index -> the confidence the outline gives its 7. Alarm j agrees with
        alarm k when it approached at least confirm_angle_deg away from k's heading and their
        presence points (the sensed surfaces) or their outline points (`points`, default
        outline_points(): where each puts the object) lie within confirm_radius_m: alarms from two
        sides of one object sense surfaces far apart but put it in one place. k's support is the
        chance that k or an alarm agreeing with it is an object, 1 - prod(1 - confidence), the
        confidences taken as independent; k is confirmed if at least one alarm agrees and its support
        reaches confirm_support. A false alarm (a wake exit, a grain burst) is not repeated from another
        direction, an object is; unsure alarms that agree draw a weaker blob than sure ones."""
        c = self.config
        surface = self.map.presence_points
        conf = self.map.presence_confidence
        inner = self.outline_points() if points is None else points
        cos_min = math.cos(math.radians(c.confirm_angle_deg))

        def meet(k: int, j: int) -> bool:
            return (j != k and min(_dist(surface[k], surface[j]), _dist(inner[k], inner[j])) <= c.confirm_radius_m
                    and float(np.dot(self.alarm_headings[k], self.alarm_headings[j])) <= cos_min)
        out = {}
        for k in range(len(surface)):
            agree = [j for j in range(len(surface)) if meet(k, j)]
            support = 1.0 - (1.0 - conf[k]) * math.prod(1.0 - conf[j] for j in agree)
            if agree and support >= c.confirm_support - 1e-9:
                out[k] = support
        return out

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
        """(confirmed presence indices, outline mean), the outline points searched once; each
        confirmed 7 weighs its support (outline_support)."""
        points = self.outline_points()
        support = self.outline_support(points)
        weights = [support.get(k, 1.0) for k in range(len(points))]
        return sorted(support), self.map.estimate_mean(sorted(support), points, weights)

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
            "presence_confidence": [round(c, 3) for c in self.map.presence_confidence],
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
