"""The arm driver's pure core: validate rake commands, execute them on an ArmBackend, keep it safe.

No bus, no zenoh: services/arm_driver/main.py wires the callbacks to the bus and gives the core
two publish functions. Threads: bus callbacks call `on_rake_cmd`, `on_stop`, `on_wrench`,
`on_detector_heartbeat`; the backend calls `_on_arm_status` for every controller state; one
worker thread runs `run(stop)`, which executes queued rakes one at a time.

A rake: validate -> (detector armed? force fresh?) -> PENETRATING (backend.penetrate) -> hold
still for `tare_dwell_s` (ft_reader tares on those samples) -> RAKING (backend.move_path, the
controller follows shared.trajectory waypoints at 500 Hz) -> RETRACTING -> IDLE, and one
RakeResult. Any abort halts the backend at once, in the thread that detected it:
  stop key          -> STOPPED_BY_DETECTOR (sent by jamming_detector) / STOPPED_BY_OPERATOR
  |F_xy| > cap      -> FORCE_LIMIT (checked on every force sample)
  no valid force sample for `force_deadline_s` on the service clock or in wall time -> STALE_FORCE
  a force sample flagged invalid (frozen sensor, overload) while in the bed        -> at once, same
  no detector heartbeat for `detector_deadline_s`, likewise                   -> DETECTOR_DEADMAN
  ft_reader's or jamming_detector's liveliness token gone (a dead process)    -> at once, same outcomes
  the controller's end of the arm link gone (SimArmBackend: the sim's token)  -> CONTROLLER_FAULT
Both clocks, because in the sim profile sim time can be held (flow control waits for a consumer):
a dead or hung source must halt the arm in wall time whatever sim time does.
The watchdogs run at `watchdog_hz` (100 Hz) on the service clock; the stop key and the force cap
do not wait for them. ProbeState goes out at most every 20 ms of controller time while the arm
moves (the sim's controller reports every 20 ms while moving: one probe state per report; a 500 Hz
controller is decimated 10:1), every 100 ms at rest, and at once on every state transition.
Halt latency (RakeResult.halt_latency_ns) is wall time from the abort to the controller's report
that the halt took effect.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable

from services.arm_driver.backend import ArmBackend, ArmStatus
from shared.clock import Clock, Rate
from shared.messages import (FlowAck, Heartbeat, ProbeState, RakeCommand, RakeOutcome, RakeResult, RakeState,
                             StopCommand, WrenchSample)
from shared.trajectory import TrajectorySpec, waypoints

log = logging.getLogger("grains.arm_driver")

DETECTOR_SERVICE = "jamming_detector"
FORCE_SERVICE = "ft_reader"
PROBE_STATE_PERIOD_NS = 20_000_000     # 50 Hz on the public key while the arm moves ...
PROBE_STATE_REST_NS = 200_000_000      # ... 5 Hz at rest (an idle graph must cost next to nothing)
MOVING_MODES = ("penetrating", "moving", "retracting")
# On a sim clock an input is stale only if nothing came for this long in wall time too: ClockTicks
# can arrive in a burst (1.1 s of sim time in 10 ms) while the samples of that second are still on
# their way, and two fresh-clone runs halted rakes so. Dead sources are caught by liveliness at once.
SIM_STALE_WALL_GRACE_NS = 50_000_000
STAMP_AHEAD_MAX_NS = 2_000_000_000     # an input's stamp further ahead of our clock is not trusted (yet)
# A detector that holds its acks for a refit in flight says so (FlowAck.busy, >= 1 per wall second) and
# the sim's gate then waits up to 60 s (shared/flow.py busy_max_s): sim time stands still, nothing in
# the sim moves and no force comes. The wall force dead-man gives that hold as long, so long as the
# busy acks keep coming: a loaded suite's refit held the quick demo 5 s and its rake ended stale_force.
DETECTOR_BUSY_FRESH_NS = 2_000_000_000
HELD_FORCE_DEADLINE_WALL_S = 60.0
# The same for the detector's heartbeat, which comes 2 Hz in sim time and >= 1 Hz in wall time: at
# max speed 1.5 s of sim time is a quarter second of wall time, and a CPU hog starved the detector's
# heartbeat thread that long (0.33 s) in a CI-like run while it kept up with every sample.
SIM_HEARTBEAT_WALL_GRACE_NS = 500_000_000


@dataclass(frozen=True)
class Limits:
    workspace: tuple[float, float, float, float] = (0.02, 0.47, 0.02, 0.45)   # x_min, x_max, y_min, y_max (m)
    max_depth_m: float = 0.08
    mv_range: tuple[float, float] = (0.01, 1.0)
    cr_range: tuple[float, float] = (0.002, 0.05)
    av_range: tuple[float, float] = (0.002, 0.05)
    max_path_m: float = 20.0
    calibration_area: tuple[float, float, float, float] | None = None   # the sample container, if any


@dataclass(frozen=True)
class DriverConfig:
    require_detector: bool = True
    force_deadline_s: float = 0.25
    detector_deadline_s: float = 1.5      # 3 periods of the registry's 2 Hz heartbeat
    # The detector has scored nothing of the last this many force samples the driver has seen
    # (its FlowAcks on the wrench stream): 1.5 s at 62.5 Hz. Once acks come, this (not the
    # heartbeat's age) is the sim-time dead-man: it measures what matters, a detector keeping up.
    detector_max_lag_samples: int = 94
    # The same two deadlines in wall time (None: as above). They matter only while sim time is held,
    # when the arm does not move either, so the sim profile sets them looser than its sim-time ones.
    force_deadline_wall_s: float | None = None
    detector_deadline_wall_s: float | None = None
    force_limit_n: float = 12.0            # below the 1 cm ABS probe's ~14 N break load (the last resort, not the sensor)
    tare_dwell_s: float = 0.4             # > tare samples / sensor rate (16 / 62.5 Hz = 0.26 s)
    penetrate_speed_m_s: float | None = None   # None: the controller's default
    watchdog_hz: float = 100.0
    halt_confirm_s: float = 0.5


def validate(cmd: RakeCommand, limits: Limits):
    """(None, waypoints) if the command is acceptable, else (reason, None)."""
    def in_range(name, v, lo_hi):
        lo, hi = lo_hi
        return None if lo <= v <= hi else f"{name}={v:g} outside [{lo:g}, {hi:g}]"

    for why in (in_range("mv", cmd.mv, limits.mv_range),
                in_range("cr", cmd.cr, limits.cr_range) if cmd.kind == "spiral" else None,
                in_range("av", cmd.av, limits.av_range) if cmd.kind == "spiral" else None):
        if why:
            return why, None
    if not 0 < cmd.depth <= limits.max_depth_m:
        return f"depth={cmd.depth:g} m outside (0, {limits.max_depth_m:g}]", None
    x0, x1, y0, y1 = limits.workspace
    for name, (x, y) in (("start", cmd.start), ("goal", cmd.goal)):
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return f"{name} ({x:g}, {y:g}) outside the workspace x[{x0:g}, {x1:g}] y[{y0:g}, {y1:g}]", None
    if math.dist(cmd.start, cmd.goal) < 1e-3:
        return "start and goal coincide", None
    try:
        wp = waypoints(TrajectorySpec(cmd.kind, tuple(cmd.start), tuple(cmd.goal), cmd.mv, cmd.cr, cmd.av))
    except ValueError as exc:
        return f"bad trajectory: {exc}", None
    # The spiral swings up to 2 CR sideways: the whole path must stay inside, not just its ends.
    if wp.x_m.min() < x0 or wp.x_m.max() > x1 or wp.y_m.min() < y0 or wp.y_m.max() > y1:
        return (f"the path leaves the workspace (x {wp.x_m.min():.3f}..{wp.x_m.max():.3f}, "
                f"y {wp.y_m.min():.3f}..{wp.y_m.max():.3f})"), None
    if wp.s_m[-1] > limits.max_path_m:
        return f"path of {wp.s_m[-1]:.1f} m longer than {limits.max_path_m:g} m", None
    return None, wp


class ArmDriverCore:
    def __init__(self, backend: ArmBackend, clock: Clock, publish_state: Callable[[ProbeState], None],
                 publish_result: Callable[[RakeResult], None], limits: Limits = Limits(),
                 config: DriverConfig = DriverConfig(), wall_ns: Callable[[], int] = time.monotonic_ns):
        self.backend, self.clock, self.wall_ns = backend, clock, wall_ns
        self.limits, self.config = limits, config
        self._publish_state, self._publish_result = publish_state, publish_result
        self._queue: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self.busy = False
        self.phase = RakeState.IDLE
        self.rake_id: int | None = None
        self._abort: tuple[RakeOutcome, str, int, int] | None = None   # outcome, reason, halt id, mono ns
        self._abort_event = threading.Event()
        self.last_wrench_ns: int | None = None          # our clock when the last valid sample came
        self.detector_seen_ns: int | None = None
        self.last_wrench_wall_ns: int | None = None
        self.last_wrench_stamp_ns: int | None = None    # its own stamp (sample_ns), see _wrench_seen_ns
        self.detector_seen_wall_ns: int | None = None
        self.last_wrench_seq: int | None = None
        self.detector_acked_seq: int | None = None   # the last wrench sample the detector scored
        self.detector_busy_wall_ns: int | None = None   # when it last said it holds the sim for a refit
        self.peers_gone: set[str] = set()      # liveliness: sources known dead until they return
        self.detector_ready = False
        self.calibration_rake = False   # the running rake is a calibration rake (no detector needed)
        self._last_state_t_ns: int | None = None
        self._state_lock = threading.Lock()
        self._stop = threading.Event()        # the worker's stop (set at shutdown)
        # detector_lag_max: the most force samples the detector trailed by at a rake's watchdog check
        # (what the dead-man compares with detector_max_lag_samples), so a bag shows how close it came.
        self.counters = {"rakes": 0, "refused": 0, "stops": 0, "aborts": 0, "halts": 0, "invalid_force": 0,
                         "detector_lag_max": 0}
        backend.on_status(self._on_arm_status)

    # --- inputs (bus threads) ---------------------------------------------------------------------
    def on_rake_cmd(self, cmd: RakeCommand) -> None:
        with self._lock:
            if self.busy:
                self._result(cmd, RakeOutcome.BUSY, f"rake {self.rake_id} is running")
                return
            reason, wp = validate(cmd, self.limits)
            if reason:
                self.counters["refused"] += 1
                self._result(cmd, RakeOutcome.REFUSED, reason)
                return
            if cmd.purpose == "calibration":
                why = self._calibration_refusal(wp)
                if why:
                    self.counters["refused"] += 1
                    self._result(cmd, RakeOutcome.REFUSED, why)
                    return
            elif self.config.require_detector and not self._detector_alive():
                self.counters["refused"] += 1
                self._result(cmd, RakeOutcome.DETECTOR_NOT_ARMED, self._detector_why())
                return
            if self._force_stale():
                self.counters["refused"] += 1
                self._result(cmd, RakeOutcome.STALE_FORCE, "no fresh force samples: is ft_reader running?")
                return
            if self.backend.link_down():
                self.counters["refused"] += 1
                self._result(cmd, RakeOutcome.CONTROLLER_FAULT, "the arm controller link is down")
                return
            self.busy = True
            self.calibration_rake = cmd.purpose == "calibration"
            self._queue.put((cmd, wp))

    def _calibration_refusal(self, wp) -> str | None:
        area = self.limits.calibration_area
        if area is None:
            return "calibration rakes need a sample container (--calibration-area); none is configured"
        x0, x1, y0, y1 = area
        if wp.x_m.min() < x0 or wp.x_m.max() > x1 or wp.y_m.min() < y0 or wp.y_m.max() > y1:
            return (f"calibration rake leaves the sample container x[{x0:g}, {x1:g}] y[{y0:g}, {y1:g}]: "
                    f"only object-free ground may be raked without an armed detector")
        return None

    def on_stop(self, stop: StopCommand) -> None:
        """Acts at once, in the caller's thread: halt first, bookkeeping after."""
        self.counters["stops"] += 1
        by_detector = stop.header.source == DETECTOR_SERVICE
        outcome = RakeOutcome.STOPPED_BY_DETECTOR if by_detector else RakeOutcome.STOPPED_BY_OPERATOR
        self._halt(outcome, f"stop from {stop.header.source or '?'}: {stop.reason}")

    def on_wrench(self, w: WrenchSample) -> None:
        # A sample its reader marks invalid (frozen sensor, overload) is no evidence of a working
        # sensor: it does not refresh the stale-force deadline; the cap still applies to it.
        self.last_wrench_seq = w.sensor_seq
        if w.header.valid:
            self.last_wrench_ns = self.clock.now_ns()
            self.last_wrench_stamp_ns = w.sample_ns
            self.last_wrench_wall_ns = self.wall_ns()
        else:
            self.counters["invalid_force"] += 1
            if self.phase in (RakeState.PENETRATING, RakeState.RAKING) and self._abort is None:
                # the reader says the force cannot be trusted now: no reason to wait for the deadline
                self._halt(RakeOutcome.STALE_FORCE, f"force sample {w.sensor_seq} flagged invalid by ft_reader "
                                                    f"(frozen sensor or overload)")
        if self.phase in (RakeState.PENETRATING, RakeState.RAKING) and w.f_xy > self.config.force_limit_n:
            self._halt(RakeOutcome.FORCE_LIMIT,
                       f"|F_xy| {w.f_xy:.2f} N > cap {self.config.force_limit_n:g} N (sample {w.sensor_seq})")

    def on_detector_heartbeat(self, hb: Heartbeat) -> None:
        if hb.service == DETECTOR_SERVICE:
            self.detector_seen_ns = _fresher(self.clock.now_ns(), hb.header.stamp_ns)
            self.detector_seen_wall_ns = self.wall_ns()
            self.detector_ready = hb.ready

    def on_detector_ack(self, ack: FlowAck) -> None:
        if ack.consumer == DETECTOR_SERVICE and ack.stream == "wrench":
            self.detector_acked_seq = ack.last_seq
            self.detector_busy_wall_ns = self.wall_ns() if ack.busy else None

    def _held_for_detector(self) -> bool:
        """Sim time is held for the detector's refit in flight (fresh busy acks, sim clock only)."""
        seen = self.detector_busy_wall_ns
        return self.clock.is_sim and seen is not None and self.wall_ns() - seen <= DETECTOR_BUSY_FRESH_NS

    def detector_lag(self) -> int | None:
        """Force samples seen here that the detector has not scored (None: no acks, or the sensor's
        numbering restarted and the detector has not acked the new one yet)."""
        if self.detector_acked_seq is None or self.last_wrench_seq is None:
            return None
        lag = self.last_wrench_seq - self.detector_acked_seq
        return lag if lag >= 0 else None

    def on_peer_liveliness(self, service: str, alive: bool) -> None:
        """A liveliness token of a source came or went: a dead source halts the rake at once."""
        if alive:
            self.peers_gone.discard(service)
            return
        self.peers_gone.add(service)
        if service == FORCE_SERVICE:
            self._halt(RakeOutcome.STALE_FORCE, f"{FORCE_SERVICE} is gone (liveliness lost)")
        elif service == DETECTOR_SERVICE and self.config.require_detector and not self.calibration_rake:
            self._halt(RakeOutcome.DETECTOR_DEADMAN, f"{DETECTOR_SERVICE} is gone (liveliness lost)")

    # --- safety -----------------------------------------------------------------------------------------
    def _detector_alive(self) -> bool:
        return self.detector_ready and not self._detector_missing()

    def _detector_missing(self) -> bool:
        c = self.config
        if DETECTOR_SERVICE in self.peers_gone or self._detector_behind():
            return True
        if self.clock.is_sim and self.detector_acked_seq is not None:
            # Sim time is gated on the detector's acks, so its progress is the sim-time check; the
            # heartbeat's age counts in wall time only (a loaded machine delays heartbeats and ticks).
            wall = c.detector_deadline_s if c.detector_deadline_wall_s is None else c.detector_deadline_wall_s
            return self.detector_seen_wall_ns is None or self.wall_ns() - self.detector_seen_wall_ns > wall * 1e9
        return self._expired(
            self.detector_seen_ns, self.detector_seen_wall_ns, c.detector_deadline_s, c.detector_deadline_wall_s,
            SIM_HEARTBEAT_WALL_GRACE_NS)

    def _detector_behind(self) -> bool:
        lag = self.detector_lag()
        return lag is not None and lag > self.config.detector_max_lag_samples

    def _expired(self, seen_ns: int | None, seen_wall_ns: int | None, deadline_s: float,
                 wall_deadline_s: float | None, sim_grace_ns: int = SIM_STALE_WALL_GRACE_NS,
                 sim_time: bool = True) -> bool:
        """`sim_time` False: a sim clock's age is not judged, only the wall time's."""
        if seen_ns is None or seen_wall_ns is None:
            return True
        wall = deadline_s if wall_deadline_s is None else wall_deadline_s
        wall_age = self.wall_ns() - seen_wall_ns
        sim_stale = self.clock.now_ns() - seen_ns > deadline_s * 1e9 and (
            not self.clock.is_sim or (sim_time and wall_age > sim_grace_ns))
        return sim_stale or wall_age > wall * 1e9

    def _detector_why(self) -> str:
        if self.detector_seen_ns is None:
            return "no heartbeat from jamming_detector"
        if self._detector_behind():
            return f"jamming_detector has not scored the last {self.detector_lag()} force samples"
        if DETECTOR_SERVICE in self.peers_gone:
            return "jamming_detector is gone (liveliness lost)"
        if self._detector_missing():
            return f"jamming_detector heartbeat older than {self.config.detector_deadline_s:g} s"
        return "jamming_detector is not armed (no calibration loaded?)"

    def _force_stale(self, descent: bool = False) -> bool:
        """`descent`: the F/T returns from its rest rate (1 in 10) only as the probe starts down, and at
        max speed that gap was 1.28 s of sim time in 0.11 s of wall time: a descent is judged in wall time."""
        if FORCE_SERVICE in self.peers_gone:
            return True
        c = self.config
        wall = c.force_deadline_s if c.force_deadline_wall_s is None else c.force_deadline_wall_s
        if self._held_for_detector():
            wall = max(wall, HELD_FORCE_DEADLINE_WALL_S)
        return self._expired(self._wrench_seen_ns(), self.last_wrench_wall_ns, c.force_deadline_s, wall,
                             sim_time=not descent)

    def _wrench_seen_ns(self) -> int | None:
        """How new the last sample is on the service clock, judged now: its own stamp counts once our
        clock is within STAMP_AHEAD_MAX_NS of it. Late ClockTicks can leave our clock 4 s behind the
        samples' stamps, then catch up in one burst (docs/graph.md, "Stamps when ClockTicks come late")."""
        if self.last_wrench_ns is None or self.last_wrench_stamp_ns is None:
            return self.last_wrench_ns
        return _fresher(self.last_wrench_ns, self.last_wrench_stamp_ns, self.clock.now_ns())

    def _halt(self, outcome: RakeOutcome, reason: str) -> None:
        """Halt the arm now; the first abort of a rake names its outcome."""
        halt_id = self.backend.halt()
        self.counters["halts"] += 1
        t_mono = time.monotonic_ns()
        with self._lock:
            if self.busy and self._abort is None:
                self._abort = (outcome, reason, halt_id, t_mono)
                self.counters["aborts"] += 1
                self._abort_event.set()
                log.warning("rake %s halted: %s", self.rake_id, reason)

    def _ages(self, seen_ns: int | None, seen_wall_ns: int | None) -> str:
        if seen_ns is None or seen_wall_ns is None:
            return "never seen"
        return (f"last {(self.clock.now_ns() - seen_ns) / 1e9:.2f} s ago on the service clock, "
                f"{(self.wall_ns() - seen_wall_ns) / 1e9:.2f} s in wall time")

    def _watchdogs(self, descent: bool = False) -> None:
        """`descent`: while the probe goes down only the controller link and the force are watched
        (the detector scores only the rake)."""
        c = self.config
        if self._abort is not None:
            return          # already halting this rake
        if not descent and not self.calibration_rake:
            lag = self.detector_lag()
            if lag is not None and lag > self.counters["detector_lag_max"]:
                self.counters["detector_lag_max"] = lag
        if self.backend.link_down():
            self._halt(RakeOutcome.CONTROLLER_FAULT, "the arm controller link is down")
        elif self._force_stale(descent):
            when = "during the descent" if descent else f"for > {c.force_deadline_s:g} s"
            self._halt(RakeOutcome.STALE_FORCE, f"no force sample {when} "
                       f"({self._ages(self._wrench_seen_ns(), self.last_wrench_wall_ns)})")
        elif not descent and c.require_detector and not self.calibration_rake and self._detector_missing():
            if self._detector_behind():
                why = (f"jamming_detector has not scored the last {self.detector_lag()} force samples "
                       f"(> {c.detector_max_lag_samples})")
            else:
                why = (f"jamming_detector heartbeat missing for > {c.detector_deadline_s:g} s "
                       f"({self._ages(self.detector_seen_ns, self.detector_seen_wall_ns)})")
            self._halt(RakeOutcome.DETECTOR_DEADMAN, why)

    # --- probe state ------------------------------------------------------------------------------------
    def _on_arm_status(self, st: ArmStatus) -> None:
        last = self._last_state_t_ns
        period = PROBE_STATE_PERIOD_NS if st.mode in MOVING_MODES else PROBE_STATE_REST_NS
        if last is None or st.t_ns - last >= period or st.t_ns < last:
            self._emit_state(st)

    def _emit_state(self, st: ArmStatus | None = None) -> None:
        st = st or self.backend.status()
        if st is None:
            return
        with self._state_lock:
            self._last_state_t_ns = st.t_ns
            self._publish_state(ProbeState(x=st.x, y=st.y, z=st.z, vx=st.vx, vy=st.vy, state=self.phase,
                                           rake_id=self.rake_id, progress=st.progress, path_s_m=st.path_s_m))

    def _set_phase(self, phase: RakeState) -> None:
        self.phase = phase
        self._emit_state()      # every transition goes out at once

    # --- execution (worker thread) ----------------------------------------------------------------
    def clear_the_bed(self) -> bool:
        """The probe is still in the bed or moving (the predecessor of a restarted driver died
        mid-rake, or a stop halted a retract): halt and retract first. True if it had to."""
        st = self.backend.status()
        if st is None or (st.z >= 0 and st.mode not in MOVING_MODES):
            return False
        log.warning("arm found %s at z=%.3f m: halting and retracting first", st.mode, st.z)
        self.backend.halt()
        self.counters["start_recoveries"] = self.counters.get("start_recoveries", 0) + 1
        if not self.backend.retract(timeout_s=10.0):
            log.error("retract at start did not finish")
        self._emit_state()
        return True

    def run(self, stop: threading.Event) -> None:
        self._stop = stop
        self.clear_the_bed()
        while not stop.is_set():
            try:
                cmd, wp = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                self._execute(cmd, wp, stop)
            except Exception as exc:   # a fault of one rake must not kill the driver
                log.exception("rake %s failed", cmd.rake_id)
                self.backend.halt()
                with self._lock:
                    self.busy, self.rake_id = False, None
                self._set_phase(RakeState.FAULT)
                self._result(cmd, RakeOutcome.CONTROLLER_FAULT, f"driver fault: {exc}")

    def _execute(self, cmd: RakeCommand, wp, stop: threading.Event) -> None:
        self.counters["rakes"] += 1
        t0 = self.clock.now_ns()
        with self._lock:
            self._abort = None
            self._abort_event.clear()
            self.rake_id = cmd.rake_id
        # the descent's watchdogs run whenever the penetration's wait polls: no force means a halt there too
        abort_or_stop = _AnyEvent(self._abort_event, stop, check=lambda: self._watchdogs(descent=True))
        self.clear_the_bed()
        self._set_phase(RakeState.PENETRATING)
        speed = self.config.penetrate_speed_m_s or 0.02
        ok, why = self.backend.penetrate(cmd.start[0], cmd.start[1], cmd.depth, rake_id=cmd.rake_id,
                                         timeout_s=cmd.depth / speed * 3 + 2.0, stop=abort_or_stop)
        if not ok and self._abort is None:
            self._finish(cmd, RakeOutcome.PENETRATION_FAILED, why, t0)
            return
        outcome = None
        if self._abort is None:
            outcome = self._hold_and_rake(cmd, wp, stop)
        if self._abort is not None:
            self._finish(cmd, *self._abort[:2], t0)
        else:
            self._finish(cmd, *outcome, t0)

    def _hold_and_rake(self, cmd: RakeCommand, wp, stop: threading.Event):
        # wakes in wall time too: a held sim clock must not hold the watchdogs
        rate = Rate(self.clock, self.config.watchdog_hz, wall_timeout_s=1.0 / self.config.watchdog_hz)
        hold_until = self.clock.now_ns() + int(self.config.tare_dwell_s * 1e9)
        while self.clock.now_ns() < hold_until:
            if self._abort is not None:
                return None
            if not rate.sleep(stop):
                return self._stopped_by_shutdown()
            self._watchdogs()
        if self._abort is not None:
            return None
        self._set_phase(RakeState.RAKING)           # before the motion: ft_reader tares before this stamp
        move_id = self.backend.move_path(TrajectorySpec(cmd.kind, tuple(cmd.start), tuple(cmd.goal), cmd.mv,
                                                        cmd.cr, cmd.av), rake_id=cmd.rake_id)
        deadline = self.clock.now_ns() + int((wp.duration_s * 1.5 + 5.0) * 1e9)
        while self._abort is None:
            if self.backend.path_done(move_id):
                return RakeOutcome.REACHED_GOAL, ""
            st = self.backend.status()
            if st is not None and st.last_cmd_id >= move_id and st.mode == "fault":
                self.backend.halt()
                return RakeOutcome.CONTROLLER_FAULT, st.fault
            if self.clock.now_ns() > deadline:
                self._halt(RakeOutcome.CONTROLLER_FAULT, "the controller did not finish the path in time")
                break
            if not rate.sleep(stop):
                return self._stopped_by_shutdown()
            self._watchdogs()
        return None

    def _stopped_by_shutdown(self):
        self._halt(RakeOutcome.STOPPED_BY_OPERATOR, "arm_driver is shutting down")
        return None

    def _finish(self, cmd: RakeCommand, outcome: RakeOutcome, reason: str, t0_ns: int) -> None:
        latency = None
        # Shutting down: the halt and the retract are sent, but not waited for (the controller, or
        # the sim, may be stopping too): the process must exit within seconds.
        shutting_down = self._stop.is_set()
        if self._abort is not None:
            _o, _r, halt_id, t_mono = self._abort
            st = None if shutting_down else self.backend.wait_halted(halt_id, self.config.halt_confirm_s)
            if st is not None:
                latency = max(0, st.received_mono_ns - t_mono)
            self._set_phase(RakeState.STOPPED)
        end = self.backend.status()
        self._set_phase(RakeState.RETRACTING)
        if not self.backend.retract(timeout_s=5.0, stop=self._stop) and not shutting_down:
            log.error("rake %s: retract did not finish", cmd.rake_id)
        with self._lock:
            self.busy = False
            self.rake_id = None
        self._set_phase(RakeState.IDLE)
        self._result(cmd, outcome, reason, stop_xy=(end.x, end.y) if end else None,
                     path_s_m=end.path_s_m if end else 0.0, duration_s=(self.clock.now_ns() - t0_ns) / 1e9,
                     halt_latency_ns=latency)

    def _result(self, cmd: RakeCommand, outcome: RakeOutcome, reason: str = "", **extra) -> None:
        self._publish_result(RakeResult(rake_id=cmd.rake_id, outcome=outcome, reason=reason,
                                        start=tuple(cmd.start), **extra))


def _fresher(received_ns: int, stamped_ns: int, now_ns: int | None = None) -> int:
    """How new an input is, on the service clock: its own stamp when that is later than our clock at
    receipt (a sim clock follows ClockTicks, which can arrive in a burst after the data they precede:
    judging by the receipt time then calls a sample 1.6 s stale that is 20 ms old). A stamp more than
    STAMP_AHEAD_MAX_NS ahead of our clock `now_ns` (default: at receipt) is not trusted."""
    now_ns = received_ns if now_ns is None else now_ns
    if received_ns < stamped_ns <= now_ns + STAMP_AHEAD_MAX_NS:
        return stamped_ns
    return received_ns


class _AnyEvent:
    """`is_set()` of several events (what the backend's waits poll)."""

    def __init__(self, *events: threading.Event, check: Callable[[], None] | None = None):
        self._events, self._check = events, check

    def is_set(self) -> bool:
        if self._check is not None:
            self._check()
        return any(e.is_set() for e in self._events)
