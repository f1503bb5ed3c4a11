"""What a planner asks for and what a world answers: the explorer's action types, the world
protocol and `run_exploration`, the one driver of every exploration (benches, tests, the service)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, TYPE_CHECKING

import time

if TYPE_CHECKING:
    from .planner import _Planner


XY = tuple[float, float]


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
    alarm_margin: the detector's statistic over its threshold at the alarm (score / threshold, >= 1),
    if known: how far past the threshold the alarm went (planner.alarm_confidence).
    """
    penetrated: bool
    alarm: bool
    stop_xy: XY
    path_xy_samples: list[XY] = field(default_factory=list)
    collided: bool = False
    heading: XY | None = None
    alarm_margin: float | None = None


class RakeWorld(Protocol):
    """Anything that can execute explorer actions: the oracle, the granular simulator, the arm."""

    def rake(self, start: XY, goal: XY, kind: str) -> RakeOutcome: ...

    def penetrate(self, xy: XY) -> bool: ...


def run_exploration(planner: _Planner, world: RakeWorld, max_steps: int = 1000, on_rake=None) -> dict:
    """Drive a planner against an in-process world until Done; returns a small summary.
    `on_rake(action, outcome, slides_before)` is called after every rake is reported (benchmarks).
    "plan_wall_s": the planner's wall time (next_action + report) before each world.rake call, and
    after the last one (figures only: nothing reads them back)."""
    reason = "step cap"
    plan_s, t_plan = [], 0.0
    for _ in range(max_steps):
        t0 = time.perf_counter()
        action = planner.next_action()
        t_plan += time.perf_counter() - t0
        if isinstance(action, Done):
            reason = action.reason
            break
        if action.penetrate_at is not None and not world.penetrate(action.penetrate_at):
            t0 = time.perf_counter()
            planner.report(RakeOutcome(penetrated=False, alarm=False, stop_xy=action.penetrate_at))
            t_plan += time.perf_counter() - t0
            continue
        before = planner.slides_done
        plan_s.append(t_plan)
        outcome = world.rake(action.start, action.goal, action.kind)
        t0 = time.perf_counter()
        planner.report(outcome)
        t_plan = time.perf_counter() - t0
        if on_rake is not None:
            on_rake(action, outcome, before)
    plan_s.append(t_plan)
    return {"slides": planner.slides_done, "actions": planner.actions_done, "done": reason,
            "alarms": len(planner.map.presence_points), "failed_penetrations": len(planner.failed_penetrations),
            "plan_wall_s": plan_s}
