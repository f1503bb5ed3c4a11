"""Per-role access control on real routers (`grains router --acl`, a zenoh router opened from Python
at a free loopback port, one credential per role as `grains up` makes them): for every rule, a put
by a role that may not put there never reaches a subscriber, measured at the subscriber.

Each check, in one subscriber session that is neither the intruder nor the authorised publisher:
  1. the intruder puts the key (denied by the router, if the rule holds);
  2. the intruder then puts its own heartbeat key on the same link with the same priority (allowed):
     once that arrives, the router has processed the earlier put, so a late arrival is ruled out;
  3. an authorised role puts the same key: it arrives (positive control: the key and the subscriber
     work). Then nothing from the intruder may have been seen.
A role without a subject on a router (the ground station on the rover router) may not even put its
heartbeat there: steps 1 and 3 run three times over, and nothing from it may arrive.
"""
import uuid

import pytest

from shared import credentials
from shared import topics as T
from shared.bus import ZenohBus
from shared.zenoh_config import client_config, endpoint
from services.tools.harness.link_rig import grains_cmd, spawn, stop
from tests.helpers import free_port_pair, wait_until

pytestmark = pytest.mark.integration

STOP, RAKE = T.topic("stop").key(), T.topic("rake_cmd").key()
HW, CAL = T.topic("arm_hw_cmd").key(), T.topic("calibration_cmd").key()
ACK_GROUND, SUMMARY_GROUND = T.topic("ground_ack").key(), T.topic("ground_summary").key()


class Net:
    """Two ACL routers, and sessions opened per role on demand (closed at the end)."""

    def __init__(self, tmp, port: int):
        self.dir = credentials.ensure_role_dir(tmp / "roles")
        self.ports = {"rover": port, "ground": port + 1}
        self.routers = [spawn(grains_cmd("router", "--port", str(p), "--name", seg, "--acl", "--dictionary-file",
                                         str(self.dir / credentials.DICTIONARY)), tmp / f"router_{seg}.log")
                        for seg, p in self.ports.items()]
        self.sessions: dict[tuple[str, str], ZenohBus] = {}

    def open(self, role: str, segment: str) -> ZenohBus:
        creds = credentials.load(credentials.role_file(self.dir, role))
        return ZenohBus(f"acl-{role}", client_config(endpoint(self.ports[segment]), credentials=creds), retry_s=20.0)

    def session(self, role: str, segment: str) -> ZenohBus:
        if (role, segment) not in self.sessions:
            self.sessions[(role, segment)] = self.open(role, segment)
        return self.sessions[(role, segment)]

    def close(self):
        for b in self.sessions.values():
            b.close()
        for r in self.routers:
            stop(r)


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    n = Net(tmp_path_factory.mktemp("acl"), free_port_pair())
    try:
        yield n
    finally:
        n.close()


def _heartbeat_key(role: str, segment: str) -> str | None:
    if segment not in T.ROLES[role]:
        return None
    return T.topic("ground_heartbeat" if segment == "ground" else "heartbeat").key(service=role)


def _put_until_seen(bus: ZenohBus, key: str, payload: bytes, got: list, what: str) -> None:
    """Subscriptions propagate asynchronously: re-put until the subscriber has it."""
    wait_until(lambda: bus.session.put(key, payload) or any(p == payload for _k, p in got), 10,
               interval_s=0.05, what=what)


def _check_denied(net: Net, segment: str, intruder: str, key: str, authorised: str | None):
    watcher = net.open("supervisor", segment)        # its own session: receives everything on the router
    got: list[tuple[str, bytes]] = []
    try:
        flush_key = _heartbeat_key(intruder, segment)
        # declared in this order on one link: once the flush subscription is live, so is the key's
        watcher.subscribe_raw(key, lambda k, p: got.append((k, p)))
        if flush_key:
            watcher.subscribe_raw(flush_key, lambda k, p: got.append((k, p)))
        bad = net.session(intruder, segment)
        good = net.session(authorised, segment) if authorised else None
        tag = uuid.uuid4().hex
        # warm up: the subscriptions are live (seen at the subscriber, from both publishers)
        if good:
            _put_until_seen(good, key, f"warm {tag}".encode(), got, f"the authorised put by {authorised} on {key}")
        if flush_key:
            _put_until_seen(bad, flush_key, f"warm {tag}".encode(), got, f"{intruder}'s own heartbeat key")
        for i in range(1 if flush_key else 3):
            bad.session.put(key, f"intruder {intruder} {tag} {i}".encode())
            if flush_key:         # same link, same priority, after the denied put: seen => it was processed
                flushed = f"flush {tag} {i}".encode()
                bad.session.put(flush_key, flushed)
                wait_until(lambda: any(p == flushed for _k, p in got), 10, what=f"{intruder}'s flush put")
            if good:
                marker = f"control {tag} {i}".encode()
                good.session.put(key, marker)
                wait_until(lambda: any(p == marker for _k, p in got), 10,
                           what=f"the authorised put by {authorised} on {key}")
        leaked = [p for _k, p in got if p.startswith(f"intruder {intruder} {tag}".encode())]
        assert leaked == [], f"{intruder}'s put on {key} reached a subscriber on the {segment} router"
    finally:
        watcher.close()


