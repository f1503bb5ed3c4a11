"""CAN: the FT300-like frame layout round-trips through cantools; grains_loopback carries frames
between buses and between processes."""
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from services.ft_reader.core import FrameDecoder
from services.sim.hardware import FtCanEncoder
from shared.can_loopback import parse_channel
from shared.procs import free_port

N_FRAMES = 500


def test_encode_decode_round_trip_with_quantisation():
    enc, dec = FtCanEncoder(), FrameDecoder()
    w = np.array([1.234, -5.678, 12.0, 0.0123, -0.4567, 1.0])
    out = None
    for frame in enc.frames(seq=7, sensor_time_us=1_234_567, wrench6=w):
        assert frame.dlc == 8 and not frame.is_extended_id
        out = dec.feed(frame.arbitration_id, frame.data) or out
    assert out.seq == 7 and out.sensor_ns == 1_234_567_000 and not out.overload
    assert np.allclose(out.wrench[:3], w[:3], atol=0.005)      # 0.01 N per bit
    assert np.allclose(out.wrench[3:], w[3:], atol=0.0005)     # 0.001 N m per bit


def test_saturation_sets_overload():
    enc, dec = FtCanEncoder(), FrameDecoder()
    out = None
    for frame in enc.frames(1, 0, [500.0, 0, 0, 0, 0, -40.0]):
        out = dec.feed(frame.arbitration_id, frame.data) or out
    assert out.overload and out.wrench[0] == pytest.approx(327.67) and out.wrench[5] == pytest.approx(-32.767)


def test_channel_must_be_loopback():
    assert parse_channel("tcp/127.0.0.1:7460") == ("127.0.0.1", 7460)
    for bad in ("tcp/10.0.0.1:7460", "udp/127.0.0.1:1", "can0", "tcp/0.0.0.0:7460"):
        with pytest.raises(ValueError):
            parse_channel(bad)


def test_two_buses_in_one_process_first_opener_hosts():
    ch = f"tcp/127.0.0.1:{free_port()}"
    with can.Bus(interface="grains_loopback", channel=ch) as a, \
            can.Bus(interface="grains_loopback", channel=ch) as b:
        assert a.hosts_hub and not b.hosts_hub
        a.send(can.Message(arbitration_id=0x1A0, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=5.0)
        assert got.arbitration_id == 0x1A0 and bytes(got.data) == b"\x01\x02" and not got.is_extended_id
        assert a.recv(timeout=0.05) is None     # no echo to the sender


def test_a_batch_of_one_samples_frames_arrives_as_those_frames_in_order():
    ch = f"tcp/127.0.0.1:{free_port()}"
    frames = FtCanEncoder().frames(seq=3, sensor_time_us=48_000, wrench6=[1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    with can.Bus(interface="grains_loopback", channel=ch) as a, \
            can.Bus(interface="grains_loopback", channel=ch) as b:
        a.send_batch(frames)
        got = [b.recv(timeout=5.0) for _ in frames]
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [(f.arbitration_id, bytes(f.data)) for f in frames]
    dec = FrameDecoder()
    out = [dec.feed(g.arbitration_id, g.data) for g in got][-1]
    assert out.seq == 3 and out.sensor_ns == 48_000_000


def test_a_bus_that_only_sends_reconnects_when_its_hub_goes_away():
    """The sim's sensor never reads: when the hub's host (ft_reader) dies, its sends must find the
    new hub (or host it) instead of failing for ever."""
    ch = f"tcp/127.0.0.1:{free_port()}"
    host = can.Bus(interface="grains_loopback", channel=ch)
    sender = can.Bus(interface="grains_loopback", channel=ch)
    assert host.hosts_hub
    host.shutdown()                  # the hub goes with its host
    frame = can.Message(arbitration_id=0x1A1, data=b"\x07", is_extended_id=False)
    failures, deadline = 0, time.monotonic() + 10.0
    while not sender.hosts_hub and time.monotonic() < deadline:
        try:
            sender.send(frame)       # the first send after the hub died may still be accepted by the kernel
        except can.CanOperationError:
            failures += 1
        time.sleep(0.01)             # polling: pacing sends against a deadline
    try:
        assert sender.hosts_hub and failures == 0
        with can.Bus(interface="grains_loopback", channel=ch, hub=False) as reader:
            sender.send(frame)
            got = reader.recv(timeout=5.0)
            assert got is not None and got.arbitration_id == 0x1A1
    finally:
        sender.shutdown()


SENDER = """
import sys, can
with can.Bus(interface="grains_loopback", channel=sys.argv[1], hub=False) as bus:
    for i in range(int(sys.argv[2])):
        bus.send(can.Message(arbitration_id=0x1A2, data=i.to_bytes(4, "little"), is_extended_id=False))
    print("sent", flush=True)
    sys.stdin.read()     # keep the connection until the test is done
"""


def test_frames_cross_processes_in_order_without_loss():
    ch = f"tcp/127.0.0.1:{free_port()}"
    with can.Bus(interface="grains_loopback", channel=ch, hub=True) as rx:
        proc = subprocess.Popen([sys.executable, "-c", SENDER, ch, str(N_FRAMES)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            seen = []
            deadline = time.monotonic() + 30.0
            while len(seen) < N_FRAMES and time.monotonic() < deadline:
                msg = rx.recv(timeout=1.0)
                if msg is not None:
                    seen.append(int.from_bytes(msg.data, "little"))
            assert seen == list(range(N_FRAMES))
        finally:
            proc.stdin.close()
            proc.wait(10)
    assert proc.returncode == 0
