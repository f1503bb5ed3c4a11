"""Explorer service on FakeNetwork + ManualClock: a fake arm answers rake commands; maps, observations
(0 every 1 cm, 7 at the alarm), the safety re-check before publishing, fail-safe stops."""
import argparse
import math
import threading

import numpy as np
import pytest

from services.explorer import runner
from services.explorer.main import ExplorerService
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.trajectory import TrajectorySpec, waypoints
from shared.messages import (CalibrationInfo, DetectorStatus, ExploreCommand, JammingAlarm, ProbeState, RakeCommand,
                             RakeOutcome, RakeResult, RakeState)

BOUNDS = (0.09, 0.40, 0.09, 0.38)
STATE_DT_S = 0.02       # the fake arm's probe states are 20 ms of sim time apart


def sim_clock(net: FakeNetwork) -> ManualClock:
    """The one sim clock of a test network: the fake arm drives it as it rakes (no wall time involved)."""
    if not hasattr(net, "sim_clock"):
        net.sim_clock = ManualClock(1_000_000_000)
    return net.sim_clock


class FakeArm:
    """Answers every RakeCommand: probe states at 50 Hz (the real driver: 100 Hz), then a result. Alarms on the
    rakes listed in `alarm_on` (by order), half-way along; `fault_on`: a stale-force result."""

    def __init__(self, net: FakeNetwork, alarm_on=(), fault_on=()):
        self.clock = sim_clock(net)
        self.bus = net.bus("arm_driver", self.clock)
        self.state = self.bus.publisher("probe_state")
        self.result = self.bus.publisher("rake_result")
        self.alarm = self.bus.publisher("alarm")
        self.commands: list[RakeCommand] = []
        self.results: list[tuple[float, float]] = []   # stop of each answered rake
        self.alarm_on, self.fault_on = set(alarm_on), set(fault_on)
        self.bus.subscribe("rake_cmd", lambda c, _k: threading.Thread(target=self._run, args=(c,)).start())

    def _run(self, cmd: RakeCommand):
        k = len(self.commands)
        self.commands.append(cmd)
        if k in self.fault_on:
            self.result.put(RakeResult(rake_id=cmd.rake_id, outcome=RakeOutcome.STALE_FORCE, reason="no force"))
            return
        # the commanded path (the spiral sweeps its band, as the explorer's safety rule expects)
        wp = waypoints(TrajectorySpec(cmd.kind, cmd.start, cmd.goal, cmd.mv, cmd.cr, cmd.av), rate_hz=100.0)
        stop_at = 0.5 if k in self.alarm_on else 1.0
        n = max(2, int(np.searchsorted(wp.s_m, wp.s_m[-1] * stop_at)))
        for i in range(0, n, 2):
            self.clock.tick(STATE_DT_S)
            vx, vy = wp.x_m[i + 1] - wp.x_m[i], wp.y_m[i + 1] - wp.y_m[i]
            self.state.put(ProbeState(x=wp.x_m[i], y=wp.y_m[i], z=-cmd.depth, vx=vx, vy=vy,
                                      state=RakeState.RAKING, rake_id=cmd.rake_id, path_s_m=wp.s_m[i]))
        stop = np.array([wp.x_m[n], wp.y_m[n]])
        length = float(wp.s_m[n]) / stop_at
        outcome = RakeOutcome.REACHED_GOAL
        if k in self.alarm_on:
            self.alarm.put(JammingAlarm(rake_id=cmd.rake_id, x=stop[0], y=stop[1], z_score=5.0, score=4.9, threshold=4.7, f_xy=3.0,
                                        mu=1.0, sigma=0.2, trigger_seq=1, sample_ns=0))
            outcome = RakeOutcome.STOPPED_BY_DETECTOR
        self.results.append((float(stop[0]), float(stop[1])))
        self.result.put(RakeResult(rake_id=cmd.rake_id, outcome=outcome, start=cmd.start,
                                   stop_xy=(float(stop[0]), float(stop[1])), path_s_m=length * stop_at))