RULES = [
    # (segment, intruder, key, an authorised publisher of that key or None)
    ("rover", "sim", STOP, "jamming_detector"),
    ("rover", "logger", STOP, "supervisor"),
    ("rover", "space_link", STOP, "operator"),
    ("rover", "ft_reader", STOP, "explorer"),
    ("rover", "jamming_detector", RAKE, "explorer"),
    ("rover", "sim", RAKE, "operator"),
    ("rover", "supervisor", RAKE, "operator"),
    ("rover", "operator", HW, "arm_driver"),
    ("rover", "jamming_detector", HW, "arm_driver"),
    ("rover", "operator", T.topic("clock").key(), "sim"),
    ("rover", "arm_driver", T.topic("clock").key(), "sim"),
    ("rover", "explorer", T.topic("truth").key(), "sim"),
    ("rover", "operator", T.topic("scene").key(), "sim"),
    ("rover", "explorer", T.topic("sim_world").key(), "operator"),
    ("rover", "jamming_detector", CAL, "operator"),
    ("rover", "explorer", CAL, "operator"),
    ("rover", "supervisor", CAL, "operator"),
    ("rover", "sim", T.topic("wrench").key(), "ft_reader"),
    ("rover", "explorer", T.topic("heartbeat").key(service="jamming_detector"), "jamming_detector"),
    ("rover", "operator", T.topic("link_ack_rover").key(), "space_link"),
    # the ground segment cannot put on rover/** (only the link crosses): no rule at all for it here
    ("rover", "ground_station", STOP, "operator"),
    ("rover", "ground_station", T.topic("link_ack_rover").key(), "space_link"),
    ("rover", "ground_station", T.topic("downlink").key(), "summariser"),
    ("ground", "space_link", ACK_GROUND, "ground_station"),
    ("ground", "operator", ACK_GROUND, "ground_station"),
    ("ground", "ground_station", SUMMARY_GROUND, "space_link"),
    ("ground", "ground_station", STOP, None),
    ("ground", "operator", STOP, None),
]


@pytest.mark.parametrize("segment,intruder,key,authorised", RULES,
                         ids=[f"{s}:{i}->{k}" for s, i, k, _a in RULES])
def test_an_unauthorised_put_never_reaches_a_subscriber(net, segment, intruder, key, authorised):
    _check_denied(net, segment, intruder, key, authorised)


def test_a_role_cannot_impersonate_another_s_liveliness(net):
    watcher = net.open("supervisor", "rover")
    try:
        net.session("explorer", "rover").liveliness_token(T.liveliness_key("arm_driver"))   # forged
        net.session("explorer", "rover").liveliness_token(T.liveliness_key("explorer"))     # its own
        wait_until(lambda: T.liveliness_key("explorer") in watcher.liveliness_get(f"{T.LIVELINESS_PREFIX}/*"), 10,
                   what="the explorer's own token")
        net.session("arm_driver", "rover").liveliness_token(T.liveliness_key("arm_driver"))
        wait_until(lambda: T.liveliness_key("arm_driver") in watcher.liveliness_get(f"{T.LIVELINESS_PREFIX}/*"), 10,
                   what="the arm driver's own token")
        net.sessions.pop(("arm_driver", "rover")).close()
        wait_until(lambda: T.liveliness_key("arm_driver") not in watcher.liveliness_get(f"{T.LIVELINESS_PREFIX}/*"),
                   10, what="the arm driver gone, despite the explorer's forged token")
    finally:
        watcher.close()


def test_nobody_may_delete(net):
    import zenoh

    watcher = net.open("supervisor", "rover")
    kinds: list = []
    try:
        watcher._keep(watcher.session.declare_subscriber(STOP, lambda s: kinds.append(s.kind)))
        op = net.session("operator", "rover")
        wait_until(lambda: op.session.put(STOP, b"warm") or zenoh.SampleKind.PUT in kinds, 10, interval_s=0.05,
                   what="the operator's put (subscription live)")
        kinds.clear()
        op.session.delete(STOP)
        op.session.put(STOP, b"control")      # same link, after the delete
        wait_until(lambda: zenoh.SampleKind.PUT in kinds, 10, what="the operator's put")
        assert zenoh.SampleKind.DELETE not in kinds
    finally:
        watcher.close()


def test_each_role_can_do_its_own_job(net):
    """Positive side, every role: a put on each of its keys reaches the subscriber."""
    for segment in ("rover", "ground"):
        watcher = net.open("supervisor", segment)
        got: list[tuple[str, bytes]] = []
        try:
            watcher.subscribe_raw("**", lambda k, p: got.append((k, p)))
            for role, segs in T.ROLES.items():
                if segment not in segs:
                    continue
                for key in T.put_keys(role, segment):
                    _put_until_seen(net.session(role, segment), key, f"{role} {key}".encode(), got,
                                    f"{role}'s put on {key}")
        finally:
            watcher.close()
