"""arm_driver core against the simulator's arm controller, in-process over a FakeNetwork.

A small world thread plays the sim: it advances a ManualClock by 2 ms control ticks (paced at
~5x real time so the driver's threads keep up), ticks the real SimArmController, publishes its
ArmHwState, feeds force samples and a detector heartbeat on request. The driver talks to it
through the real SimArmBackend, exactly as in the sim profile, only without zenoh.
"""
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from services.arm_driver.core import ArmDriverCore, DriverConfig, Limits, validate
from services.sim.hardware import SimArmController
from services.arm_driver.backend import SimArmBackend
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.topics import liveliness_key
from shared.messages import (ArmHwState, FlowAck, Heartbeat, RakeCommand, RakeOutcome, RakeState, StopCommand,
                             WrenchSample)

DEADLINE_S = 20.0


class StubBed:
    def __init__(self, can_penetrate=True):
        self.can_penetrate = can_penetrate
        self.raking = False

    def penetrate(self, x, y, depth_m):
        return self.can_penetrate

    def begin_rake(self, x, y, depth_m):
        self.raking = True

    def end_rake(self):
        self.raking = False

    def step(self, x, y, vx, vy, dt):
        return np.zeros(6), SimpleNamespace(gap_m=1.0, contact=False, nearest_object=None, x_m=x, y_m=y)


class World:
    """The sim stand-in: clock, arm controller, force feed, detector heartbeat."""

    def __init__(self, net, bed, speedup=5.0):
        self.clock = ManualClock(1_000_000_000)
        self.arm = SimArmController(bed, penetrate_speed_m_s=0.2, retract_speed_m_s=0.5, start_xy=(0.1, 0.1))
        self.bus = net.bus("sim", self.clock)
        self.bus.liveliness_token(liveliness_key("sim"))   # the controller's end of the arm link
        self.det_bus = net.bus("jamming_detector", self.clock)
        self.bus.subscribe("arm_hw_cmd", lambda cmd, _k: self.arm.command(cmd))
        self.pub_state = self.bus.publisher("arm_hw_state")
        self.pub_wrench = net.bus("ft_reader", self.clock).publisher("wrench")
        self.pub_hb = self.det_bus.publisher("heartbeat", service="jamming_detector")
        self.feed_force, self.detector_alive, self.detector_ready = True, True, True
        self.force_n = 0.5
        self.speedup = speedup
        self.dead = False
        self.holding = False            # the loop has seen `held` (a publication in flight is out)
        self.held = False               # sim time held (what flow control does to the real sim)
        self.wall_offset_ns = 0         # the driver's wall clock runs with sim time, plus this
        self.stop = threading.Event()
        self.seq = 0
        self.force_valid = True         # False: samples flagged untrustworthy (a frozen sensor)
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def die(self):
        """The sim process ends: nothing more is published and its liveliness token goes."""
        self.dead = True
        self.bus.close()

    def _loop(self):
        tick, wall0 = 0, time.monotonic()
        while not self.stop.is_set() and not self.dead:
            if self.held:
                self.holding = True     # past its last publication: nothing more comes until released
                self.stop.wait(0.002)   # a held world: nothing moves, nothing is published
                wall0 = time.monotonic() - tick * 0.002 / self.speedup
                continue
            self.holding = False
            tick += 1
            self.clock.tick(0.002)
            self.arm.tick(self.clock.now_ns())
            self.pub_state.put(ArmHwState(**self.arm.state_fields()))
            if tick % 8 == 0 and self.feed_force:
                self.seq += 1
                self.pub_wrench.put(WrenchSample(fx=self.force_n, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=self.force_n,
                                                 sample_ns=self.clock.now_ns(), sensor_seq=self.seq, tared=True),
                                    valid=self.force_valid)
            if tick % 100 == 0 and self.detector_alive:
                self.pub_hb.put(Heartbeat(service="jamming_detector", pid=1, uptime_s=1.0, ready=self.detector_ready))
            lag = wall0 + tick * 0.002 / self.speedup - time.monotonic()
            if lag > 0:
                self.stop.wait(lag)     # pacing the simulated world, not waiting for a condition


