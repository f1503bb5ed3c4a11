"""The simulator's pure core: the world loop (sim clock, arm controller ticks, sensor samples and
ground truth) over a granular bed, with the pacing and flow-control rules of services/sim/main.py.

No bus, no zenoh, no CAN bus: main.py hands the core one publish function per output (`Outputs`,
`send_frames` for the sensor's CAN frames) and the FlowGate, and calls `on_rate_divisor` for each
FT_CONFIG frame the sensor receives (SampleSchedule: one sample out every N sensor periods, the
physics every period); one thread runs `run(stop)`.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np

from services.sim.ft_model import FTSensorModel
from services.sim.hardware import FtCanEncoder, SimArmController
from shared.clock import Clock
from shared.flow import FlowGate
from shared.ft300 import MAX_RATE_DIVISOR
from services.sim.physics import GranularBed
from services.sim.scene import load_scene
from shared.messages import ArmHwCommand, ArmHwState, ClockTick, SceneTruth, SimWorldCommand, TruthSample

log = logging.getLogger("grains.sim")


CONTROL_DT_NS = 2_000_000           # 500 Hz controller
# A ClockTick every 50 ms of sim time, moving or not, but at most 500 per wall second. Every service
# follows the clock (ten subscribers), so at 100 Hz while moving it was half of all the messages
# delivered during a rake; services need it only for deadlines of 0.1 s and more (stale force 1 s,
# heartbeats 0.5 s) and stamp their data with it, which at rest (the tare dwell included) was already
# at this resolution. The sim's own stamps (arm state, CAN frames) keep the 2 ms control tick.
CLOCK_TICK_NS = 50_000_000
# At rest every 200 ms: the tick is the idle graph's biggest stream (ten subscribers); nothing at
# rest waits on less than 0.5 s, and a command moves the arm, whose first moving step sends the next
# tick at once (50 ms apart from then on).
CLOCK_TICK_REST_NS = 200_000_000
CLOCK_TICK_MIN_WALL_S = 0.002
STATE_MIN_WALL_S = 0.001            # arm state at most 1 kHz wall when faster than real time
# The arm state goes out every 10th control tick while the arm moves (50 Hz, the arm driver's public
# probe state; at 500 Hz the state was the graph's biggest stream, and at 100 Hz the two arm states
# were still half the messages of a rake: docs/graph.md), and at 5 Hz at rest (nothing changes
# then; the driver's probe state is 5 Hz at rest too): an idle graph must cost next to nothing.
# A halt, a command or a mode change is reported at once all the same.
STATE_MOVING_NS = 20_000_000
STATE_REST_NS = 200_000_000
SCENE_REPEAT_WALL_S = 5.0
NO_OBJECT_GAP_M = 10.0              # gap reported when no object is in reach (JSON has no inf)
MAX_SUBSTEP_M = 0.001               # physics substeps of <= 1 mm between sensor samples
# At --speed 0 sim time races only while the arm moves; at rest it follows wall time, so a planner
# that thinks for 2 s sees 2 s pass (not minutes), and an idle graph costs what it costs at 1x.
REST_SPEED = 1.0
MOVING_MODES = ("penetrating", "moving", "retracting")


@dataclass(frozen=True)
class Settings:
    scene: str = "sandbox_square"     # scene name or JSON path
    material: str | None = None       # refill the scene's bed with this material
    seed: int = 0
    planet: str = "earth"
    packing: float | None = None
    speed: float = 1.0                # sim time / wall time; 0 = as fast as the flow consumers allow
    sensor_rate: float = 62.5         # F/T sample rate, Hz (<= 500)
    penetrate_speed: float = 0.02     # m/s
    retract_speed: float = 0.05       # m/s


class SampleSchedule:
    """When the F/T stand-in samples: every sensor period it steps the physics, and every
    `divisor`-th period (FT_CONFIG from ft_reader; 1 = full rate) a sample goes out. Pure: sim time in.

    A slower divisor lets the sample already due go out, then one every N periods; a faster one
    makes the next sample due one full period after the change (the period grid restarts there),
    never what is left of a rest period."""

    def __init__(self, period_ns: int, t0_ns: int):
        self.period_ns = period_ns
        self.next_period_ns = t0_ns + period_ns     # the next sensor period (physics)
        self.next_emit_ns = self.next_period_ns     # the next period whose sample goes out
        self.divisor = 1

    def period_due(self, t_ns: int) -> bool:
        return t_ns >= self.next_period_ns

    def emit_due(self, t_ns: int) -> bool:
        return t_ns >= self.next_period_ns and t_ns >= self.next_emit_ns

    def period_done(self, emitted: bool) -> None:
        if emitted:
            self.next_emit_ns = self.next_period_ns + self.divisor * self.period_ns
        self.next_period_ns += self.period_ns

    def set_divisor(self, divisor: int, t_ns: int) -> bool:
        """Apply a divisor at sim time t_ns; True if it changed."""
        if divisor == self.divisor:
            return False
        if divisor < self.divisor:
            due = t_ns + self.period_ns
            if due < self.next_emit_ns:
                self.next_period_ns = self.next_emit_ns = due
        self.divisor = divisor
        return True


@dataclass(frozen=True)
class Outputs:
    state: Callable[[ArmHwState], object]
    clock: Callable[[ClockTick], object]
    truth: Callable[[TruthSample], object]
    scene: Callable[[SceneTruth], object]
    send_frames: Callable[[list[can.Message]], None]   # one sample's frames; raises can.CanError when they cannot go out


class SimCore:
    def __init__(self, settings: Settings, clock: Clock, out: Outputs, gate: FlowGate, counters: dict | None = None):
        a = self.settings = settings
        if a.speed < 0:
            raise ValueError("--speed must be >= 0")
        if not 0 < a.sensor_rate <= 500:
            raise ValueError("--sensor-rate must be in (0, 500] Hz")
        self.clock, self.out, self.gate = clock, out, gate
        self.counters = counters if counters is not None else {}
        self.planet = a.planet
        self.bed = self._build_bed(a.scene, a.material, a.seed, a.planet, a.packing)
        self.scene = self.bed.scene
        bed_box = self.scene.bed
        home = ((bed_box.x_min + bed_box.x_max) / 2, (bed_box.y_min + bed_box.y_max) / 2)
        self.arm = SimArmController(self.bed, penetrate_speed_m_s=a.penetrate_speed,
                                    retract_speed_m_s=a.retract_speed, start_xy=home)
        self.world_requests: list[SimWorldCommand] = []
        self.sensor = FTSensorModel(rate_hz=a.sensor_rate, seed=a.seed + 7919)
        self.encoder = FtCanEncoder()
        self._state_lock = threading.Lock()
        self._wake = threading.Event()      # a command arrived: the paced loop stops waiting
        self._last_state_wall = 0.0
        self.sensor_seq = 0
        self._phys_xy: tuple[float, float] | None = None
        self._frozen_until = 0.0                 # wall monotonic: the sensor repeats itself until then
        self._last_measured = None
        # The sensor's output-rate divisor from ft_reader's FT_CONFIG frame (on_rate_divisor, called by
        # main.py's CAN reader thread); the loop hands it to its SampleSchedule.
        self._requested_divisor = 1
        self.schedule: SampleSchedule | None = None     # made by run()
        self.counters.update(sensor_samples=0, can_errors=0, flow_waits=0, flow_releases=0, halts=0, slips=0,
                             frozen_sensor=0, driver_lost_halts=0, rate_divisor=1, rate_changes=0)

    def on_world(self, cmd: SimWorldCommand) -> None:
        self.world_requests.append(cmd)

    def on_fault(self, cmd) -> None:
        if cmd.kind == "freeze_sensor":
            log.warning("fault injected: the F/T sensor freezes for %.1f s", cmd.duration_s)
            self._frozen_until = time.monotonic() + cmd.duration_s

    def on_rate_divisor(self, divisor: int) -> None:
        """FT_CONFIG from the CAN bus (any thread): stream one sample every `divisor` periods."""
        d = min(max(1, int(divisor)), MAX_RATE_DIVISOR)
        if d == self._requested_divisor:
            return                          # ft_reader repeats its frame now and then
        self._requested_divisor = d
        sched = self.schedule
        if sched is None or d < sched.divisor:
            self._wake.set()                # a faster rate takes effect now, not a rest period later

    def on_driver_liveliness(self, alive: bool) -> None:
        if alive or self.arm.mode not in MOVING_MODES:
            return
        log.warning("arm_driver is gone (liveliness lost) while the arm is %s: halting", self.arm.mode)
        self.counters["driver_lost_halts"] += 1
        self.on_cmd(ArmHwCommand(cmd_id=self.arm.last_cmd_id, op="halt"))

    @staticmethod
    def _build_bed(scene_name, material, seed, planet, packing):
        scene = load_scene(scene_name)
        if material:
            scene = scene.with_material(material, packing)
        return GranularBed(scene, seed=seed, planet=planet, packing=packing)

    def switch_world(self) -> None:
        """Apply a pending SimWorldCommand between control ticks, only while the arm is idle."""
        cmd = self.world_requests[0]
        if self.arm.buried or self.arm.mode not in ("idle", "halted", "fault"):
            return   # wait for the current motion to end
        self.world_requests.pop(0)
        a = self.settings
        try:
            bed = self._build_bed(cmd.scene, cmd.material, a.seed if cmd.seed is None else cmd.seed,
                                  cmd.planet or self.planet, cmd.packing)
        except (KeyError, ValueError, FileNotFoundError) as exc:
            log.error("cannot load world %s: %s", cmd.scene, exc)
            return
        self.planet = cmd.planet or self.planet
        self.bed, self.scene = bed, bed.scene
        self.arm.bed = bed
        self._phys_xy = None
        log.info("world is now %s (%s, %s)", self.scene.name, self.scene.material.name, self.planet)
        self._publish_scene()

    # --- arm link -------------------------------------------------------------------------------
    def on_cmd(self, cmd: ArmHwCommand) -> None:
        self.arm.command(cmd)
        self._wake.set()
        if cmd.op == "halt":
            # The halt took effect now: report it at once, not at the next tick.
            self.counters["halts"] += 1
            self._publish_state()

    def _publish_state(self) -> None:
        with self._state_lock:
            self.out.state(ArmHwState(**self.arm.state_fields()))
            self._last_state_wall = time.monotonic()

    # --- sensor and truth -----------------------------------------------------------------------------
    def _physics(self) -> tuple[np.ndarray, object]:
        """One sensor period of the bed under the probe: (true wrench, truth or None). Runs every
        sensor period whatever the output rate, so the physics does not depend on it."""
        x, y, vx, vy, buried = self.arm.motion()
        truth = None
        if buried:
            if self._phys_xy is None:
                self._phys_xy = (x, y)
            px, py = self._phys_xy
            n_sub = max(1, int(math.ceil(math.hypot(x - px, y - py) / MAX_SUBSTEP_M)))
            dt = 1.0 / self.settings.sensor_rate
            wrench = np.zeros(6)
            for k in range(1, n_sub + 1):
                f = k / n_sub
                w, truth = self.bed.step(px + (x - px) * f, py + (y - py) * f, vx, vy, dt / n_sub)
                wrench += w / n_sub
            self._phys_xy = (x, y)
        else:
            self._phys_xy = None
            wrench = np.zeros(6)
        return wrench, truth

    def _sensor_sample(self, t_ns: int) -> None:
        wrench, truth = self._physics()
        self.sensor_seq += 1
        measured = self.sensor.measure(wrench, t_ns / 1e9)
        if self._last_measured is not None and time.monotonic() < self._frozen_until:
            measured = self._last_measured
            self.counters["frozen_sensor"] += 1
        self._last_measured = measured
        frames = self.encoder.frames(self.sensor_seq, t_ns // 1000, measured)
        try:
            self.out.send_frames(frames)
        except can.CanError:
            self.counters["can_errors"] += len(frames)
        self.counters["sensor_samples"] += 1
        if truth is not None:
            gap = truth.gap_m if math.isfinite(truth.gap_m) else NO_OBJECT_GAP_M
            self.out.truth(TruthSample(x=truth.x_m, y=truth.y_m, gap_m=gap, contact=bool(truth.contact),
                                           nearest_object=truth.nearest_object))

    def _publish_scene(self) -> None:
        self.out.scene(SceneTruth(scene=self.scene.name, material=self.scene.material.name,
                                      planet=str(self.planet), objects=[o.to_dict() for o in self.scene.objects]))

    # --- the world loop ---------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        speed = self.settings.speed
        sensor_period_ns = int(round(1e9 / self.settings.sensor_rate))
        t = self.clock.now_ns()
        t_anchor, wall_anchor = t, time.monotonic()
        self.schedule = sched = SampleSchedule(sensor_period_ns, t)
        last_tick_t, last_state_t = t, t
        last_tick_wall = 0.0
        self._last_state_wall = 0.0
        self._publish_scene()
        last_scene_wall = time.monotonic()
        pace = speed
        while not stop.is_set():
            resting = self.arm.mode not in MOVING_MODES
            # At rest nothing moves between sensor samples: step straight to the next one (a command
            # wakes the wait early and the controller is back to 2 ms ticks on its next step).
            t += max(CONTROL_DT_NS, sched.next_period_ns - t) if resting else CONTROL_DT_NS
            if speed == 0 and (REST_SPEED if resting else 0.0) != pace:
                pace = REST_SPEED if resting else 0.0
                t_anchor, wall_anchor = t, time.monotonic()
            if pace > 0:
                target = wall_anchor + (t - t_anchor) / 1e9 / pace
                lag = target - time.monotonic()
                if lag > 0:
                    if self._wake.wait(lag):
                        self._wake.clear()
                        t_anchor, wall_anchor = t, time.monotonic()   # a command came: act on it now
                elif lag < -0.1:            # overloaded: slip, never burst to catch up
                    t_anchor, wall_anchor = t, time.monotonic()
                    self.counters["slips"] += 1
            if self._requested_divisor != sched.divisor and sched.set_divisor(self._requested_divisor, t):
                self.counters["rate_divisor"] = sched.divisor
                self.counters["rate_changes"] += 1
                log.info("F/T output: one sample every %d period(s), %.2f Hz", sched.divisor,
                         self.settings.sensor_rate / sched.divisor)
            emit = sched.emit_due(t)
            if emit:
                if not self.gate.wait_for(self.sensor_seq + 1, stop):
                    break
                self.counters["flow_waits"] = self.gate.waits
                self.counters["flow_releases"] = self.gate.releases
            if self.world_requests:
                self.switch_world()
            self.clock.advance_to(t, pace)
            self.arm.tick(t)
            if sched.period_due(t):
                if emit:
                    self._sensor_sample(t)
                else:
                    self._physics()             # a period whose sample the divisor skips
                sched.period_done(emit)
            now = time.monotonic()
            state_period = STATE_REST_NS if resting else STATE_MOVING_NS
            if self.arm.changed.is_set() or (t - last_state_t >= state_period
                                             and (pace and pace <= 1 or now - self._last_state_wall >= STATE_MIN_WALL_S)):
                self.arm.changed.clear()
                self._publish_state()
                last_state_t = t
            tick_period = CLOCK_TICK_REST_NS if resting else CLOCK_TICK_NS
            if t - last_tick_t >= tick_period and now - last_tick_wall >= CLOCK_TICK_MIN_WALL_S:
                self.out.clock(ClockTick(sim_time_ns=t, speed=pace))
                last_tick_t, last_tick_wall = t, now
            if now - last_scene_wall >= SCENE_REPEAT_WALL_S:
                self._publish_scene()
                last_scene_wall = now
