"""The pure service cores without a bus: the detector's rake runner (refits run inline, no worker
thread) and the explorer's runner over a fake arm that answers each RakeCommand synchronously."""
from __future__ import annotations

import threading

import pytest

from services.explorer import runner as er
from services.jamming_detector.service_core import REASON_ALARM, REASON_BEHIND, DetectorServiceCore, Outputs, Settings
from shared.clock import ManualClock
from shared.messages import (PRESENCE, DetectorStatus, ExploreCommand, ProbeState, RakeCommand, RakeOutcome,
                             RakeResult, RakeState, WrenchSample)
from shared.trajectory import TrajectorySpec, waypoints
from tests.unit.test_detector_service import FS, HORIZON, SKIP, WINDOW, small_calibration, trace


class Recorder(dict):
    """name -> list of what the core published under that name."""

    def put(self, name):
        return lambda msg: self.setdefault(name, []).append(msg) or msg


def detector_core(tmp_path, **kw):
    small_calibration().save(tmp_path / "sand.json")
    rec = Recorder()
    out = Outputs(**{n: rec.put(n) for n in ("stop", "alarm", "status", "calibration", "rake", "refit", "ack")})
    clock = ManualClock(1_000_000_000)
    core = DetectorServiceCore(Settings(calibration_dir=str(tmp_path), hold_margin=30, **kw), clock, out)
    core.start()
    return core, rec, clock


def feed(core, clock, values, rake_id, refit_inline=True):
    for seq, v in enumerate(values, start=1):
        clock.tick(1 / FS)
        core.on_wrench(WrenchSample(fx=v, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0, f_xy=v, sample_ns=clock.now_ns(),
                                    sensor_seq=seq, tared=True, rake_id=rake_id))
        while refit_inline and not core._jobs.empty():      # what the refit worker does, at once
            det, window = core._jobs.get()
            core._landed = (det, det.refit(window), 0.0)
        if core.rake is None or core.rake.stopped:
            return


def start(core, rake_id):
    core.on_rake_cmd(RakeCommand(rake_id=rake_id, start=(0.1, 0.1), goal=(0.3, 0.1), mv=0.5))
    core.on_probe_state(ProbeState(x=0.1, y=0.1, z=-0.04, state=RakeState.RAKING, rake_id=rake_id))


def test_detector_core_arms_and_stops_before_the_alarm(tmp_path):
    core, rec, clock = detector_core(tmp_path)
    info = rec["calibration"][0].model_dump(exclude={"header"})
    assert core.armed and info == core.calibration.info().model_dump(exclude={"header"})
    start(core, 7)
    feed(core, clock, [float(v) for v in trace(SKIP + WINDOW + 200, ramp_start=SKIP + WINDOW + 60, ramp_gain=3.0)], 7)
    assert [s.reason for s in rec["stop"]] == [REASON_ALARM] and len(rec["alarm"]) == 1
    assert rec["stop"][0].trigger_seq == rec["alarm"][0].trigger_seq
    assert [r.state for r in rec["rake"]] == ["started", "ended"] and rec["refit"]


def test_detector_core_fail_safe_when_no_refit_lands(tmp_path):
    core, rec, clock = detector_core(tmp_path)
    start(core, 5)
    feed(core, clock, [float(v) for v in trace(SKIP + WINDOW + 2 * HORIZON)], 5, refit_inline=False)
    assert [s.reason for s in rec["stop"]] == [REASON_BEHIND] and core.counters["behind_stops"] == 1


def test_detector_core_not_armed_without_a_calibration(tmp_path):
    core = DetectorServiceCore(Settings(calibration_dir=str(tmp_path / "none")), ManualClock(0),
                               Outputs(*(lambda m: None for _ in range(7))))
    assert not core.armed and "no calibration" in core.detail


class SyncArm:
    """Answers each RakeCommand inside the publish call: probe states along the path, then the result."""

    def __init__(self, runner: er.ExplorerRunner, alarm_on=()):
        self.runner, self.alarm_on, self.commands = runner, set(alarm_on), []
        self.stop_service_at = None     # set the service's stop event while answering this rake

    def __call__(self, cmd: RakeCommand):
        k = len(self.commands)
        self.commands.append(cmd)
        if k == self.stop_service_at:
            self.runner.stop.set()
        wp = waypoints(TrajectorySpec(cmd.kind, cmd.start, cmd.goal, cmd.mv, cmd.cr, cmd.av), rate_hz=100.0)
        n = len(wp.s_m) // 2 if k in self.alarm_on else len(wp.s_m) - 1
        for i in range(0, n, 2):
            self.runner.on_state(ProbeState(x=wp.x_m[i], y=wp.y_m[i], z=-cmd.depth, vx=wp.x_m[i + 1] - wp.x_m[i],
                                            vy=wp.y_m[i + 1] - wp.y_m[i], state=RakeState.RAKING,
                                            rake_id=cmd.rake_id, path_s_m=wp.s_m[i]))
        outcome = RakeOutcome.STOPPED_BY_DETECTOR if k in self.alarm_on else RakeOutcome.REACHED_GOAL
        self.runner.on_result(RakeResult(rake_id=cmd.rake_id, outcome=outcome, start=cmd.start,
                                         stop_xy=(float(wp.x_m[n]), float(wp.y_m[n]))))