@pytest.fixture
def rig():
    net = FakeNetwork()
    bed = StubBed()
    world = World(net, bed)
    drv_bus = net.bus("arm_driver", world.clock)
    backend = SimArmBackend(drv_bus)
    states, results = [], []
    pub_state, pub_result = drv_bus.publisher("probe_state"), drv_bus.publisher("rake_result")

    def on_state(msg):
        pub_state.put(msg)
        states.append(msg)

    def on_result(msg):
        pub_result.put(msg)
        results.append(msg)
    core = ArmDriverCore(backend, world.clock, on_state, on_result,
                         Limits(workspace=(0.0, 0.5, 0.0, 0.5)),
                         DriverConfig(tare_dwell_s=0.1, penetrate_speed_m_s=0.2),
                         wall_ns=lambda: world.clock.now_ns() + world.wall_offset_ns)
    drv_bus.subscribe("stop", lambda m, _k: core.on_stop(m))
    drv_bus.subscribe("wrench", lambda m, _k: core.on_wrench(m))
    drv_bus.subscribe("heartbeat", lambda m, _k: core.on_detector_heartbeat(m), service="jamming_detector")
    drv_bus.subscribe("rake_cmd", lambda m, _k: core.on_rake_cmd(m))
    world.thread.start()
    backend.connect(timeout_s=5.0)
    stop = threading.Event()
    worker = threading.Thread(target=core.run, args=(stop,), daemon=True)
    worker.start()
    rig = SimpleNamespace(net=net, world=world, bed=bed, core=core, states=states, results=results,
                          cmd=net.bus("operator", world.clock).publisher("rake_cmd"),
                          stop_pub=net.bus("operator", world.clock).publisher("stop"))
    _wait(lambda: core.detector_seen_ns is not None and core.last_wrench_ns is not None, "first inputs")
    yield rig
    stop.set()
    worker.join(5.0)
    world.stop.set()
    world.thread.join(5.0)


def _wait(pred, what, timeout_s=DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)   # polling a condition against a deadline


def _rake(rig, rake_id, **kw):
    fields = dict(start=(0.1, 0.1), goal=(0.3, 0.1), kind="linear", mv=0.2, depth=0.02)
    fields.update(kw)
    rig.cmd.put(RakeCommand(rake_id=rake_id, **fields))


def _result(rig, rake_id):
    _wait(lambda: any(r.rake_id == rake_id for r in rig.results), f"result of rake {rake_id}")
    return next(r for r in rig.results if r.rake_id == rake_id)


def _hold(rig):
    """Hold sim time, and wait until the world's loop has seen it: a sample it was about to publish
    when a CPU hog descheduled it would otherwise land after the test moved the wall clock on."""
    rig.world.held = True
    _wait(lambda: rig.world.holding, "the world to hold")


def _wait_raking(rig, rake_id):
    _wait(lambda: rig.core.phase == RakeState.RAKING and rig.core.rake_id == rake_id
          and rig.world.arm.mode == "moving", "the rake to move")


def test_short_rake_reaches_goal(rig):
    _rake(rig, 1, goal=(0.12, 0.1), mv=1.0)
    res = _result(rig, 1)
    assert res.outcome == RakeOutcome.REACHED_GOAL, res.reason
    assert res.stop_xy == pytest.approx((0.12, 0.1), abs=1e-6)
    seen = [s.state for s in rig.states]
    for phase in (RakeState.PENETRATING, RakeState.RAKING, RakeState.RETRACTING, RakeState.IDLE):
        assert phase in seen
    assert rig.world.arm.z > 0 and not rig.bed.raking       # retracted


def test_stop_mid_rake_halts_the_arm(rig):
    _rake(rig, 2)
    _wait_raking(rig, 2)
    rig.stop_pub.put(StopCommand(reason="operator test", rake_id=2))
    # The stop acted in the subscriber's thread: the controller has already frozen (the driver's
    # worker may already have gone on to retract, straight up, by the time we look).
    assert rig.world.arm.halt_cmd_id is not None
    assert rig.world.arm.mode in ("halted", "retracting", "idle")
    assert rig.world.arm.vx == 0 and rig.world.arm.vy == 0
    res = _result(rig, 2)
    assert res.outcome == RakeOutcome.STOPPED_BY_OPERATOR
    assert res.halt_latency_ns is not None
    assert res.stop_xy[0] < 0.3