def service(net: FakeNetwork, armed=True, **kw):
    clock = sim_clock(net)
    args = argparse.Namespace(mv=0.3, cr=0.02, av=0.01, depth=0.04, presence_offset=None, material="sand",
                              instance="explorer", **kw)
    svc = ExplorerService(net.bus("explorer", clock), threading.Event(), args)
    svc.setup()
    det = net.bus("jamming_detector")
    det.publisher("calibration").put(CalibrationInfo(material="sand", mv_star=0.7, t_star=125, threshold=4.7, cr=0.02,
                                                     av=0.01, fs=62.5, train_window=2000, horizon=1000))
    det.publisher("detector_status").put(DetectorStatus(armed=armed, reason="" if armed else "no calibration"))
    return svc


def explore(net, svc, slides=3):
    # the sandbox's walls: restarts from the free margin (raked ground admits only retraced blind
    # stretches, which the fake arm's sampled path rarely matches within the safety rule's 2 mm)
    cmd = ExploreCommand(explore_id=7, slides=slides, bounds=BOUNDS, x_init=(0.10, 0.10), seed=0,
                         container=(0.0, 0.49, 0.0, 0.47))
    svc.core.explore(cmd)
    return net.messages("explore_status")


def test_fake_rake_sequence_updates_the_map_with_zeros_every_cm_and_a_seven_at_the_alarm():
    net = FakeNetwork()
    arm = FakeArm(net, alarm_on={1})   # the second rake: the first, cut short, leaves no admissible next one
    svc = service(net)
    statuses = explore(net, svc, slides=3)
    assert statuses[-1].state == "done" and statuses[-1].slides_done == 3
    maps = net.messages("map")
    assert [m.slides_done for m in maps] == [1, 2, 3]
    assert all(len(m.mean) == m.nx * m.ny == len(m.var) for m in maps)
    obs = net.messages("observation")
    second = [o for o in obs if o.slide == 2]
    zeros = [o for o in second if o.value == 0.0]
    sevens = [o for o in second if o.value == 7.0]
    assert len(sevens) == 1
    steps = np.hypot(*np.diff([(o.x, o.y) for o in zeros], axis=0).T)
    # one 0 per cm of raked path (chords of the spiral, sampled at the fake arm's coarse states)
    assert np.all(steps > 0.007) and np.all(steps < 0.0125)
    assert not [o for o in obs if o.slide == 1 and o.value == 7.0]
    stop = np.asarray(arm.results[1])
    # the 7 sits past the stop by the sand sensing range, along the heading
    assert math.dist((sevens[0].x, sevens[0].y), stop) == pytest.approx(runner.PRESENCE_OFFSET_M["sand"], abs=1e-6)
    assert all(c.mv == 0.3 and c.cr == 0.02 and c.requester == "explorer" for c in arm.commands)
    assert len(arm.commands) >= 3
    # what the arm waited on the explorer, one figure per rake command (the demo reports them)
    waited = statuses[-1].plan_wall_s
    assert len(waited) == len(arm.commands) and all(w >= 0 for w in waited)


def test_no_unsafe_command_is_ever_published():
    net = FakeNetwork()
    seen = []
    svc = service(net)
    checker = net.bus("checker")

    arm = None

    def check(cmd, _key):   # at the moment it is published, the map the explorer holds must admit it
        ex = svc.core.explorer
        from services.explorer.workflow import Rake
        action = ex._pending
        same = isinstance(action, Rake) and tuple(cmd.start) == action.start and tuple(cmd.goal) == action.goal
        # a fresh penetration is checked where it goes in; a continuation starts where the rod already
        # is (the last rake's reported stop), known free, as the runner's own re-check assumes
        pen = action.penetrate_at if same else tuple(cmd.start)
        where = pen is not None or bool(arm.results and tuple(cmd.start) == arm.results[-1])
        seen.append(same and where and runner.check_safe(ex, Rake(tuple(cmd.start), tuple(cmd.goal), cmd.kind,
                                                                  penetrate_at=pen)) == "")
    checker.subscribe("rake_cmd", check)
    arm = FakeArm(net, alarm_on={0, 2})
    explore(net, svc, slides=5)
    assert seen and all(seen)


def test_unsafe_action_is_refused_and_the_exploration_stops(monkeypatch):
    net = FakeNetwork()
    arm = FakeArm(net)
    svc = service(net)
    monkeypatch.setattr(runner, "check_safe", lambda ex, a: "object likely within sensing radius")
    statuses = explore(net, svc)
    assert statuses[-1].state == "failed" and "unsafe" in statuses[-1].reason
    assert arm.commands == [] and net.messages("rake_cmd") == []


