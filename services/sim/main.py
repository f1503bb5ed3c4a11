"""The simulator process: the world clock, the arm controller, the F/T sensor, and ground truth.

It stands in for hardware and speaks as the hardware does:
  arm controller  subscribes rover/hw/arm/cmd (ArmHwCommand), publishes rover/hw/arm/state
                  (ArmHwState) every 2 ms control tick while the arm moves (capped at 1 kHz wall
                  when faster than real time), every 20 ms at rest; always at once after a halt
                  or a mode change; halts by itself when the arm driver's liveliness token goes
                  (rover/alive/arm_driver: a dead driver, or the router between them gone)
  F/T sensor      three CAN frames per sample (shared/ft300.dbc) on a python-can bus, by default
                  the grains_loopback TCP hub; the sensor model and the physics run at the sensor
                  rate (at most one sample per control tick, so <= 500 Hz)
  clock           owns the sim clock and publishes rover/clock (ClockTick) every 10 ms of sim time
                  (50 ms at rest), at most every 2 ms of wall time
  ground truth    sim/truth/probe (TruthSample) per sensor sample while the probe is in the bed,
                  sim/truth/scene (SceneTruth) at start and every 5 s of wall time
  fault hook      sim/control/fault (SimFaultCommand, from the fault-injection bench): freeze_sensor
                  repeats the sensor's last reading for a while (a stuck sensor, counted frozen_sensor)
Flow control: subscribes rover/flow/* (FlowAck). With `--flow-consumers a,b` the sim never emits
sensor sample n while some listed consumer has acknowledged less than n - `--flow-lag` (a consumer
that joins or restarts counts as caught up at that moment; consumers ack at least every 0.1 s); so
`--speed 0` (as fast as possible) runs exactly as fast as the slowest consumer while the arm moves,
and no sample is dropped for being too fast; while the arm is at rest it runs at 1x (REST_SPEED).
`--speed N` paces sim time at N x wall time (it never bursts to catch up after an overload: it
slips instead).
"""
from __future__ import annotations

import logging
import math
import sys
import threading
import time

import can
import numpy as np

from shared.clock import ManualClock, SimClock
from shared.flow import FlowGate
from shared.lifecycle import Service, run_service
from shared.messages import ArmHwCommand, ArmHwState, ClockTick, SceneTruth, SimWorldCommand, TruthSample
from shared.topics import LIVELINESS_PREFIX

log = logging.getLogger("grains.sim")

CONTROL_DT_NS = 2_000_000           # 500 Hz controller
CLOCK_TICK_SIM_NS = 10_000_000      # ClockTick every 10 ms of sim time ...
CLOCK_TICK_MIN_WALL_S = 0.002       # ... but at most 500 per wall second
STATE_MIN_WALL_S = 0.001            # arm state at most 1 kHz wall when faster than real time
# At rest (nothing moves) the arm state goes out at 50 Hz and the clock at 20 Hz of sim time: an idle
# graph must cost next to nothing (every service follows the clock); a command or mode change is
# reported at once all the same.
STATE_REST_NS = 20_000_000
CLOCK_TICK_REST_NS = 50_000_000
SCENE_REPEAT_WALL_S = 5.0
NO_OBJECT_GAP_M = 10.0              # gap reported when no object is in reach (JSON has no inf)
MAX_SUBSTEP_M = 0.001               # physics substeps of <= 1 mm between sensor samples
# At --speed 0 sim time races only while the arm moves; at rest it follows wall time, so a planner
# that thinks for 2 s sees 2 s pass (not minutes), and an idle graph costs what it costs at 1x.
REST_SPEED = 1.0
MOVING_MODES = ("penetrating", "moving", "retracting")
RESUME_WAIT_S = 1.5                 # services heartbeat at least once a wall second
RESUME_MARGIN_NS = 100_000_000      # start a little after the newest time any service saw