def test_stop_from_detector_is_named(rig):
    _rake(rig, 3)
    _wait_raking(rig, 3)
    rig.net.bus("jamming_detector").publisher("stop").put(StopCommand(reason="jamming", rake_id=3))
    assert _result(rig, 3).outcome == RakeOutcome.STOPPED_BY_DETECTOR


def test_stale_force_halts(rig):
    _rake(rig, 4)
    _wait_raking(rig, 4)
    rig.world.feed_force = False
    res = _result(rig, 4)
    assert res.outcome == RakeOutcome.STALE_FORCE
    assert rig.world.arm.halt_cmd_id is not None


def test_samples_flagged_invalid_halt_like_no_samples(rig):
    _rake(rig, 14)
    _wait_raking(rig, 14)
    rig.world.force_valid = False     # ft_reader flags a frozen sensor's samples invalid
    res = _result(rig, 14)
    assert res.outcome == RakeOutcome.STALE_FORCE
    assert rig.world.arm.halt_cmd_id is not None


def test_missing_detector_heartbeat_halts(rig):
    _rake(rig, 5)
    _wait_raking(rig, 5)
    rig.world.detector_alive = False
    assert _result(rig, 5).outcome == RakeOutcome.DETECTOR_DEADMAN


def test_wall_time_deadmen_halt_while_sim_time_is_held(rig):
    # Flow control holds sim time when a consumer stops acking (a hung detector, a stuck sensor
    # chain): nothing flows and sim time stands still, so only the wall clock can halt the arm.
    _rake(rig, 20)
    _wait_raking(rig, 20)
    _hold(rig)
    assert rig.world.arm.halt_cmd_id is None
    rig.world.wall_offset_ns = int(5e9)          # 5 s of wall time pass, no sim time
    _wait(lambda: rig.world.arm.halt_cmd_id is not None, "the halt on the wall-clock dead-man")
    assert rig.world.arm.mode == "halted"
    rig.world.held = False
    assert _result(rig, 20).outcome in (RakeOutcome.STALE_FORCE, RakeOutcome.DETECTOR_DEADMAN)


def test_a_controller_that_dies_mid_rake_gets_an_answer_at_once(rig):
    """The sim (the arm controller) dies while raking: the halt, the retract and the rake's own
    waits would each run to their wall fallback (a dead sim left `grains rake` unanswered for
    110 s); its lost token ends them, and the result names the controller."""
    _rake(rig, 24)
    _wait_raking(rig, 24)
    rig.world.die()
    res = _result(rig, 24)
    assert res.outcome == RakeOutcome.CONTROLLER_FAULT and "controller" in res.reason, res
    _rake(rig, 25)                      # refused while the controller is gone
    res = _result(rig, 25)
    assert res.outcome in (RakeOutcome.CONTROLLER_FAULT, RakeOutcome.STALE_FORCE), res


def test_stale_force_halts_a_penetration(rig):
    """The descent is watched too, not only the hold and the rake."""
    rig.world.arm.penetrate_speed = 0.002           # 10 s of sim time for 2 cm
    _rake(rig, 26)
    _wait(lambda: rig.core.phase == RakeState.PENETRATING and rig.world.arm.mode == "penetrating",
          "the probe going down")
    rig.world.feed_force = False
    res = _result(rig, 26)
    assert res.outcome == RakeOutcome.STALE_FORCE, res
    assert "descent" in res.reason
    assert res.duration_s < 5.0                     # sim seconds: halted well before the depth was reached


def test_the_descent_judges_force_in_wall_time_on_a_sim_clock(rig):
    """The F/T comes back from its rest rate only as the probe starts down: at max speed that gap was
    1.28 s of sim time in 0.11 s of wall time. The descent judges it in wall time; the rake does not."""
    _hold(rig)                                      # no sample lands while the ages are set by hand
    now = rig.world.clock.now_ns()
    wall = rig.core.wall_ns()
    rig.core.last_wrench_ns, rig.core.last_wrench_wall_ns = now - int(1.28e9), wall - int(0.11e9)
    rig.core.last_wrench_stamp_ns = rig.core.last_wrench_ns     # that sample's own stamp
    assert not rig.core._force_stale(descent=True)
    assert rig.core._force_stale()
    rig.core.last_wrench_wall_ns = wall - int(0.3e9)        # > the 0.25 s deadline in wall time too
    assert rig.core._force_stale(descent=True)


