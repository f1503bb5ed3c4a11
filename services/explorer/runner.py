"""The explorer service's pure core: an exploration on the arm, driven by the same `run_exploration`
as the benches, through `ArmWorld`, a RakeWorld whose rakes are RakeCommands on the bus.

No bus, no zenoh: services/explorer/main.py wires the callbacks (`on_state`, `on_alarm`, `on_result`,
`on_calibration`, `on_detector`) and hands the core one publish function per output (`Outputs`).
One thread runs `explore(cmd)`; the bus threads only fill the watch of the rake in flight.

Each `Rake` is one RakeCommand: the arm penetrates at its start, rakes with the detector armed and
retracts, so `ArmWorld.penetrate` only notes where the next rake penetrates and a failed penetration
comes back as the rake's outcome. Safety: every command is re-checked against the explorer's
SafetyPolicy just before it is published (`check_safe`); a command that fails it is never sent and
the exploration stops (failed). Fail-safe: the exploration stops at once, with the reason, when the
detector is not armed before a rake, when a rake ends with any outcome other than reached-goal /
stopped-by-detector / penetration-failed, or when no result arrives in time. After every slide: a 0
observation every 1 cm raked, a 7 at an alarm, the map, and a status naming that map.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

from services.explorer.safety import SafetyPolicy, blind_advance_m
from services.explorer.actions import Rake, RakeOutcome, run_exploration
from services.explorer.bpes import Explorer
from services.explorer.config import PRESENCE_OFFSET_M, ExplorerConfig
from services.explorer.presence_map import MapConfig
from shared.clock import Clock
from shared.messages import (PRESENCE, CalibrationInfo, DetectorStatus, ExplorationObservation, ExploreCommand,
                             ExploreStatus, JammingAlarm, MapSummary, ProbeState, RakeCommand,
                             RakeOutcome as ArmOutcome, RakeResult, RakeState)
from shared.map_grid import round_cells, round_xy
from shared.trajectory import TrajectorySpec, period_prior_samples, waypoints

log = logging.getLogger("grains.explorer")

OBSERVATION_SPACING_M = 0.01         # a 0 every 1 cm of raked path (paper text S8)
RESULT_SLACK_S = 60.0                # penetration, tare dwell, retraction and a margin, sim seconds
ARMED_WAIT_S = 5.0                   # wall seconds to wait for an armed detector status at start
GOAL_TOLERANCE_M = 0.01
MAX_STEPS = 100_000                  # run_exploration's bound; the Explorer's max_actions ends far sooner


class FailSafe(Exception):
    """Stop exploring: the reason goes into the final ExploreStatus."""


class ShuttingDown(Exception):
    """The service is stopping: the exploration ends as failed, not as a fail-safe."""


@dataclass(frozen=True)
class Settings:
    mv: float = 0.2
    cr: float = 0.02
    av: float = 0.01
    depth: float = 0.04
    presence_offset: float | None = None   # None: the material's PRESENCE_OFFSET_M
    material: str = "sand"                 # until the detector's CalibrationInfo says


@dataclass(frozen=True)
class Outputs:
    rake: Callable[[RakeCommand], object]
    observation: Callable[[ExplorationObservation], object]
    map: Callable[[MapSummary], MapSummary]     # returns the message as published (its header.seq)
    status: Callable[[ExploreStatus], object]


class RakeWatch:
    """What the bus tells about one commanded rake (filled by the bus threads)."""

    def __init__(self, rake_id: int):
        self.rake_id = rake_id
        self.done = threading.Event()
        self.result: RakeResult | None = None
        self.alarm: JammingAlarm | None = None
        self.samples: list[tuple[float, float]] = []
        self.next_mark_m = 0.0
        self.heading: tuple[float, float] | None = None
        self.last_xy: tuple[float, float] | None = None

    def on_state(self, st: ProbeState) -> None:
        if st.state != RakeState.RAKING:
            return
        if st.path_s_m + 1e-9 >= self.next_mark_m:
            self.samples.append((st.x, st.y))
            self.next_mark_m = (math.floor(st.path_s_m / OBSERVATION_SPACING_M + 1e-9) + 1) * OBSERVATION_SPACING_M
        v = math.hypot(st.vx, st.vy)
        if v > 1e-6:
            self.heading = (st.vx / v, st.vy / v)
        self.last_xy = (st.x, st.y)


def build_explorer(cmd: ExploreCommand, s: Settings, cal: CalibrationInfo | None) -> Explorer:
    window, fs, material = (cal.train_window, cal.fs, cal.material) if cal else (2000, 62.5, s.material)
    mv = cmd.mv or s.mv
    # The detector scores nothing for its start skip + first window (a warm-started calibration:
    # blind_periods revolutions of this rake), else skip + window: with a period-sized calibration the
    # data-driven skip may reach skip_cap_periods revolutions of this rake; otherwise the fixed
    # default skip (window // 4, the calibration's own).
    cap = getattr(cal, "skip_cap_periods", None) if cal else None
    blind_periods = getattr(cal, "blind_periods", None) if cal else None
    if blind_periods:
        # a warm-started calibration: skip + first window, revolutions of this rake's own period
        unscored = int(math.ceil(blind_periods * period_prior_samples(s.cr, s.av, mv, fs)))
    elif cap:
        unscored = window + int(math.ceil(cap * period_prior_samples(s.cr, s.av, mv, fs)))
    else:
        unscored = window + window // 4
    safety = SafetyPolicy(blind_m=blind_advance_m(unscored, cmd.kind, s.cr, s.av, mv, fs))
    offset = s.presence_offset if s.presence_offset is not None else PRESENCE_OFFSET_M.get(material, 0.0)
    x0, x1, y0, y1 = cmd.bounds
    box = cmd.container
    config = ExplorerConfig(bounds=((x0, x1), (y0, y1)), x_init=tuple(cmd.x_init), max_slides=cmd.slides,
                            until_outlines=cmd.until_outlines,
                            kind=cmd.kind, cr=s.cr, seed=cmd.seed, presence_offset_m=offset,
                            map=MapConfig(max_zero_obs=300),
                            container=((box[0], box[1]), (box[2], box[3])) if box is not None else None)
    return Explorer(config, safety)


def check_safe(ex: Explorer, action: Rake) -> str:
    """'' if the explorer's safety rule admits the action now, else why not."""
    blind = ex.blind_rule(action)
    if action.penetrate_at is not None and blind:
        v = ex.safety.check_penetration(action.penetrate_at)
        if not v.ok:
            return f"penetration at {action.penetrate_at}: {v.reason}"
    safe_goal = ex.safety.clip_rake(action.start, action.goal, action.kind, ex.config.cr, blind_rule=blind)
    if safe_goal is None or math.dist(safe_goal, action.goal) > GOAL_TOLERANCE_M:
        return f"rake {action.start} -> {action.goal} leaves the safe clip ({safe_goal})"
    return ""


