"""The F/T sensor's rest rate: the FT_CONFIG frame, ft_reader's RatePolicy (fake clock), the sim's
SampleSchedule (sim time only). No wall time anywhere."""
import pytest

from services.ft_reader.core import RatePolicy
from services.sim.core import SampleSchedule
from shared.ft300 import FrameDecoder, FtCanEncoder, FtConfigCodec
from shared.messages import RakeState

S = 1_000_000_000
PERIOD = 16_000_000         # 62.5 Hz


# --- codec -------------------------------------------------------------------------------------------
def test_config_frame_round_trips_and_refuses_what_does_not_fit():
    codec = FtConfigCodec()
    for d in (1, 10, 255):
        msg = codec.encode(d)
        assert msg.arbitration_id == 419 and not msg.is_extended_id and len(msg.data) == 8
        assert codec.decode(msg.arbitration_id, msg.data) == d
    for bad in (0, 256, -1):
        with pytest.raises(ValueError):
            codec.encode(bad)
    assert codec.decode(419, bytes(8)) == 1             # 0 reads as full rate
    assert codec.decode(419, b"\x01") is None           # truncated: not a config
    assert codec.decode(416, codec.encode(10).data) is None


def test_sample_frames_are_bit_identical_to_before_the_config_frame():
    frames = FtCanEncoder().frames(70000, 5_000_123_456, [1.23, -4.56, 300.0, 0.123, -0.456, 40.0])
    assert [(f.arbitration_id, bytes(f.data).hex()) for f in frames] == [
        (416, "7b0038fe30757011"), (417, "7b0038feff7f7011"), (418, "40d4072a70110100")]


def test_the_sample_decoder_counts_config_frames_apart_not_as_bad():
    dec = FrameDecoder()
    msg = FtConfigCodec().encode(10)
    assert dec.feed(msg.arbitration_id, msg.data) is None
    assert dec.stats.config_frames == 1 and dec.stats.bad_frames == 0


# --- ft_reader's policy ---------------------------------------------------------------------------------
def _policy(**kw):
    return RatePolicy(rest_divisor=10, hold_s=1.0, repeat_s=2.0, full_period_s=PERIOD / S, stale_after_s=0.1, **kw)


def _feed_samples(p, t0_ns, n, period_ns):
    for k in range(n):
        p.on_sample(t0_ns + k * period_ns)


def test_full_rate_first_then_the_rest_divisor_only_after_the_hold():
    p = _policy()
    assert p.due(0) == 1                                # the first call tells the sensor (it may run a rest rate)
    assert p.due(1) is None
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 1 * S)
    for t in (1.0, 1.5, 1.99):
        assert p.due(int(t * S)) is None and p.divisor == 1
    assert p.due(2 * S) == 10 and p.divisor == 10       # at rest for 1 s
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 3 * S)         # the driver reports at 10 Hz at rest
    assert p.due(3 * S) is None
    assert p.due(4 * S) == 10                           # repeated every 2 s
    assert p.changes == 1


@pytest.mark.parametrize("state,vx", [(RakeState.PENETRATING, 0.0), (RakeState.RAKING, 0.0),
                                      (RakeState.RETRACTING, 0.0), (RakeState.IDLE, 0.01)])
def test_not_at_rest_means_full_rate_at_once(state, vx):
    p = _policy()
    p.due(0)
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 0)
    assert p.due(2 * S) == 10
    p.on_probe(state, vx, 0.0, 2 * S + 1)
    assert p.due(2 * S + 1) == 1                        # no hold on the way up
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 2 * S + 2)
    assert p.due(int(2.9 * S)) is None and p.divisor == 1   # the hold starts over


def test_stopped_and_fault_are_rest_and_no_probe_news_is_not():
    p = _policy()
    p.due(0)
    p.on_probe(RakeState.STOPPED, 0.0, 0.0, 0)
    assert p.due(1 * S) == 10
    p.on_probe(RakeState.FAULT, 0.0, 0.0, int(1.5 * S))
    p.due(int(3.4 * S))
    assert p.divisor == 10
    assert p.due(int(3.6 * S)) == 1                     # no ProbeState for > 2 s: assume it moves


def test_rest_divisor_one_disables_it():
    p = RatePolicy(rest_divisor=1)
    p.due(0)
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 0)
    assert p.due(10 * S) == 1 and p.divisor == 1 and p.changes == 0


def test_stale_threshold_follows_the_rate_in_effect():
    p = _policy()
    p.due(0)
    assert p.stale_s == pytest.approx(1.0)              # the sensor may still run a previous rest rate
    _feed_samples(p, 0, 2, PERIOD)
    assert p.stale_s == pytest.approx(0.1)              # full rate shows
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 0)
    p.due(1 * S)
    assert p.divisor == 10 and p.stale_s == pytest.approx(1.0)   # loose as soon as it is asked for
    _feed_samples(p, 1 * S, 5, 10 * PERIOD)
    p.on_probe(RakeState.PENETRATING, 0.0, 0.0, 2 * S)
    assert p.due(2 * S) == 1
    assert p.stale_s == pytest.approx(1.0)              # asked for, not arrived yet
    p.on_sample(1 * S + 5 * 10 * PERIOD)                # one more rest-spaced sample: still loose
    assert p.stale_s == pytest.approx(1.0)
    p.on_sample(1 * S + 5 * 10 * PERIOD + PERIOD)       # within 1.5 full periods of the previous one
    assert p.stale_s == pytest.approx(0.1)


