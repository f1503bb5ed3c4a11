"""Faults injected into the real sim graph during rakes (the CI part of `grains bench faults`): the
outcomes are asserted (halted, restarted, recovered), never the timings.

One graph for the whole module (services/tools/bench/faults.py FaultRig: every process of the sim
profile under a SupervisedGraph on private loopback ports); each test runs one round on it and the
fixture stops every process by PID at the end.
"""
import pytest

from services.tools.bench.faults import FaultRig, run_round

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = FaultRig(str(tmp_path_factory.mktemp("faults")))
    try:
        r.start(wall_s=240.0)
        yield r
    finally:
        r.close()


def _sim_time_moves(rig) -> bool:
    t0 = rig.session.clock.now_ns()
    rig.session.wait(lambda: rig.session.clock.now_ns() > t0 + 500_000_000, None, "sim time to move", wall_s=30.0)
    return True


def test_killing_the_detector_mid_rake_halts_the_arm_and_never_holds_the_graph(rig):
    """Issue 14's case: kill -9 of jamming_detector 3 s into a rake."""
    r = run_round(rig, "kill:jamming_detector")
    assert "error" not in r, r
    assert r["halt_ms"] is not None and r["outcome"] == "detector_deadman", r
    assert r["back_s"] is not None and not r["contact_after"], r
    assert _sim_time_moves(rig)
    # a new rake works afterwards (it reaches RAKING; the operator then stops it)
    again = run_round(rig, "none")
    assert "error" not in again and again["outcome"] == "stopped_by_operator", again


def test_a_hung_detector_halts_the_arm_on_the_dead_man(rig):
    r = run_round(rig, "sigstop")
    assert "error" not in r, r
    assert r["halt_ms"] is not None and r["outcome"] == "detector_deadman", r


def test_killing_the_arm_driver_mid_rake_halts_the_controller_and_a_new_driver_takes_over(rig):
    r = run_round(rig, "kill:arm_driver")
    assert "error" not in r, r
    assert r["halt_ms"] is not None and r["back_s"] is not None and not r["contact_after"], r
    again = run_round(rig, "none")         # the new driver retracted the probe: a rake starts again
    assert "error" not in again and again["outcome"] == "stopped_by_operator", again


def test_a_frozen_sensor_is_flagged_and_halts_the_rake(rig):
    r = run_round(rig, "frozen")
    assert "error" not in r, r
    assert r["outcome"] == "stale_force" and r["ft_reader"]["frozen_events"] >= 1, r
    assert r["arm_driver"]["invalid_force"] > 0, r


def test_killing_the_sim_mid_rake_recovers_the_graph(rig):
    r = run_round(rig, "kill:sim")
    assert "error" not in r, r
    assert r["back_s"] is not None and r["outcome"] is not None, r
    assert _sim_time_moves(rig)
    again = run_round(rig, "none")        # the graph follows the restarted sim's clock
    assert "error" not in again and again["outcome"] == "stopped_by_operator", again