class Sim(Service):
    name = "sim"
    reads_ground_truth = True       # it is the ground truth

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--scene", default="sandbox_square", help="scene name or JSON path")
        p.add_argument("--material", default=None, help="refill the scene's bed with this material")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--planet", default="earth")
        p.add_argument("--packing", type=float, default=None)
        p.add_argument("--speed", type=float, default=1.0, help="sim time / wall time; 0 = as fast as consumers allow")
        p.add_argument("--flow-consumers", default="", help="comma list of consumers whose FlowAck holds the sim")
        p.add_argument("--flow-lag", type=int, default=12,
                       help="samples the sim may run ahead of a consumer (12 at 62.5 Hz = 0.19 s, under the driver's 0.25 s force deadline)")
        p.add_argument("--flow-release-s", type=float, default=3.0,
                       help="wall seconds without an ack after which a consumer no longer holds the sim")
        p.add_argument("--can-interface", default="grains_loopback")
        p.add_argument("--can-channel", default="tcp/127.0.0.1:7460")
        p.add_argument("--sensor-rate", type=float, default=62.5, help="F/T sample rate, Hz (<= 500)")
        p.add_argument("--penetrate-speed", type=float, default=0.02, help="m/s")
        p.add_argument("--retract-speed", type=float, default=0.05, help="m/s")

    def setup(self):
        from services.sim.ft_model import FTSensorModel
        from services.sim.hardware import FtCanEncoder, SimArmController
        a = self.args
        if a.speed < 0:
            raise ValueError("--speed must be >= 0")
        if not 0 < a.sensor_rate <= 500:
            raise ValueError("--sensor-rate must be in (0, 500] Hz")
        if not isinstance(self.clock, SimClock):
            # Run standalone on a wall-clock bus: the sim still owns sim time and stamps with it.
            self.clock = ManualClock(0)
            self.bus.clock = self.clock
        self.planet = a.planet
        self.bed = self._build_bed(a.scene, a.material, a.seed, a.planet, a.packing)
        self.scene = self.bed.scene
        bed_box = self.scene.bed
        home = ((bed_box.x_min + bed_box.x_max) / 2, (bed_box.y_min + bed_box.y_max) / 2)
        self.arm = SimArmController(self.bed, penetrate_speed_m_s=a.penetrate_speed,
                                    retract_speed_m_s=a.retract_speed, start_xy=home)
        self._world_requests: list[SimWorldCommand] = []
        self.sensor = FTSensorModel(rate_hz=a.sensor_rate, seed=a.seed + 7919)
        self.encoder = FtCanEncoder()
        self.canbus = can.Bus(interface=a.can_interface, channel=a.can_channel)
        consumers = [c for c in a.flow_consumers.split(",") if c]
        # the other consumers read ft_reader's wrench samples: without it their acks cannot move on
        self.gate = FlowGate(consumers, a.flow_lag, a.flow_release_s,
                             upstream="ft_reader" if "ft_reader" in consumers else None)
        self.pub_state = self.bus.publisher("arm_hw_state")
        self.pub_clock = self.bus.publisher("clock")
        self.pub_truth = self.bus.publisher("truth")
        self.pub_scene = self.bus.publisher("scene")
        self._state_lock = threading.Lock()
        self._wake = threading.Event()      # a command arrived: the paced loop stops waiting
        self.bus.subscribe("arm_hw_cmd", self._on_cmd)
        self.bus.subscribe("sim_world", lambda cmd, _k: self._world_requests.append(cmd))
        self._frozen_until = 0.0                 # wall monotonic: the sensor repeats itself until then
        self._last_measured = None
        self.bus.subscribe("sim_fault", self._on_fault)
        self.bus.subscribe("flow_ack", lambda ack, _k: self.gate.on_ack(ack.consumer, ack.last_seq))
        # The controller's own watchdog (a UR stops when its RTDE control client goes away): the arm
        # driver's liveliness token gone (a dead driver, or our router gone) halts any motion.
        self.bus.liveliness_subscribe(f"{LIVELINESS_PREFIX}/arm_driver", self._on_driver_liveliness)
        for c in consumers:     # a dead consumer releases the gate at once
            self.bus.liveliness_subscribe(f"{LIVELINESS_PREFIX}/{c}",
                                          lambda _key, alive, c=c: self.gate.on_liveliness(c, alive))
        self.sensor_seq = 0
        self._phys_xy: tuple[float, float] | None = None
        self.counters.update(sensor_samples=0, can_errors=0, flow_waits=0, flow_releases=0, halts=0, slips=0,
                             frozen_sensor=0, driver_lost_halts=0)

    @staticmethod
    def _build_bed(scene_name, material, seed, planet, packing):
        from services.sim.physics import GranularBed
        from services.sim.scene import load_scene

        scene = load_scene(scene_name)
        if material:
            scene = scene.with_material(material, packing)
        return GranularBed(scene, seed=seed, planet=planet, packing=packing)

    def _switch_world(self) -> None:
        """Apply a pending SimWorldCommand between control ticks, only while the arm is idle."""
        cmd = self._world_requests[0]
        if self.arm.buried or self.arm.mode not in ("idle", "halted", "fault"):
            return   # wait for the current motion to end
        self._world_requests.pop(0)
        a = self.args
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

    def _on_fault(self, cmd, _key) -> None:
        if cmd.kind == "freeze_sensor":
            log.warning("fault injected: the F/T sensor freezes for %.1f s", cmd.duration_s)
            self._frozen_until = time.monotonic() + cmd.duration_s

    # --- arm link -------------------------------------------------------------------------------
    def _on_cmd(self, cmd, _key) -> None:
        self.arm.command(cmd)
        self._wake.set()
        if cmd.op == "halt":
            # The halt took effect now: report it at once, not at the next tick.
            self.counters["halts"] += 1
            self._publish_state()

    def _on_driver_liveliness(self, _key, alive: bool) -> None:
        if alive or self.arm.mode not in MOVING_MODES:
            return
        log.warning("arm_driver is gone (liveliness lost) while the arm is %s: halting", self.arm.mode)
        self.counters["driver_lost_halts"] += 1
        self._on_cmd(ArmHwCommand(cmd_id=self.arm.last_cmd_id, op="halt"), "")

    def _publish_state(self) -> None:
        with self._state_lock:
            self.pub_state.put(ArmHwState(**self.arm.state_fields()))
            self._last_state_wall = time.monotonic()

    # --- sensor and truth -----------------------------------------------------------------------------
    def _sensor_sample(self, t_ns: int) -> None:
        x, y, vx, vy, buried = self.arm.motion()
        truth = None
        if buried:
            if self._phys_xy is None:
                self._phys_xy = (x, y)
            px, py = self._phys_xy
            n_sub = max(1, int(math.ceil(math.hypot(x - px, y - py) / MAX_SUBSTEP_M)))
            dt = 1.0 / self.args.sensor_rate
            wrench = np.zeros(6)
            for k in range(1, n_sub + 1):
                f = k / n_sub
                w, truth = self.bed.step(px + (x - px) * f, py + (y - py) * f, vx, vy, dt / n_sub)
                wrench += w / n_sub
            self._phys_xy = (x, y)
        else:
            self._phys_xy = None
            wrench = np.zeros(6)
        self.sensor_seq += 1
        measured = self.sensor.measure(wrench, t_ns / 1e9)
        if self._last_measured is not None and time.monotonic() < self._frozen_until:
            measured = self._last_measured
            self.counters["frozen_sensor"] += 1
        self._last_measured = measured
        for frame in self.encoder.frames(self.sensor_seq, t_ns // 1000, measured):
            try:
                self.canbus.send(frame)
            except can.CanError:
                self.counters["can_errors"] += 1
        self.counters["sensor_samples"] += 1
        if truth is not None:
            gap = truth.gap_m if math.isfinite(truth.gap_m) else NO_OBJECT_GAP_M
            self.pub_truth.put(TruthSample(x=truth.x_m, y=truth.y_m, gap_m=gap, contact=bool(truth.contact),
                                           nearest_object=truth.nearest_object))

    def _publish_scene(self) -> None:
        self.pub_scene.put(SceneTruth(scene=self.scene.name, material=self.scene.material.name,
                                      planet=str(self.planet), objects=[o.to_dict() for o in self.scene.objects]))

    # --- the world loop ---------------------------------------------------------------------------
    def _resume_graph_time(self, wait_s: float = RESUME_WAIT_S) -> None:
        """A restarted sim must not take the graph back to t=0: every service keeps the newest sim time
        it saw (SimClock never goes back) and would ignore our clock until it caught up. If other
        services are alive, start from the newest stamp on their heartbeats (one a wall second at least)."""
        own = f"{LIVELINESS_PREFIX}/{self.name}"
        if not [k for k in self.bus.liveliness_get(f"{LIVELINESS_PREFIX}/*") if k != own]:
            return
        newest = [0]
        heard = threading.Event()

        def on_heartbeat(hb, _key):
            if hb.service != self.name and hb.header.stamp_ns > 0:
                newest[0] = max(newest[0], hb.header.stamp_ns)
                heard.set()
        sub = self.bus.subscribe("heartbeat", on_heartbeat)
        heard.wait(wait_s)
        try:
            sub.undeclare()
        except Exception:       # a fake bus hands back a plain entry
            pass
        if newest[0] > self.clock.now_ns():
            log.warning("resuming the graph's sim time at %.3f s", newest[0] / 1e9)
            self.clock.advance_to(newest[0] + RESUME_MARGIN_NS)
            self.counters["resumed_at_s"] = round(newest[0] / 1e9, 3)

    def run(self) -> None:
        self._resume_graph_time()
        speed = self.args.speed
        sensor_period_ns = int(round(1e9 / self.args.sensor_rate))
        t = self.clock.now_ns()
        t_anchor, wall_anchor = t, time.monotonic()
        next_sensor, last_tick_t, last_state_t = t + sensor_period_ns, t, t
        last_tick_wall = 0.0
        self._last_state_wall = 0.0
        self._publish_scene()
        last_scene_wall = time.monotonic()
        pace = speed
        while not self.stop.is_set():
            resting = self.arm.mode not in MOVING_MODES
            # At rest nothing moves between sensor samples: step straight to the next one (a command
            # wakes the wait early and the controller is back to 2 ms ticks on its next step).
            t += max(CONTROL_DT_NS, next_sensor - t) if resting else CONTROL_DT_NS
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
            if t >= next_sensor:
                if not self.gate.wait_for(self.sensor_seq + 1, self.stop):
                    break
                self.counters["flow_waits"] = self.gate.waits
                self.counters["flow_releases"] = self.gate.releases
            if self._world_requests:
                self._switch_world()
            self.clock.advance_to(t, pace)
            self.arm.tick(t)
            if t >= next_sensor:
                self._sensor_sample(t)
                next_sensor += sensor_period_ns
            now = time.monotonic()
            state_period = STATE_REST_NS if resting else CONTROL_DT_NS
            if self.arm.changed.is_set() or (t - last_state_t >= state_period
                                             and (pace and pace <= 1 or now - self._last_state_wall >= STATE_MIN_WALL_S)):
                self.arm.changed.clear()
                self._publish_state()
                last_state_t = t
            tick_period = CLOCK_TICK_REST_NS if resting else CLOCK_TICK_SIM_NS
            if t - last_tick_t >= tick_period and now - last_tick_wall >= CLOCK_TICK_MIN_WALL_S:
                self.pub_clock.put(ClockTick(sim_time_ns=t, speed=pace))
                last_tick_t, last_tick_wall = t, now
            if now - last_scene_wall >= SCENE_REPEAT_WALL_S:
                self._publish_scene()
                last_scene_wall = now

    def close(self) -> None:
        self.canbus.shutdown()


def main(argv: list[str] | None = None) -> int:
    return run_service(Sim, argv)


if __name__ == "__main__":
    sys.exit(main())