def _sample_stamped_ahead(rig, rake_id, ahead_s):
    """A held world mid-rake, and one force sample stamped `ahead_s` after the driver's clock."""
    _rake(rig, rake_id)
    _wait_raking(rig, rake_id)
    _hold(rig)
    stamp = rig.world.clock.now_ns() + int(ahead_s * 1e9)
    rig.core.on_wrench(WrenchSample(fx=1, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=1.0, sample_ns=stamp,
                                    sensor_seq=rig.world.seq + 1, tared=True))


def _advance(rig, *, sim_s, wall_s):
    """The driver's sim clock moves sim_s on while its wall clock moves wall_s."""
    rig.world.clock.tick(sim_s)
    rig.world.wall_offset_ns -= int(sim_s * 1e9) - int(wall_s * 1e9)


def test_samples_stamped_ahead_of_late_clock_ticks_are_fresh_once_the_clock_catches_up(rig):
    """A suite run: the sim's ClockTicks reached the driver 0.43 s of wall time late (4 s of sim time
    at 10x) while ft_reader's samples, stamped from the sensor's own clock, kept coming; the ticks then
    came in one burst and the last sample, stamped 4 s after our clock at its receipt, read 4 s old."""
    _sample_stamped_ahead(rig, 28, 3.9)
    _advance(rig, sim_s=4.03, wall_s=0.06)          # the burst of late ticks, 60 ms after the sample
    assert not rig.core._force_stale()
    _advance(rig, sim_s=1.2, wall_s=0.1)            # then nothing for 1.2 s of sim time
    assert rig.core._force_stale()


def test_a_stamp_far_ahead_of_the_clock_does_not_keep_the_force_fresh(rig):
    _sample_stamped_ahead(rig, 29, 100.0)
    _advance(rig, sim_s=1.2, wall_s=0.1)
    assert rig.core._force_stale()


def test_a_sim_held_for_the_detectors_refit_is_no_stale_force(rig):
    """The detector holds the sim for a refit in flight and says so (FlowAck.busy): sim time stands
    still and no force comes, for as long as the refit takes under load (5 s once in a loaded suite);
    the wall dead-man waits as the flow gate does, and halts once the busy acks stop."""
    _rake(rig, 27)
    _wait_raking(rig, 27)
    _hold(rig)
    hb = rig.net.bus("jamming_detector").publisher("heartbeat", service="jamming_detector")

    def detector_busy():            # what a busy detector sends at >= 1 Hz in wall time
        rig.core.on_detector_ack(FlowAck(consumer="jamming_detector", stream="wrench",
                                         last_seq=rig.core.last_wrench_seq, busy=True))
        hb.put(Heartbeat(service="jamming_detector", pid=1, uptime_s=1.0, ready=True))
    for _ in range(10):             # 10 s of wall time, 0 of sim time
        rig.world.wall_offset_ns += int(1e9)
        detector_busy()
        assert not rig.core._force_stale()
    assert rig.world.arm.halt_cmd_id is None
    rig.world.wall_offset_ns += int(3e9)         # the busy acks stop: the force is 13 s old
    hb.put(Heartbeat(service="jamming_detector", pid=1, uptime_s=1.0, ready=True))
    _wait(lambda: rig.world.arm.halt_cmd_id is not None, "the halt once the detector stops saying busy")
    rig.world.held = False
    assert _result(rig, 27).outcome == RakeOutcome.STALE_FORCE


@pytest.mark.parametrize("lost", ["jamming_detector", "ft_reader"])
def test_a_lost_liveliness_token_halts_at_once(rig, lost):
    _rake(rig, 21)
    _wait_raking(rig, 21)
    rig.core.on_peer_liveliness(lost, False)
    assert rig.world.arm.halt_cmd_id is not None      # in the caller's thread, before anything else
    res = _result(rig, 21)
    assert res.outcome == (RakeOutcome.DETECTOR_DEADMAN if lost == "jamming_detector" else RakeOutcome.STALE_FORCE)
    assert "liveliness" in res.reason
    _rake(rig, 22)                                    # refused until the source is back
    assert _result(rig, 22).outcome in (RakeOutcome.DETECTOR_NOT_ARMED, RakeOutcome.STALE_FORCE)
    rig.core.on_peer_liveliness(lost, True)
    _rake(rig, 23, goal=(0.12, 0.1), mv=1.0)
    assert _result(rig, 23).outcome == RakeOutcome.REACHED_GOAL


