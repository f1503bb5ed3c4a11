"""`grains bag replay`'s start: every publisher declared before the first message, then a bounded wait
for the subscribers the network reports. No network: a FakeBus and stand-in publishers."""
from __future__ import annotations

import threading

from services.tools.cli import cmd_bag
from shared import bag
from shared.bus import FakeNetwork
from tests.unit.logger_examples import record_all


class _Pub:
    def __init__(self, answers):
        self.answers = list(answers)
        self.asked = 0

    def matched(self):
        self.asked += 1
        return self.answers.pop(0) if self.answers else True


def test_every_recorded_key_gets_its_publisher_before_the_first_message(tmp_path):
    rec, records = record_all(tmp_path / "run", per_topic=2, dt_ns=1_000_000)
    bus = FakeNetwork().bus("replay")
    pubs = cmd_bag._declare_replay_publishers(bus, bag.info(rec.paths[0]), None)
    assert set(pubs) == {k for k, _ in records}
    assert all(p.key == k for k, p in pubs.items())


def test_key_filter_limits_the_publishers(tmp_path):
    rec, _ = record_all(tmp_path / "run", per_topic=2, dt_ns=1_000_000)
    bus = FakeNetwork().bus("replay")
    pubs = cmd_bag._declare_replay_publishers(bus, bag.info(rec.paths[0]), ["rover/health/*"])
    assert pubs and all(k.startswith("rover/health/") for k in pubs)


def test_waits_until_every_publisher_is_matched():
    late = _Pub([False, False, True])
    cmd_bag._await_matching([_Pub([]), late], threading.Event(), timeout_s=60.0)
    assert late.asked == 3


def test_a_bus_that_cannot_tell_does_not_wait():
    unknown = _Pub([None])
    cmd_bag._await_matching([unknown], threading.Event(), timeout_s=60.0)
    assert unknown.asked == 1


def test_stop_ends_the_wait():
    stop = threading.Event()
    stop.set()
    never = _Pub([False] * 10)
    cmd_bag._await_matching([never], stop, timeout_s=60.0)
    assert never.asked == 0
