"""explorer: the BOA-guided pre-touch exploration strategy (BPES, paper text S8) as a service.

Subscribes: rover/explorer/cmd (ExploreCommand: start an exploration), rover/arm/result (RakeResult
            of the rakes it commanded), rover/detector/alarm (JammingAlarm), rover/arm/state
            (ProbeState: the 0-observations every 1 cm of path actually raked, the heading at the
            stop), rover/health/jamming_detector (Heartbeat: ready = armed, as the arm driver reads
            it) and rover/detector/status (DetectorStatus), rover/detector/calibration
            (CalibrationInfo: material, window -> the detector's blind stretch; until one arrives the
            detector's defaults, window 2000 at 62.5 Hz, and `--material`).
Publishes:  rover/arm/cmd/rake (RakeCommand), rover/explorer/observation (ExplorationObservation:
            0 every 1 cm raked, 7 at an alarm), rover/explorer/map (MapSummary after every slide),
            rover/explorer/status (ExploreStatus: running per slide, done, failed with the reason).
Never subscribes to sim/ ground truth (enforced by the bus) and never learns of collisions.
An ExploreCommand that names the container's walls gives the core its free margin (ground between
the search bounds and the walls is assumed object-free, as the paper's objects lie inside the search
area) and its wall-alarm rule; without it neither is assumed.

The core (services/explorer/workflow.py Explorer) plans; this shell executes each `Rake` as one
RakeCommand (the arm penetrates at its start, rakes with the detector armed, retracts) and turns
the RakeResult into a RakeOutcome. Safety: every command is re-checked against the core's
SafetyPolicy just before it is published (penetration allowed, goal inside the safe clip); a
command that fails the check is never sent and the exploration stops (failed). Fail-safe: the
exploration stops at once, reporting why, when the detector is not armed before a rake, when a
rake ends with any outcome other than reached-goal / stopped-by-detector / penetration-failed
(stale force, detector dead-man, force cap, controller fault, refusal, operator stop), or when no
result arrives in time.
"""
from __future__ import annotations

import logging
import math
import sys
import threading
import time

import numpy as np

from services.explorer.safety import SafetyPolicy, blind_advance_m
from services.explorer.workflow import PRESENCE_OFFSET_M, Done, Explorer, ExplorerConfig, MapConfig, Rake, RakeOutcome
from shared.lifecycle import Service, run_service
from shared.messages import (CalibrationInfo, DetectorStatus, ExplorationObservation, ExploreCommand, ExploreStatus,
                             Heartbeat,
                             JammingAlarm, MapSummary, ProbeState, RakeCommand, RakeOutcome as ArmOutcome, RakeResult,
                             RakeState)

log = logging.getLogger("grains.explorer")

OBSERVATION_SPACING_M = 0.01         # a 0 every 1 cm of raked path (paper text S8)
RESULT_SLACK_S = 60.0                # penetration, tare dwell, retraction and a margin, sim seconds
ARMED_WAIT_S = 5.0                   # wall seconds to wait for an armed detector status at start
GOAL_TOLERANCE_M = 0.01


class FailSafe(Exception):
    """Stop exploring: the reason goes into the final ExploreStatus."""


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


