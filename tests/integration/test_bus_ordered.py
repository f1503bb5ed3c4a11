"""`Bus.subscribe(..., ordered=NAME)`: subscriptions of one group are delivered by one thread, in the
order the session received their messages. The arm driver's detector dead-man compares the force
samples it has seen with the detector's acks; on a thread each, samples ran 42 ahead of acks
already received (docs/graph.md, "One thread per subscriber"). Real router and clients on loopback."""
import threading

import pytest

from shared.bus import ZenohBus, open_session
from shared.messages import FlowAck
from shared.zenoh_config import client_config, endpoint, router_config
from tests.helpers import free_port, wait_until

pytestmark = pytest.mark.integration

PAIRS = 2000


@pytest.fixture
def buses():
    port = free_port()
    router = open_session(router_config(port), retry_s=0)
    sub = ZenohBus("ordered-sub", client_config(endpoint(port)))
    pub = ZenohBus("ordered-pub", client_config(endpoint(port)))
    try:
        yield sub, pub
    finally:
        pub.close()
        sub.close()
        router.close()


def test_two_subscriptions_of_one_group_see_the_publishers_order(buses):
    sub, pub = buses
    seen: list[tuple[str, int]] = []
    threads: set[str] = set()

    def on(msg, _key):
        threads.add(threading.current_thread().name)
        seen.append((msg.consumer, msg.last_seq))
    sub.subscribe("flow_ack", on, ordered="g", consumer="a")
    sub.subscribe("flow_ack", on, ordered="g", consumer="b")
    pa, pb = pub.publisher("flow_ack", consumer="a"), pub.publisher("flow_ack", consumer="b")

    probe = iter(range(10**6))          # until both subscriptions reach the publisher (bounded)
    def matched():
        i = next(probe)
        pa.put(FlowAck(consumer="a", stream="w", last_seq=-1 - i))
        pb.put(FlowAck(consumer="b", stream="w", last_seq=-1 - i))
        return {c for c, _ in seen} == {"a", "b"}
    wait_until(matched, 20.0, what="both subscriptions matched")
    wait_until(lambda: len(seen) >= 2, 5.0)
    start = len(seen)
    for i in range(PAIRS):
        pa.put(FlowAck(consumer="a", stream="w", last_seq=i))
        pb.put(FlowAck(consumer="b", stream="w", last_seq=i))
    wait_until(lambda: sum(1 for _c, s in seen if s >= 0) >= 2 * PAIRS, 30.0, what="every message")
    got = [(c, s) for c, s in seen[start:] if s >= 0]
    assert got == [(c, i) for i in range(PAIRS) for c in ("a", "b")]
    assert threads == {"bus-ordered-g"}


def test_close_stops_the_groups_thread(buses):
    sub, pub = buses
    sub.subscribe("flow_ack", lambda _m, _k: None, ordered="g", consumer="a")
    assert any(t.name == "bus-ordered-g" for t in threading.enumerate())
    sub.close()
    wait_until(lambda: not any(t.name == "bus-ordered-g" for t in threading.enumerate()), 5.0,
               what="the group's thread to end")
