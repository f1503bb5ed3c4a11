"""The sim's flow gate: back-pressure that no dead, hung or restarted consumer can hold forever."""
import math
import threading

from shared.flow import FlowAcker, FlowGate


class FakeWall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _gate(release_s=3.0):
    wall = FakeWall()
    return FlowGate(["detector", "logger"], lag=2, release_s=release_s, monotonic=wall), wall


def _waits_in_thread(gate, seq):
    done, stop = threading.Event(), threading.Event()

    def run():
        if gate.wait_for(seq, stop):
            done.set()
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return done, stop, th


def _detector_behind(gate, at: int = 20):
    """Logger far ahead, the detector stuck at `at`; a thread waits for sample 50."""
    gate.on_ack("detector", 0)
    gate.on_ack("logger", 0)
    gate.on_ack("logger", 100)
    gate.on_ack("detector", at)
    return _waits_in_thread(gate, 50)


def test_the_gate_waits_for_the_slowest_consumer():
    gate, _ = _gate()
    gate.on_ack("detector", 0)
    gate.on_ack("logger", 0)
    assert gate.wait_for(2, threading.Event())          # within the lag
    gate.on_ack("detector", 10)
    done, stop, th = _waits_in_thread(gate, 8)          # logger is at 2 (joined at sent=1)
    assert not done.wait(0.3)
    gate.on_ack("logger", 6)
    assert done.wait(5.0)
    th.join(5.0)
    assert gate.waited_on == {"detector": 0, "logger": 1}   # who held the sim, for the sim's log


def test_a_consumer_whose_liveliness_is_gone_no_longer_holds_the_sim():
    gate, _ = _gate()
    gate.on_ack("detector", 0)
    gate.on_ack("logger", 0)
    done, stop, th = _waits_in_thread(gate, 50)
    gate.on_ack("logger", 60)
    assert not done.wait(0.3)
    gate.on_liveliness("detector", False)
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)


def test_a_hung_consumer_is_released_after_its_wall_deadline_and_rejoins_caught_up():
    gate, wall = _gate(release_s=3.0)
    gate.on_ack("detector", 0)
    gate.on_ack("logger", 0)
    gate.on_ack("logger", 100)
    done, stop, th = _waits_in_thread(gate, 50)
    assert not done.wait(0.3)
    wall.t += 3.5                                       # 3.5 s of wall time without an ack
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)
    # the restarted detector acks from 0 again: it counts as caught up with what was sent
    gate.on_ack("detector", 0)
    assert gate.acks["detector"] >= 49
    assert gate.wait_for(51, threading.Event())
    done, stop, th = _waits_in_thread(gate, 60)         # and it holds the gate again
    assert not done.wait(0.3)
    gate.on_ack("detector", 58)
    assert done.wait(5.0)
    th.join(5.0)


def test_a_consumer_that_acks_on_without_moving_on_is_released_and_rejoins_caught_up():
    """The samples it waits for were lost on the way (the CAN hub went down with its host): its
    idle acks keep repeating the same number. It must not hold the sim forever."""
    gate, wall = _gate(release_s=3.0)
    done, stop, th = _detector_behind(gate)
    for _ in range(5):
        wall.t += 1.0
        gate.on_ack("detector", 20)                     # alive, acking, stuck
        gate.on_ack("logger", 100)
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)
    gate.on_ack("detector", 20)                         # still stuck: stays out
    assert "detector" in gate._released
    gate.on_ack("detector", 21)                         # it moves on: back in, caught up
    assert gate.acks["detector"] >= 49 and "detector" not in gate._released


def test_releasing_the_upstream_consumer_releases_those_that_read_its_stream():
    wall = FakeWall()
    gate = FlowGate(["ft_reader", "detector"], lag=2, release_s=3.0, monotonic=wall, upstream="ft_reader")
    gate.on_ack("ft_reader", 0)
    gate.on_ack("detector", 0)
    done, stop, th = _waits_in_thread(gate, 50)
    assert not done.wait(0.3)
    gate.on_liveliness("ft_reader", False)              # no more wrench samples for the detector either
    assert done.wait(5.0) and gate.releases == 2
    th.join(5.0)


def test_a_busy_consumer_holds_the_sim_while_it_says_so_and_is_released_when_it_stops():
    """The detector holds its acks while the first fit of a rake is in flight (nothing is scored
    before it lands); under a CPU hog that took more than the 3 s release, and the released sim
    raced the detector into the arm driver's dead-man."""
    gate, wall = _gate(release_s=3.0)
    done, stop, th = _detector_behind(gate)
    for _ in range(8):                                  # 8 s of wall time, busy every second
        wall.t += 1.0
        gate.on_ack("detector", 20, busy=True)
    assert not done.wait(0.3) and gate.releases == 0
    wall.t += 3.5                                       # silence: no longer busy, taken for hung
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)


def test_busy_is_honoured_for_at_most_busy_max_s():
    wall = FakeWall()
    gate = FlowGate(["detector", "logger"], lag=2, release_s=3.0, monotonic=wall, busy_max_s=10.0)
    done, stop, th = _detector_behind(gate)
    for _ in range(12):
        wall.t += 1.0
        gate.on_ack("detector", 20, busy=True)          # busy for ever: a hung fit
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)


def test_a_busy_consumer_that_moves_on_is_an_ordinary_one_again():
    gate, wall = _gate(release_s=3.0)
    gate.on_ack("detector", 20, busy=True)
    done, stop, th = _detector_behind(gate, at=30)      # the fit landed: acks move on, not busy
    wall.t += 3.5
    assert done.wait(5.0) and gate.releases == 1
    th.join(5.0)


def test_an_acker_acks_every_nth_sample_and_flushes_only_what_is_pending():
    """FlowAcker (ft_reader, arm_driver, logger): every `every` samples, and flush() at shutdown acks
    what came after the last ack, once. No wall time: the idle and keepalive periods are infinite."""
    class Bus:
        def __init__(self):
            self.puts = []

        def publisher(self, key, **fields):
            return type("Pub", (), {"put": lambda _self, msg: self.puts.append(msg.last_seq)})()

    bus = Bus()
    acker = FlowAcker(bus, "logger", every=4, idle_s=math.inf, keepalive_s=math.inf)
    for seq in range(1, 7):
        acker.processed(seq)
        acker.tick()
    assert bus.puts == [4]
    acker.flush()
    acker.flush()
    assert bus.puts == [4, 6]