def explorer_runner(alarm_on=()):
    rec = Recorder()
    seq = iter(range(1, 10_000))

    def put_map(m):
        m.header.seq = next(seq)
        return rec.put("map")(m)

    out = er.Outputs(rake=lambda c: arm(c), observation=rec.put("observation"), map=put_map, status=rec.put("status"))
    runner = er.ExplorerRunner(er.Settings(mv=0.3), ManualClock(1_000_000_000), threading.Event(), out)
    arm = SyncArm(runner, alarm_on)
    runner.on_detector(DetectorStatus(armed=True))
    return runner, arm, rec


CMD = ExploreCommand(explore_id=3, slides=3, bounds=(0.09, 0.40, 0.09, 0.38), x_init=(0.10, 0.10), seed=0,
                     container=(0.0, 0.49, 0.0, 0.47))


def test_explorer_runner_drives_run_exploration_over_the_arm_world():
    runner, arm, rec = explorer_runner(alarm_on={1})
    runner.explore(CMD)
    final = rec["status"][-1]
    assert final.state == "done" and final.slides_done == 3
    assert [m.slides_done for m in rec["map"]] == [1, 2, 3] and final.map_seq == rec["map"][-1].header.seq
    sevens = [o for o in rec["observation"] if o.value == PRESENCE]
    assert len(sevens) == 1 and sevens[0].slide == 2
    assert runner.counters["rakes"] == len(arm.commands) >= 3 and runner.counters["alarms"] == 1


def test_explorer_runner_never_sends_an_unsafe_command(monkeypatch):
    runner, arm, rec = explorer_runner()
    monkeypatch.setattr(er, "check_safe", lambda ex, a: "object likely within sensing radius")
    runner.explore(CMD)
    assert rec["status"][-1].state == "failed" and "unsafe" in rec["status"][-1].reason and arm.commands == []


def test_explorer_runner_counts_a_fail_safe_and_stops_on_shutdown():
    runner, arm, rec = explorer_runner()
    runner.on_detector(DetectorStatus(armed=False, reason="calibration rejected"))
    er.ARMED_WAIT_S, saved = 0.0, er.ARMED_WAIT_S
    try:
        runner.explore(CMD)
    finally:
        er.ARMED_WAIT_S = saved
    assert rec["status"][-1].state == "refused" and "calibration rejected" in rec["status"][-1].reason
    runner.on_detector(DetectorStatus(armed=True))
    arm.stop_service_at = 0
    runner.explore(CMD)
    assert rec["status"][-1].state == "failed" and rec["status"][-1].reason == "explorer shutting down"
    assert runner.counters["fail_safe"] == 0 and len(arm.commands) == 1 and len(rec["map"]) == 1


@pytest.mark.parametrize("scene", ["sample_container"])
def test_sim_core_switches_worlds_only_at_rest(scene):
    from services.sim.core import Outputs as SimOutputs, Settings as SimSettings, SimCore
    from shared.flow import FlowGate
    from shared.messages import SimWorldCommand

    scenes = []
    core = SimCore(SimSettings(scene=scene), ManualClock(0),
                   SimOutputs(state=lambda m: None, clock=lambda m: None, truth=lambda m: None,
                              scene=scenes.append, send_frames=lambda f: None), FlowGate([], 8, 3.0))
    core.on_world(SimWorldCommand(scene="four_cylinders_sand", material="soybean"))
    core.arm.buried = True
    core.switch_world()
    assert core.world_requests and core.scene.name == scene
    core.arm.buried = False
    core.switch_world()
    assert not core.world_requests and core.scene.material.name == "soybean" and scenes[-1].material == "soybean"
    with pytest.raises(ValueError):
        SimCore(SimSettings(scene=scene, speed=-1), ManualClock(0), core.out, FlowGate([], 8, 3.0))
