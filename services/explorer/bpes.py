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

import dataclasses
import math
from typing import Literal

import numpy as np

from .safety import SafetyPolicy
from .actions import Action, Done, Rake, RakeOutcome, XY
from .config import ExplorerConfig
from .planner import MIN_PATH_EI, N_EDGE_DIRECTIONS, RESTART_SCAN, _Planner, _dist, _xy

# A settled goal's own clip stays this close (m): within the runner's re-check tolerance (1 cm).
SETTLE_TOLERANCE_M = 0.005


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
        """Eq. S10 on the cached grids (the formula bayes_opt maximises), for fallback goals."""
        from .gp_backend import expected_improvement   # loaded by the map's first update already
        std = np.sqrt(np.maximum(self.map.var, 1e-12))
        return expected_improvement(self.map.mean, std, self.map.y_max, self.config.map.xi)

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
        for clipped in self._clip_many(start, goals, c.kind, c.cr, blind_rule):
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
        free frame's edge moved in by CR and half-way between it and the search area (a longer
        run-up is not always admissible). Only candidates: a spiral from a start sweeps 2 CR to the
        left of its heading and about 0.6 CR behind it, and the safety checks judge that swept band."""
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

    def _settle(self, action: Action) -> Action:
        """A rake whose goal its own clip keeps. The arm's runner re-checks every rake with the clip of
        the goal it is sent (runner.check_safe), and a clipped goal need not survive that: the shorter
        rake samples its swept band at other points and can meet a likely cell the longer one stepped
        over (a demo's exploration failed so at slide 13). Re-clipped until it stays; a rake the re-check
        denies becomes a restart (itself settled once), then Done: never a rake the runner refuses."""
        for attempt in range(2):
            if not isinstance(action, Rake):
                return action
            goal = self._settled_goal(action)
            if goal is not None:
                return action if goal == action.goal else dataclasses.replace(action, goal=goal)
            if attempt == 0:
                action = self._restart(f"the re-check of the rake {action.start} -> {action.goal} denied it")
        return Done("no rake passes the safety re-check")

    def blind_rule(self, action: Rake) -> bool:
        """Whether the blind-stretch rule applies to this rake: not to the first one from x_init,
        whose ground (and blind stretch) is assumed free."""
        return not (self.slides_done == 0 and action.start == self.config.x_init)

    def _settled_goal(self, action: Rake, passes: int = 5) -> XY | None:
        goal = action.goal
        for k in range(passes):          # bounded: each pass can only shorten the rake
            again = self.safety.clip_rake(action.start, goal, action.kind, self.config.cr,
                                          blind_rule=self.blind_rule(action))
            if again is None:
                return None
            gap = _dist(again, goal)
            if gap <= 1e-9:
                return goal
            if k == passes - 1:          # the last pass accepts a goal its clip keeps within tolerance
                return goal if gap <= SETTLE_TOLERANCE_M else None
            goal = _xy(again)
        return None

    def _clip(self, start, goal, kind: str, cr: float, blind_rule: bool = True) -> XY | None:
        """The safety clip of start->goal, the goal first brought within max_rake_m of start."""
        return self._clip_many(start, [goal], kind, cr, blind_rule)[0]

    def _clip_many(self, start, goals, kind: str, cr: float, blind_rule: bool = True) -> list[XY | None]:
        """_clip of start->goal for every goal, in one batch (SafetyPolicy.clip_rakes)."""
        m = self.config.max_rake_m
        near = []
        for goal in goals:
            d = _dist(start, goal)
            if m > 0 and d > m:
                goal = _xy(np.asarray(start) + (np.asarray(goal) - np.asarray(start)) * (m / d))
            near.append(goal)
        return self.safety.clip_rakes(start, near, kind, cr, blind_rule)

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
                for clipped in self._clip_many(p, self._through_goals(p, targets), c.kind, c.cr):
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