def test_force_cap_halts(rig):
    _rake(rig, 6)
    _wait_raking(rig, 6)
    rig.world.force_n = 20.0
    res = _result(rig, 6)
    assert res.outcome == RakeOutcome.FORCE_LIMIT and "cap" in res.reason


def test_unarmed_detector_refuses(rig):
    rig.world.detector_ready = False
    _wait(lambda: not rig.core.detector_ready, "an unarmed heartbeat")
    _rake(rig, 7)
    assert _result(rig, 7).outcome == RakeOutcome.DETECTOR_NOT_ARMED
    assert rig.world.arm.mode == "idle" and rig.world.arm.z > 0     # never moved


def test_penetration_failure(rig):
    rig.bed.can_penetrate = False
    _rake(rig, 8)
    res = _result(rig, 8)
    assert res.outcome == RakeOutcome.PENETRATION_FAILED and "object" in res.reason


def test_busy(rig):
    _rake(rig, 9)
    _wait_raking(rig, 9)
    _rake(rig, 10)
    assert _result(rig, 10).outcome == RakeOutcome.BUSY
    rig.stop_pub.put(StopCommand(reason="end"))
    _result(rig, 9)


@pytest.mark.parametrize("fields, words", [
    (dict(goal=(0.9, 0.1)), "workspace"),
    (dict(depth=0.2), "depth"),
    (dict(mv=1.5), "mv"),
    (dict(kind="spiral", cr=0.2), "cr"),
    (dict(kind="spiral", av=0.0), "av"),
    (dict(goal=(0.1, 0.1)), "coincide"),
    (dict(kind="spiral", start=(0.01, 0.25), goal=(0.2, 0.25), cr=0.02), "leaves the workspace"),
])
def test_bad_commands_are_refused(fields, words):
    base = dict(rake_id=1, start=(0.1, 0.1), goal=(0.3, 0.1), kind="linear", mv=0.2, depth=0.02)
    base.update(fields)
    reason, wp = validate(RakeCommand(**base), Limits(workspace=(0.0, 0.5, 0.0, 0.5)))
    assert wp is None and words in reason


def test_refusal_is_published(rig):
    _rake(rig, 11, depth=0.5)
    res = _result(rig, 11)
    assert res.outcome == RakeOutcome.REFUSED and "depth" in res.reason


def test_ur_rtde_backend_constructs_without_connecting():
    pytest.importorskip("rtde_control")
    from services.arm_driver.ur_rtde_backend import UrRtdeBackend
    b = UrRtdeBackend("127.0.0.1", origin=(0.1, 0.2, 0.3))
    assert b.status() is None and b._ctrl is None
    assert b._to_base(0.0, 0.0, 0.0)[:3] == [0.1, 0.2, 0.3]


def test_calibration_rake_needs_no_armed_detector_inside_the_container(rig):
    from dataclasses import replace
    rig.world.detector_ready = False
    _wait(lambda: not rig.core.detector_ready, "an unarmed heartbeat")
    _rake(rig, 20, goal=(0.12, 0.1), mv=1.0, purpose="calibration")
    res = _result(rig, 20)
    assert res.outcome == RakeOutcome.REFUSED and "calibration-area" in res.reason   # no container configured
    rig.core.limits = replace(rig.core.limits, calibration_area=(0.05, 0.2, 0.05, 0.2))
    _rake(rig, 21, goal=(0.3, 0.1), purpose="calibration")
    res = _result(rig, 21)
    assert res.outcome == RakeOutcome.REFUSED and "sample container" in res.reason    # leaves the container
    _rake(rig, 22, goal=(0.12, 0.1), mv=1.0, purpose="calibration")
    assert _result(rig, 22).outcome == RakeOutcome.REACHED_GOAL
    _rake(rig, 23, goal=(0.12, 0.1), mv=1.0)          # a survey rake still needs the detector
    assert _result(rig, 23).outcome == RakeOutcome.DETECTOR_NOT_ARMED


