"""Fuzz: every message type through the decode path the bus uses (shared/bus.py Bus._deliver), from
arbitrary bytes and from mutated valid JSON. A payload is either delivered as its topic's type or
rejected and counted (BusStats.rejected, which every service reports in its heartbeat); the
receiver never raises. And every message a publisher can build arrives intact (NaN included)."""
import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import topics as T
from shared.bus import FakeNetwork
from tests.fuzzing import examples, mutated_json

# one topic per message type (the decode path depends on the type, not on the key)
TOPICS = list({t.type: t for t in T.TOPICS.values()}.values())
IDS = [t.type.__name__ for t in TOPICS]


def _instance_key(t: T.Topic) -> str:
    return t.key(**{p: "fuzz" for p in t.placeholders})


def _receiver(t: T.Topic):
    net = FakeNetwork()
    rx = net.bus("fuzz-rx")
    got = []
    rx.subscribe(t, lambda msg, _k: got.append(msg))
    return net, rx, got


def _check_delivered_or_counted(t: T.Topic, payload: bytes):
    net, rx, got = _receiver(t)
    net.put(_instance_key(t), payload)       # raises nothing, whatever the payload
    assert rx.stats.callback_errors == 0
    if got:
        assert isinstance(got[0], t.type) and rx.stats.rejected_total == 0
        assert rx.stats.received[t.name] == 1
    else:
        assert rx.stats.rejected[t.name] == 1 and rx.stats.received[t.name] == 0


def _same(a, b) -> bool:
    """Equal as JSON documents, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("t", TOPICS, ids=IDS)
@examples(60)
@given(payload=st.binary(max_size=512))
def test_arbitrary_bytes_are_delivered_or_rejected_and_counted(t, payload):
    _check_delivered_or_counted(t, payload)


@pytest.mark.parametrize("t", TOPICS, ids=IDS)
@examples(60)
@given(data=st.data())
def test_mutated_valid_messages_are_delivered_or_rejected_and_counted(t, data):
    net = FakeNetwork()
    net.bus("fuzz-tx").publisher(t, **{p: "fuzz" for p in t.placeholders}).put(data.draw(st.builds(t.type)))
    valid = json.loads(net.log[-1][1])
    _check_delivered_or_counted(t, data.draw(mutated_json(valid)))


@pytest.mark.parametrize("t", TOPICS, ids=IDS)
@examples(30)
@given(data=st.data())
def test_whatever_a_publisher_can_build_arrives_intact(t, data):
    """A message with NaN or an infinity in a float field is still a message (e.g. an alarm whose
    probe position is unknown): it must not be turned into something every receiver rejects."""
    msg = data.draw(st.builds(t.type))
    net, rx, got = _receiver(t)
    net.bus("fuzz-tx").publisher(t, **{p: "fuzz" for p in t.placeholders}).put(msg)
    assert rx.stats.rejected_total == 0 and len(got) == 1
    assert _same(got[0].model_dump(), msg.model_dump())


@pytest.fixture(autouse=True)
def _quiet_rejections(caplog):
    # thousands of rejections are the point here: keep their (rate-limited) warnings out of the report
    import logging
    caplog.set_level(logging.ERROR, logger="grains.bus")