def map_summary(ex: Explorer) -> MapSummary:
    g = ex.map.grid
    return MapSummary(x0=g.x0, y0=g.y0, dx=g.dx, nx=g.nx, ny=g.ny,
                      mean=round_cells(ex.map.mean).ravel().tolist(), var=round_cells(ex.map.var).ravel().tolist(),
                      slides_done=ex.slides_done, slides_budget=ex.config.max_slides,
                      observations=int(len(ex.map.observations()[1])),
                      outlines=[[(float(x), float(y)) for x, y in round_xy(p)] for p in ex.outlines()])


class ArmWorld:
    """RakeWorld over the bus: each rake one RakeCommand, answered by the arm's RakeResult."""

    def __init__(self, runner: "ExplorerRunner", ex: Explorer, mv: float):
        self.runner, self.ex, self.mv = runner, ex, mv
        self._penetrate_at = None
        self.plan_wall_s: list[float] = []      # what the arm waited on us before each rake (figures)
        self._ready_at = time.perf_counter()

    def penetrate(self, xy) -> bool:
        self._penetrate_at = xy          # the arm penetrates at the start of the next RakeCommand
        return True

    def rake(self, start, goal, kind: str = "spiral") -> RakeOutcome:
        r, s = self.runner, self.runner.settings
        action = Rake(start, goal, kind, penetrate_at=self._penetrate_at)
        self._penetrate_at = None
        if r.stop.is_set():
            raise ShuttingDown("explorer shutting down")
        why = check_safe(self.ex, action)
        if why:
            r.counters["unsafe_refused"] += 1
            raise FailSafe(f"unsafe command not sent: {why}")
        d = r.detector
        if d is None or not d.armed:
            raise FailSafe(f"detector not armed: {d.reason if d else 'no status'}")
        r.rake_seq += 1
        watch = RakeWatch(r.rake_seq)
        r.watch = watch
        self.plan_wall_s.append(round(time.perf_counter() - self._ready_at, 4))
        r.out.rake(RakeCommand(rake_id=watch.rake_id, start=start, goal=goal, kind=kind, cr=s.cr, av=s.av,
                               mv=self.mv, depth=s.depth, requester="explorer"))
        r.counters["rakes"] += 1
        self._wait_result(watch, action)
        self._ready_at = time.perf_counter()
        res = watch.result
        r.watch = None
        if res.outcome == ArmOutcome.PENETRATION_FAILED:
            return RakeOutcome(penetrated=False, alarm=False, stop_xy=start)
        if res.outcome not in (ArmOutcome.REACHED_GOAL, ArmOutcome.STOPPED_BY_DETECTOR):
            raise FailSafe(f"rake {res.rake_id}: {res.outcome.value} {res.reason}".strip())
        alarm = res.outcome == ArmOutcome.STOPPED_BY_DETECTOR
        stop = res.stop_xy or watch.last_xy or goal
        r.counters["alarms"] += int(alarm)
        a = watch.alarm            # the detector's alarm of this rake, if it came before the result
        margin = a.score / a.threshold if alarm and a is not None and a.threshold > 0 else None
        return RakeOutcome(penetrated=True, alarm=alarm, stop_xy=(float(stop[0]), float(stop[1])),
                           path_xy_samples=list(watch.samples), heading=watch.heading, alarm_margin=margin)

    def _wait_result(self, watch: RakeWatch, action: Rake) -> None:
        r, s = self.runner, self.runner.settings
        spec = TrajectorySpec(action.kind, action.start, action.goal, self.mv, s.cr, s.av)
        duration = waypoints(spec, 50.0).duration_s
        deadline_ns = r.clock.now_ns() + int((1.5 * duration + RESULT_SLACK_S) * 1e9)
        while not watch.done.wait(0.1):
            if r.stop.is_set():
                raise ShuttingDown("explorer shutting down during a rake")
            if r.clock.now_ns() > deadline_ns:
                raise FailSafe(f"no result for rake {watch.rake_id} in time")
            if r.clock.is_sim and r.clock.stalled_for_s() > 30.0:
                raise FailSafe("the sim clock stopped during a rake")


