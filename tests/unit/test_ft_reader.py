"""ft_reader: frame decoding, gap and staleness detection, tare; and the service on a virtual CAN bus."""
import argparse
import threading
import time

import can
import numpy as np
import pytest

from services.ft_reader.core import FrameDecoder, FrozenMonitor, SensorTimeMap, StaleMonitor, Tare, unwrap
from services.ft_reader.main import FtReader
from services.sim.hardware import FtCanEncoder
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.messages import ProbeState, RakeState

DEADLINE_S = 10.0


def _feed(dec, enc, seq, w=(0, 0, 0, 0, 0, 0), t_us=0, drop=()):
    out = None
    for i, frame in enumerate(enc.frames(seq, t_us, w)):
        if i not in drop:
            out = dec.feed(frame.arbitration_id, frame.data) or out
    return out


def test_unwrap_counters():
    assert unwrap(None, 5, 1 << 16) == 5
    assert unwrap(65535, 0, 1 << 16) == 65536
    assert unwrap(65536 * 3 + 10, 12, 1 << 16) == 65536 * 3 + 12


def test_sequence_gaps_are_counted_across_the_wrap():
    dec, enc = FrameDecoder(), FtCanEncoder()
    for seq in (65533, 65534, 65535, 65536, 65540):   # 65537..65539 lost
        _feed(dec, enc, seq)
    assert dec.stats.samples == 5 and dec.stats.gaps == 1 and dec.stats.lost == 3


def test_late_samples_are_dropped_but_a_counter_restart_is_followed():
    dec, enc = FrameDecoder(), FtCanEncoder()
    for seq in range(1, 301):
        _feed(dec, enc, seq, t_us=seq * 16000)
    assert _feed(dec, enc, 290, t_us=290 * 16000) is None          # a replayed old frame: late
    assert dec.stats.out_of_order == 1 and dec.stats.resets == 0
    raw = _feed(dec, enc, 1, t_us=301 * 16000)                        # the sensor (sim) restarted
    assert raw is not None and raw.seq == 1 and dec.stats.resets == 1
    assert _feed(dec, enc, 2, t_us=302 * 16000).seq == 2 and dec.stats.gaps == 0


def test_a_sample_missing_a_frame_is_dropped_not_misread():
    dec, enc = FrameDecoder(), FtCanEncoder()
    assert _feed(dec, enc, 1, drop=(1,)) is None       # torque frame lost
    assert dec.stats.incomplete == 1
    assert _feed(dec, enc, 2) is not None
    assert dec.feed(0x7FF, b"\0" * 8) is None and dec.stats.bad_frames == 1


def test_frozen_monitor_flags_a_repeated_value_and_recovers():
    mon = FrozenMonitor(frozen_after=4)
    rng = np.random.default_rng(0)
    assert not any(mon.feed(rng.normal(size=6)) for _ in range(50))     # noise never repeats
    stuck = rng.normal(size=6)
    flags = [mon.feed(stuck) for _ in range(6)]
    assert flags == [False, False, False, True, True, True]             # the 4th identical sample on
    assert (mon.frozen_samples, mon.frozen_events) == (3, 1)
    assert not mon.feed(stuck + 1e-3)                                    # a new value: trusted again
    assert FrozenMonitor(frozen_after=0).feed(stuck) is False


def test_stale_monitor():
    st = StaleMonitor(stale_after_s=0.1)
    assert st.is_stale(0)
    st.sample(1_000_000_000)
    assert not st.is_stale(1_050_000_000)
    assert st.is_stale(1_200_000_000) and st.stale_events == 1
    assert st.is_stale(1_300_000_000) and st.stale_events == 1   # one event per outage


def test_tare_uses_samples_before_motion():
    tare = Tare(n_samples=4)
    for i in range(10):
        tare.record(i * 10, np.full(6, 1.0 if i < 8 else 50.0))   # motion from t=80
    assert tare.begin(before_ns=80)
    assert np.allclose(tare.bias, 1.0) and tare.short_tares == 0
    assert np.allclose(tare.apply(np.full(6, 3.0)), 2.0)


def test_time_map_resyncs_on_a_jump():
    tm = SensorTimeMap(resync_s=0.5)
    assert tm.to_bus_ns(1_000, 5_000_000_000) == 5_000_000_000
    assert tm.to_bus_ns(17_001_000, 5_017_000_000) == 5_017_000_000
    tm.to_bus_ns(0, 9_000_000_000)          # the sensor restarted
    assert tm.resyncs == 1


def test_time_map_keeps_samples_apart_while_the_service_clock_stands_still():
    # ClockTicks late (a sim clock under load): the reader's clock stays at 76.3 s while the sensor's
    # samples, 16 ms apart, keep coming; they keep their own spacing instead of all being stamped 76.3 s
    tm = SensorTimeMap(resync_s=0.5)
    period = 16_000_000
    assert tm.to_bus_ns(76_300_000_000, 76_301_000_000) == 76_301_000_000
    stamps = [tm.to_bus_ns(76_300_000_000 + k * period, 76_301_000_000) for k in range(1, 80)]
    assert all(b - a == period for a, b in zip(stamps, stamps[1:]))
    assert stamps[0] == 76_301_000_000 + period and tm.resyncs == 0
    # the late ticks arrive (3 ms of latency): the offset stays the least delay seen, 1 ms
    assert tm.to_bus_ns(76_300_000_000 + 80 * period, 76_300_000_000 + 80 * period + 3_000_000) \
        == 76_301_000_000 + 80 * period
    # with a running clock a less delayed sample still lowers the offset (0.5 ms of latency now)
    assert tm.to_bus_ns(76_300_000_000 + 81 * period, 76_300_000_000 + 81 * period + 500_000) \
        == 76_300_500_000 + 81 * period