class ExplorerService(Service):
    name = "explorer"

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--mv", type=float, default=0.2,
                       help="rake motion velocity: the slowest calibrated MV, whose blind stretch (start skip + "
                            "window samples) is the shortest in cm (5.7 cm at 0.2, 11.4 cm at sand's MV* 0.4); "
                            "the paper's sandbox exploration ran at 0.2 too")
        p.add_argument("--cr", type=float, default=0.02, help="spiral radius (m), also the safety band")
        p.add_argument("--av", type=float, default=0.01, help="spiral advance per revolution (m)")
        p.add_argument("--depth", type=float, default=0.04, help="raking depth (m)")
        p.add_argument("--presence-offset", type=float, default=None,
                       help="m past the stop where a 7 goes (default: the material's, workflow.PRESENCE_OFFSET_M)")
        p.add_argument("--material", default="sand", help="bed material until the detector's CalibrationInfo says")

    def setup(self):
        self._lock = threading.Lock()
        self.pub_rake = self.bus.publisher("rake_cmd")
        self.pub_obs = self.bus.publisher("observation")
        self.pub_map = self.bus.publisher("map")
        self.pub_status = self.bus.publisher("explore_status")
        self.calibration: CalibrationInfo | None = None
        self.detector: DetectorStatus | None = None
        self._watch: RakeWatch | None = None
        self._requests: list[ExploreCommand] = []
        self._wake = threading.Event()
        self._rake_seq = int(time.time()) % 100_000 * 1000   # rake ids unique across restarts
        self.explorer: Explorer | None = None
        self._last_map: MapSummary | None = None
        self.counters.update(explorations=0, slides=0, rakes=0, alarms=0, unsafe_refused=0, fail_safe=0)
        self.bus.subscribe("calibration", self._on_calibration)
        self.bus.subscribe("detector_status", self._on_detector_status)
        self.bus.subscribe("heartbeat", self._on_detector_heartbeat, service="jamming_detector")
        self.bus.subscribe("probe_state", self._on_probe_state)
        self.bus.subscribe("alarm", self._on_alarm)
        self.bus.subscribe("rake_result", self._on_result)
        self.bus.subscribe("explore_cmd", self._on_explore_cmd)

    # --- bus callbacks -------------------------------------------------------------------------------
    def _on_calibration(self, msg: CalibrationInfo, _key) -> None:
        self.calibration = msg

    def _on_detector_status(self, msg: DetectorStatus, _key) -> None:
        self.detector = msg

    def _on_detector_heartbeat(self, hb: Heartbeat, _key) -> None:
        self.detector = DetectorStatus(armed=hb.ready, reason=hb.detail)

    def _on_probe_state(self, st: ProbeState, _key) -> None:
        w = self._watch
        if w is not None and st.rake_id == w.rake_id:
            w.on_state(st)

    def _on_alarm(self, alarm: JammingAlarm, _key) -> None:
        w = self._watch
        if w is not None and alarm.rake_id == w.rake_id:
            w.alarm = alarm

    def _on_result(self, res: RakeResult, _key) -> None:
        w = self._watch
        if w is not None and res.rake_id == w.rake_id:
            w.result = res
            w.done.set()

    def _on_explore_cmd(self, cmd: ExploreCommand, _key) -> None:
        with self._lock:
            self._requests.append(cmd)
        self._wake.set()

    # --- main loop -------------------------------------------------------------------------------------
    def run(self):
        while not self.stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            with self._lock:
                cmd = self._requests.pop(0) if self._requests else None
            if cmd is not None:
                self.explore(cmd)

    def _status(self, cmd: ExploreCommand, state: str, reason: str = "") -> None:
        ex, last_map = self.explorer, self._last_map
        self.pub_status.put(ExploreStatus(explore_id=cmd.explore_id, state=state, reason=reason,
                                          slides_done=ex.slides_done if ex else 0, slides_budget=cmd.slides,
                                          alarms=len(ex.map.presence_points) if ex else 0,
                                          map_seq=last_map.header.seq if last_map else 0,
                                          outlines=len(last_map.outlines) if last_map else 0))
        self.detail = f"explore {cmd.explore_id}: {state} {reason}".strip()

    def _wait_armed(self) -> None:
        deadline = time.monotonic() + ARMED_WAIT_S
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self.detector is not None and self.detector.armed:
                return
            self.stop.wait(0.05)
        d = self.detector
        raise FailSafe(f"detector not armed: {'no detector status' if d is None else d.reason or 'not ready'}")

    def build_explorer(self, cmd: ExploreCommand) -> Explorer:
        a = self.args
        cal = self.calibration
        window, fs, material = (cal.train_window, cal.fs, cal.material) if cal else (2000, 62.5, a.material)
        mv = cmd.mv or a.mv
        # The detector scores nothing for its start skip + window: with a period-sized calibration the
        # data-driven skip may reach skip_cap_periods revolutions of this rake; otherwise the fixed
        # default skip (window // 4, the calibration's own).
        cap = getattr(cal, "skip_cap_periods", None) if cal else None
        if cap:
            from shared.trajectory import period_prior_samples
            unscored = window + int(math.ceil(cap * period_prior_samples(a.cr, a.av, mv, fs)))
        else:
            unscored = window + window // 4
        safety = SafetyPolicy(blind_m=blind_advance_m(unscored, cmd.kind, a.cr, a.av, mv, fs))
        offset = a.presence_offset if a.presence_offset is not None else PRESENCE_OFFSET_M.get(material, 0.0)
        x0, x1, y0, y1 = cmd.bounds
        box = cmd.container
        config = ExplorerConfig(bounds=((x0, x1), (y0, y1)), x_init=tuple(cmd.x_init), max_slides=cmd.slides,
                                until_outlines=cmd.until_outlines,
                                kind=cmd.kind, cr=a.cr, seed=cmd.seed, presence_offset_m=offset,
                                map=MapConfig(max_zero_obs=300),
                                container=((box[0], box[1]), (box[2], box[3])) if box is not None else None)
        return Explorer(config, safety)

    def explore(self, cmd: ExploreCommand) -> None:
        self.counters["explorations"] += 1
        self.explorer = self._last_map = None
        try:
            self._wait_armed()
            self.explorer = ex = self.build_explorer(cmd)
        except (FailSafe, ValueError) as exc:
            self._status(cmd, "refused", str(exc))
            return
        self._status(cmd, "running", "started")
        mv = cmd.mv or self.args.mv
        try:
            while not self.stop.is_set():
                action = ex.next_action()
                if isinstance(action, Done):
                    self._status(cmd, "done", action.reason)
                    return
                outcome = self._execute(cmd, ex, action, mv)
                slides = ex.slides_done
                ex.report(outcome)
                if ex.slides_done > slides:
                    self._publish_slide(ex, action, outcome)
                    self._status(cmd, "running", f"slide {ex.slides_done}: {action.reason}")
            self._status(cmd, "failed", "explorer shutting down")
        except FailSafe as exc:
            self.counters["fail_safe"] += 1
            log.error("exploration %d stopped: %s", cmd.explore_id, exc)
            self._status(cmd, "failed", str(exc))

    def check_safe(self, ex: Explorer, action: Rake) -> str:
        """'' if the core's safety rule admits the action now, else why not."""
        c = ex.config
        first = ex.slides_done == 0 and action.start == c.x_init   # x_init and its blind stretch: assumed free
        if action.penetrate_at is not None and not first:
            v = ex.safety.check_penetration(action.penetrate_at)
            if not v.ok:
                return f"penetration at {action.penetrate_at}: {v.reason}"
        safe_goal = ex.safety.clip_rake(action.start, action.goal, action.kind, c.cr, blind_rule=not first)
        if safe_goal is None or math.dist(safe_goal, action.goal) > GOAL_TOLERANCE_M:
            return f"rake {action.start} -> {action.goal} leaves the safe clip ({safe_goal})"
        return ""

    def _execute(self, cmd: ExploreCommand, ex: Explorer, action: Rake, mv: float) -> RakeOutcome:
        why = self.check_safe(ex, action)
        if why:
            self.counters["unsafe_refused"] += 1
            raise FailSafe(f"unsafe command not sent: {why}")
        d = self.detector
        if d is None or not d.armed:
            raise FailSafe(f"detector not armed: {d.reason if d else 'no status'}")
        self._rake_seq += 1
        watch = RakeWatch(self._rake_seq)
        self._watch = watch
        a = self.args
        rake = RakeCommand(rake_id=watch.rake_id, start=action.start, goal=action.goal, kind=action.kind, cr=a.cr,
                           av=a.av, mv=mv, depth=a.depth, requester=self.name)
        self.pub_rake.put(rake)
        self.counters["rakes"] += 1
        self._wait_result(watch, action, mv)
        res = watch.result
        self._watch = None
        if res.outcome == ArmOutcome.PENETRATION_FAILED:
            return RakeOutcome(penetrated=False, alarm=False, stop_xy=action.start)
        if res.outcome not in (ArmOutcome.REACHED_GOAL, ArmOutcome.STOPPED_BY_DETECTOR):
            raise FailSafe(f"rake {res.rake_id}: {res.outcome.value} {res.reason}".strip())
        alarm = res.outcome == ArmOutcome.STOPPED_BY_DETECTOR
        stop = res.stop_xy or watch.last_xy or action.goal
        self.counters["alarms"] += int(alarm)
        return RakeOutcome(penetrated=True, alarm=alarm, stop_xy=(float(stop[0]), float(stop[1])),
                           path_xy_samples=list(watch.samples), heading=watch.heading)

    def _wait_result(self, watch: RakeWatch, action: Rake, mv: float) -> None:
        from shared.trajectory import TrajectorySpec, waypoints

        a = self.args
        duration = waypoints(TrajectorySpec(action.kind, action.start, action.goal, mv, a.cr, a.av), 50.0).duration_s
        deadline_ns = self.clock.now_ns() + int((1.5 * duration + RESULT_SLACK_S) * 1e9)
        while not watch.done.wait(0.1):
            if self.stop.is_set():
                raise FailSafe("explorer shutting down during a rake")
            if self.clock.now_ns() > deadline_ns:
                raise FailSafe(f"no result for rake {watch.rake_id} in time")
            if self.clock.is_sim and self.clock.stalled_for_s() > 30.0:
                raise FailSafe("the sim clock stopped during a rake")

    def _publish_slide(self, ex: Explorer, action: Rake, outcome: RakeOutcome) -> None:
        self.counters["slides"] += 1
        slide = ex.slides_done
        for x, y in outcome.path_xy_samples:
            self.pub_obs.put(ExplorationObservation(x=x, y=y, value=0.0, slide=slide))
        if outcome.alarm:
            x, y = ex.map.presence_points[-1]
            self.pub_obs.put(ExplorationObservation(x=x, y=y, value=7.0, slide=slide))
        self._last_map = self.pub_map.put(map_summary(ex))


def map_summary(ex: Explorer) -> MapSummary:
    g = ex.map.grid
    return MapSummary(x0=g.x0, y0=g.y0, dx=g.dx, nx=g.nx, ny=g.ny,
                      mean=np.round(ex.map.mean, 3).ravel().tolist(), var=np.round(ex.map.var, 3).ravel().tolist(),
                      slides_done=ex.slides_done, slides_budget=ex.config.max_slides,
                      observations=int(len(ex.map.observations()[1])),
                      outlines=[[(float(x), float(y)) for x, y in np.round(p, 4)] for p in ex.outlines()])


def main(argv: list[str] | None = None) -> int:
    return run_service(ExplorerService, argv)


if __name__ == "__main__":
    sys.exit(main())