class ExplorerRunner:
    def __init__(self, settings: Settings, clock: Clock, stop: threading.Event, out: Outputs,
                 counters: dict | None = None):
        self.settings, self.clock, self.stop, self.out = settings, clock, stop, out
        self.counters = counters if counters is not None else {}
        self.counters.update(explorations=0, slides=0, rakes=0, alarms=0, unsafe_refused=0, fail_safe=0)
        self.calibration: CalibrationInfo | None = None
        self.detector: DetectorStatus | None = None
        self.watch: RakeWatch | None = None
        self.rake_seq = int(time.time()) % 100_000 * 1000   # rake ids unique across restarts
        self.explorer: Explorer | None = None
        self.last_map: MapSummary | None = None
        self.world: ArmWorld | None = None
        self.detail = ""

    # --- bus callbacks (bus threads) -------------------------------------------------------------------
    def on_calibration(self, msg: CalibrationInfo) -> None:
        self.calibration = msg

    def on_detector(self, msg: DetectorStatus) -> None:
        self.detector = msg

    def on_state(self, st: ProbeState) -> None:
        w = self.watch
        if w is not None and st.rake_id == w.rake_id:
            w.on_state(st)

    def on_alarm(self, alarm: JammingAlarm) -> None:
        w = self.watch
        if w is not None and alarm.rake_id == w.rake_id:
            w.alarm = alarm

    def on_result(self, res: RakeResult) -> None:
        w = self.watch
        if w is not None and res.rake_id == w.rake_id:
            w.result = res
            w.done.set()

    # --- one exploration (the service's run thread) --------------------------------------------------------
    def explore(self, cmd: ExploreCommand) -> None:
        self.counters["explorations"] += 1
        self.explorer = self.last_map = self.world = None
        # the GP's libraries load with the first exploration, not at start (a graph that never
        # explores never pays their 3 s), and before the first slide's planning clock starts
        from services.explorer import gp_backend  # noqa: F401
        try:
            self._wait_armed()
            self.explorer = ex = build_explorer(cmd, self.settings, self.calibration)
        except (FailSafe, ValueError) as exc:
            self._status(cmd, "refused", str(exc))
            return
        self.world = world = ArmWorld(self, ex, cmd.mv or self.settings.mv)
        self._status(cmd, "running", "started")

        def after_rake(action, outcome, slides_before):
            if ex.slides_done > slides_before:
                self._publish_slide(ex, outcome)
                self._status(cmd, "running", f"slide {ex.slides_done}: {action.reason}")

        try:
            summary = run_exploration(ex, world, max_steps=MAX_STEPS, on_rake=after_rake)
            self._status(cmd, "done", summary["done"])
        except ShuttingDown as exc:
            self._status(cmd, "failed", str(exc))
        except FailSafe as exc:
            self.counters["fail_safe"] += 1
            log.error("exploration %d stopped: %s", cmd.explore_id, exc)
            self._status(cmd, "failed", str(exc))

    def _wait_armed(self) -> None:
        deadline = time.monotonic() + ARMED_WAIT_S
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self.detector is not None and self.detector.armed:
                return
            self.stop.wait(0.05)
        d = self.detector
        raise FailSafe(f"detector not armed: {'no detector status' if d is None else d.reason or 'not ready'}")

    def _status(self, cmd: ExploreCommand, state: str, reason: str = "") -> None:
        ex, last_map = self.explorer, self.last_map
        self.out.status(ExploreStatus(explore_id=cmd.explore_id, state=state, reason=reason,
                                      slides_done=ex.slides_done if ex else 0, slides_budget=cmd.slides,
                                      alarms=len(ex.map.presence_points) if ex else 0,
                                      map_seq=last_map.header.seq if last_map else 0,
                                      outlines=len(last_map.outlines) if last_map else 0,
                                      plan_wall_s=list(self.world.plan_wall_s) if self.world else []))
        self.detail = f"explore {cmd.explore_id}: {state} {reason}".strip()

    def _publish_slide(self, ex: Explorer, outcome: RakeOutcome) -> None:
        self.counters["slides"] += 1
        slide = ex.slides_done
        for x, y in outcome.path_xy_samples:
            self.out.observation(ExplorationObservation(x=x, y=y, value=0.0, slide=slide))
        if outcome.alarm:
            x, y = ex.map.presence_points[-1]
            self.out.observation(ExplorationObservation(x=x, y=y, value=PRESENCE, slide=slide,
                                                        confidence=round(ex.map.presence_confidence[-1], 3)))
        self.last_map = self.out.map(map_summary(ex))