class _QuietBackend:
    def on_status(self, _cb):
        pass


def test_force_freshness_follows_the_samples_own_time_when_clock_ticks_come_late():
    # A sim clock follows ClockTicks; a burst of late ticks must not make a 20 ms old sample look
    # 1.6 s stale (a calibration rake under load was halted so).
    clock = ManualClock(10_000_000_000)
    wall = [0]
    core = ArmDriverCore(_QuietBackend(), clock, lambda _s: None, lambda _r: None,
                         config=DriverConfig(force_deadline_s=1.0), wall_ns=lambda: wall[0])   # no wall time passes ...
    sample = dict(fx=0.5, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=0.5, sensor_seq=1, tared=True)
    core.on_wrench(WrenchSample(sample_ns=clock.now_ns() + 1_580_000_000, **sample))   # our clock lags
    clock.tick(1.6)                                   # the late ticks arrive at once
    assert not core._force_stale()
    core.on_wrench(WrenchSample(sample_ns=clock.now_ns() + 60_000_000_000, **sample))  # nonsense stamp
    clock.tick(1.1)
    assert not core._force_stale()                    # ... so a late burst of ticks is forgiven ...
    wall[0] += 100_000_000
    assert core._force_stale()                        # ... but not once nothing came for 0.1 s wall


def test_a_restarted_driver_retracts_a_probe_left_in_the_bed(rig):
    """Its predecessor died mid-rake: the new driver halts and retracts before taking commands."""
    _rake(rig, 15)
    _wait_raking(rig, 15)
    backend = SimArmBackend(rig.net.bus("arm_driver", rig.world.clock))
    backend.connect(timeout_s=5.0)
    fresh = ArmDriverCore(backend, rig.world.clock, lambda _m: None, lambda _m: None)
    assert fresh.clear_the_bed()
    assert rig.world.arm.halt_cmd_id is not None
    _wait(lambda: not rig.world.arm.buried and rig.world.arm.mode == "idle" and rig.world.arm.z >= 0,
          "the probe out of the bed")
    assert not fresh.clear_the_bed()     # nothing left to recover


def _detector_core(wall):
    clock = ManualClock(10_000_000_000)
    core = ArmDriverCore(_QuietBackend(), clock, lambda _s: None, lambda _r: None,
                         config=DriverConfig(detector_deadline_s=1.5, detector_deadline_wall_s=2.0),
                         wall_ns=lambda: wall[0])
    sample = dict(fx=0.5, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=0.5, tared=True)

    def wrench(seq):
        core.on_wrench(WrenchSample(sample_ns=clock.now_ns(), sensor_seq=seq, **sample))

    def ack(seq):
        core.on_detector_ack(FlowAck(consumer="jamming_detector", stream="wrench", last_seq=seq))
    core.on_detector_heartbeat(Heartbeat(service="jamming_detector", pid=1, uptime_s=1.0, ready=True))
    return core, clock, wrench, ack


def test_a_detector_that_beats_but_scores_nothing_is_missing():
    # Its heartbeat thread alive, its scoring stuck: the force stream runs on without it.
    wall = [0]
    core, clock, wrench, ack = _detector_core(wall)
    wrench(10)
    ack(10)
    assert not core._detector_missing()
    for seq in range(11, 200):
        wrench(seq)
    assert core._detector_missing() and "has not scored the last 189" in core._detector_why()
    ack(196)                                        # caught up: alive again
    assert not core._detector_missing()


def test_on_a_sim_clock_a_detector_keeping_up_is_alive_though_its_heartbeat_is_late():
    # Sim time is gated on the detector's acks; a loaded machine delays its heartbeat, which then
    # counts in wall time only.
    wall = [0]
    core, clock, wrench, ack = _detector_core(wall)
    for seq in range(1, 200):
        clock.tick(1 / 62.5)
        wrench(seq)
        ack(seq)
    assert clock.now_ns() - core.detector_seen_ns > 1.5e9       # 3.2 s of sim time since the heartbeat ...
    wall[0] += 500_000_000
    assert not core._detector_missing()                         # ... but half a wall second
    wall[0] += 2_000_000_000
    assert core._detector_missing()                             # 2.5 wall seconds: gone