def test_fail_safe_on_an_arm_fault_and_refusal_when_the_detector_is_not_armed():
    net = FakeNetwork()
    arm = FakeArm(net, fault_on={1})
    svc = service(net)
    statuses = explore(net, svc, slides=5)
    assert statuses[-1].state == "failed" and "stale_force" in statuses[-1].reason
    assert len(arm.commands) == 2 and len(net.messages("map")) == 1

    net2 = FakeNetwork()
    arm2 = FakeArm(net2)
    svc2 = service(net2, armed=False)
    runner.ARMED_WAIT_S, saved = 0.1, runner.ARMED_WAIT_S
    try:
        statuses = explore(net2, svc2)
    finally:
        runner.ARMED_WAIT_S = saved
    assert statuses[-1].state == "refused" and "not armed" in statuses[-1].reason
    assert arm2.commands == []


def test_a_known_container_gives_the_explorer_its_free_margin_and_wall_rule():
    svc = service(FakeNetwork())
    settings = (svc.core.settings, svc.core.calibration)
    plain = runner.build_explorer(ExploreCommand(explore_id=1, bounds=BOUNDS, x_init=(0.10, 0.10)), *settings)
    boxed = runner.build_explorer(ExploreCommand(explore_id=2, bounds=BOUNDS, x_init=(0.10, 0.10),
                                                 container=(0.0, 0.49, 0.0, 0.47)), *settings)
    assert plain.safety.free_frame is None and plain.config.container is None
    assert boxed.config.container == ((0.0, 0.49), (0.0, 0.47))
    assert np.allclose(boxed.safety.free_frame, ((0.01, 0.48), (0.01, 0.46)))
    assert boxed.near_wall((0.05, 0.20)) and not boxed.near_wall((0.25, 0.25))


def test_the_blind_stretch_is_the_calibrations_warm_start_revolutions():
    from shared.trajectory import period_prior_samples

    svc = service(FakeNetwork())
    s = svc.core.settings
    cmd = ExploreCommand(explore_id=1, bounds=BOUNDS, x_init=(0.10, 0.10))
    base = dict(material="sand", mv_star=0.4, t_star=220, threshold=4.7, cr=0.02, av=0.01, fs=62.5,
                train_window=2000, horizon=1000)
    paper = runner.build_explorer(cmd, s, CalibrationInfo(**base))
    warm = runner.build_explorer(cmd, s, CalibrationInfo(**base, blind_periods=2.0))
    mv = cmd.mv or s.mv
    assert paper.safety.blind_m == pytest.approx(2500 / period_prior_samples(s.cr, s.av, mv, 62.5) * s.av)
    assert warm.safety.blind_m == pytest.approx(2 * s.av, rel=0.01)      # the third revolution: 2 cm at AV 1 cm


def test_a_stop_mid_plan_ends_the_service_and_commands_nothing_after_it():
    """Planning is seconds of CPU nothing can interrupt: the service's loop must still return on
    the stop (the supervisor SIGKILLs after 3 s), and a plan that finishes later sends no rake."""
    net = FakeNetwork()
    svc = service(net)
    planning, release, planned = threading.Event(), threading.Event(), threading.Event()

    def stuck_plan(cmd):              # an exploration stuck in an uninterruptible plan
        planning.set()
        release.wait(30.0)
        svc.core.out.rake(RakeCommand(rake_id=1, start=(0.1, 0.1), goal=(0.2, 0.1), mv=0.3, requester="explorer"))
        planned.set()
    svc.core.explore = stuck_plan
    loop = threading.Thread(target=svc.run, daemon=True)
    loop.start()
    net.bus("operator").publisher("explore_cmd").put(ExploreCommand(explore_id=8, slides=3, bounds=BOUNDS,
                                                                    x_init=(0.10, 0.10), seed=0))
    assert planning.wait(10.0), "the exploration never started"
    svc.stop.set()
    loop.join(10.0)
    assert not loop.is_alive(), "the service's loop waited for the plan"
    release.set()
    assert planned.wait(10.0)
    assert not net.messages("rake_cmd")