def test_a_sensor_that_ignores_the_frame_keeps_the_tight_threshold_whenever_full_rate_is_asked():
    p = _policy()
    p.due(0)
    _feed_samples(p, 0, 70, PERIOD)
    p.on_probe(RakeState.IDLE, 0.0, 0.0, 0)
    p.due(1 * S)
    _feed_samples(p, 70 * PERIOD, 70, PERIOD)           # still full rate: never stale meanwhile
    p.on_probe(RakeState.RAKING, 0.0, 0.0, 2 * S)
    assert p.due(2 * S) == 1
    p.on_sample(140 * PERIOD)
    assert p.stale_s == pytest.approx(0.1)


# --- the sim's sample schedule ----------------------------------------------------------------------------
def _run(sched, t_from, t_to, step=2_000_000, changes=None):
    """Control ticks of 2 ms from t_from to t_to; the sim times of the samples that go out."""
    out, t = [], t_from
    changes = dict(changes or {})
    while t < t_to:
        t += step
        for at in [a for a in changes if a <= t]:
            sched.set_divisor(changes.pop(at), t)
        if sched.period_due(t):
            emit = sched.emit_due(t)
            if emit:
                out.append(t)
            sched.period_done(emit)
    return out


def test_schedule_full_rate_then_one_sample_in_ten():
    sched = SampleSchedule(PERIOD, 0)
    assert _run(sched, 0, 10 * PERIOD) == [k * PERIOD for k in range(1, 11)]
    assert sched.set_divisor(10, 10 * PERIOD) and not sched.set_divisor(10, 10 * PERIOD)
    assert _run(sched, 10 * PERIOD, 40 * PERIOD) == [11 * PERIOD, 21 * PERIOD, 31 * PERIOD]


def test_schedule_speed_up_is_due_one_full_period_after_the_change():
    t_change = 13 * PERIOD + 6_000_000                  # between two periods, the next rest sample at 21
    sched = SampleSchedule(PERIOD, 0)
    sched.set_divisor(10, 0)
    out = _run(sched, 0, 20 * PERIOD, changes={t_change: 1})
    assert out[:2] == [1 * PERIOD, 11 * PERIOD]
    assert out[2] == t_change + PERIOD                  # one full period after, not at 21 periods
    assert all(b - a == PERIOD for a, b in zip(out[2:], out[3:]))


def test_schedule_slow_down_lets_the_due_sample_go_out():
    sched = SampleSchedule(PERIOD, 0)
    out = _run(sched, 0, 3 * PERIOD)
    sched.set_divisor(10, 3 * PERIOD + 2_000_000)
    out += _run(sched, 3 * PERIOD, 30 * PERIOD)
    assert out == [PERIOD, 2 * PERIOD, 3 * PERIOD, 4 * PERIOD, 14 * PERIOD, 24 * PERIOD]


def test_sim_core_wakes_its_loop_for_a_faster_rate_only(scene_core):
    core = scene_core
    core.schedule = SampleSchedule(PERIOD, 0)
    core.on_rate_divisor(10)
    assert not core._wake.is_set()          # slower: the loop takes it up at its next step
    core.schedule.set_divisor(10, 0)
    core.on_rate_divisor(1)
    assert core._wake.is_set()
    core._wake.clear()
    core.on_rate_divisor(1)                  # a repeat changes nothing
    assert not core._wake.is_set()


@pytest.fixture
def scene_core():
    from services.sim.core import Outputs, Settings, SimCore
    from shared.clock import ManualClock
    from shared.flow import FlowGate

    def nop(*_a):
        return None
    return SimCore(Settings(), ManualClock(0), Outputs(state=nop, clock=nop, truth=nop, scene=nop, send_frames=nop),
                   FlowGate([], 8, 3.0))


def test_the_sim_takes_ft_config_from_its_can_bus_and_its_reader_stops_on_close():
    import argparse
    import threading
    import time

    import can

    from services.sim.main import Sim
    from shared.bus import FakeNetwork
    from shared.clock import ManualClock

    parser = argparse.ArgumentParser()
    Sim.add_arguments(parser)
    args = parser.parse_args(["--scene", "sample_container", "--can-interface", "virtual",
                              "--can-channel", "ft-config-test"])
    args.instance = "sim"
    sim = Sim(FakeNetwork().bus("sim", ManualClock()), threading.Event(), args)
    sim.setup()
    reader = can.Bus(interface="virtual", channel="ft-config-test")
    try:
        sim._can_reader.start()
        reader.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))   # not for the sensor
        reader.send(FtConfigCodec().encode(10))
        deadline = time.monotonic() + 10.0
        while sim.core._requested_divisor != 10:
            assert time.monotonic() < deadline, "the sim never took the FT_CONFIG frame"
            time.sleep(0.002)   # polling a condition against a deadline
    finally:
        sim.close()
        reader.shutdown()
    assert not sim._can_reader.is_alive()