def test_time_map_does_not_date_samples_a_clock_tick_early():
    # A sim clock ticks every 200 ms of sim time at rest; the F/T samples come every 160 ms, 1 ms after
    # they are taken. Dated by the last tick, the least-delay offset settles on the sample that came
    # just before a tick: 120 ms early, and the error stays for the rake that follows. With the clock's
    # estimate (its last tick run on at its speed) the stamps are the samples' own time + 1 ms.
    tick, period, latency = 200_000_000, 160_000_000, 1_000_000
    t0 = 1_000 * tick
    for use_estimate, worst_ms in ((False, 120.0), (True, 1.0)):
        tm = SensorTimeMap(resync_s=0.5)
        errors = []
        for k in range(100):
            taken = t0 + k * period
            now = taken + latency
            last_tick = now // tick * tick
            stamp = tm.to_bus_ns(taken, last_tick, now if use_estimate else None)
            errors.append((taken - stamp) / 1e6)
        assert max(abs(e) for e in errors[10:]) == pytest.approx(worst_ms)


@pytest.fixture
def reader():
    net = FakeNetwork()
    clock = ManualClock(1_000_000_000)
    bus = net.bus("ft_reader", clock)
    stop = threading.Event()
    args = argparse.Namespace(can_interface="virtual", can_channel=f"ft{id(net)}", stale_after_s=0.1, frozen_after=16,
                              tare_samples=4, flow_ack=True, ack_every=2, rest_divisor=10, rest_hold_s=1.0,
                              sensor_rate=62.5)
    svc = FtReader(bus, stop, args)
    svc.setup()
    sensor = can.Bus(interface="virtual", channel=args.can_channel)
    thread = threading.Thread(target=svc.run, daemon=True)
    thread.start()
    yield net, clock, svc, sensor
    stop.set()
    thread.join(5.0)
    svc.close()
    sensor.shutdown()


def _wait(pred, what):
    deadline = time.monotonic() + DEADLINE_S
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)   # polling a condition against a deadline


def _send(sensor, clock, seq, w):
    clock.tick(0.016)
    for frame in FtCanEncoder().frames(seq, clock.now_ns() // 1000, w):
        sensor.send(frame)


def test_service_publishes_tares_and_acks(reader):
    net, clock, svc, sensor = reader
    for seq in range(1, 7):     # paced like a sensor: each sample is read before the next
        _send(sensor, clock, seq, [1.0, 2.0, 0, 0, 0, 0])
        _wait(lambda: len(net.messages("wrench")) == seq, f"sample {seq}")
    w = net.messages("wrench")[-1]
    assert not w.tared and w.f_xy == pytest.approx(5 ** 0.5, abs=0.02) and w.sensor_seq == 6
    acks = [a.last_seq for a in net.messages("flow_ack")]    # every 2nd sample, plus idle acks
    assert {2, 4, 6} <= set(acks) and acks == sorted(acks)
    net.bus("arm_driver", clock).publisher("probe_state").put(
        ProbeState(x=0, y=0, z=-0.04, state=RakeState.RAKING, rake_id=42))
    _send(sensor, clock, 7, [4.0, 2.0, 0, 0, 0, 0])
    _wait(lambda: len(net.messages("wrench")) == 7, "a tared sample")
    w = net.messages("wrench")[-1]
    assert w.tared and w.rake_id == 42 and w.fx == pytest.approx(3.0, abs=0.02) and w.fy == pytest.approx(0, abs=0.02)
    assert svc.tare.tares == 1


def test_service_gap_and_stale(reader):
    net, clock, svc, sensor = reader
    for seq in (1, 2, 5):
        _send(sensor, clock, seq, [0] * 6)
    _wait(lambda: svc.counters.get("samples") == 3 and svc.ready, "three samples")
    assert svc.counters["lost"] == 2 and svc.counters["gaps"] == 1
    clock.tick(0.5)
    _wait(lambda: not svc.ready, "stale")
    assert svc.counters["stale_events"] == 1 and "no sample" in svc.detail


def _configs(sensor, n, what):
    """The next n FT_CONFIG divisors the reader sent to the sensor (bounded by the deadline)."""
    from shared.ft300 import FtConfigCodec
    codec, out = FtConfigCodec(), []
    deadline = time.monotonic() + DEADLINE_S
    while len(out) < n:
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        frame = sensor.recv(timeout=0.05)
        d = codec.decode(frame.arbitration_id, frame.data) if frame is not None else None
        if d is not None:
            out.append(d)
    return out


def test_service_asks_for_the_rest_rate_after_the_hold_and_full_rate_at_once(reader):
    net, clock, svc, sensor = reader
    assert _configs(sensor, 1, "the first config") == [1]     # at start: full rate
    arm = net.bus("arm_driver", clock).publisher("probe_state")
    arm.put(ProbeState(x=0, y=0, z=0.01, state=RakeState.IDLE))
    clock.tick(1.1)
    arm.put(ProbeState(x=0, y=0, z=0.01, state=RakeState.IDLE))
    assert _configs(sensor, 1, "the rest config") == [10]
    _wait(lambda: svc.counters.get("rate_divisor") == 10, "the counters")
    assert svc.stale.stale_after_s == pytest.approx(1.0)
    arm.put(ProbeState(x=0, y=0, z=0.0, state=RakeState.PENETRATING, rake_id=1))
    assert _configs(sensor, 1, "full rate again") == [1]
    assert svc.stale.stale_after_s == pytest.approx(1.0)      # until full-rate samples show
    _send(sensor, clock, 1, [0] * 6)
    _send(sensor, clock, 2, [0] * 6)
    _wait(lambda: svc.stale.stale_after_s == pytest.approx(0.1), "the tight threshold")
