"""Typed publish / subscribe / query over Zenoh, driven by the topic registry (shared/topics.py).

`ZenohBus` is the real thing; `FakeNetwork().bus(name)` gives in-memory buses with the same
interface for unit tests (messages still go through JSON, so serialisation is exercised). Cores
never see either: a service's main wires a core to a bus.

Publishing stamps the envelope (schema, version, clock stamp, wall stamp, sequence, source) and
applies the topic's QoS. Receiving validates the payload against the topic's model: a malformed
or wrong-schema payload is rejected, counted (per topic) and logged (rate-limited), and the
subscriber goes on. An exception in a callback is logged and counted, never kills the receiver.
"""
from __future__ import annotations

import dataclasses
import logging
import queue as _queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable

from pydantic import ValidationError

from shared import topics as T
from shared.clock import Clock, WallClock
from shared.messages import Header, Message

log = logging.getLogger("grains.bus")

MessageCallback = Callable[[Message, str], None]    # (message, key)
RawCallback = Callable[[str, bytes], None]           # (key, payload)


@dataclass
class BusStats:
    published: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    received: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    rejected: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    callback_errors: int = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


def _as_topic(t: T.Topic | str) -> T.Topic:
    return T.topic(t) if isinstance(t, str) else t


class Publisher:
    """Typed publisher for one key. `put` stamps the header; thread-safe."""

    def __init__(self, bus: "Bus", topic: T.Topic, key: str, sink: Callable[[bytes], None],
                 handle: object = None):
        self.bus, self.topic, self.key = bus, topic, key
        self._sink = sink
        self._handle = handle
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: Message, *, valid: bool = True, stamp_ns: int | None = None) -> Message:
        if not isinstance(msg, self.topic.type):
            raise TypeError(f"{self.topic.name} carries {self.topic.type.__name__}, not {type(msg).__name__}")
        with self._lock:
            self._seq += 1
            msg.header = Header(
                schema_name=msg.SCHEMA, schema_version=msg.VERSION,
                stamp_ns=self.bus.clock.now_ns() if stamp_ns is None else stamp_ns,
                wall_ns=time.time_ns(), seq=self._seq, source=self.bus.source, valid=valid)
            self._sink(msg.model_dump_json().encode())
            self.bus.stats.published[self.topic.name] += 1
        return msg

    def put_raw(self, payload: bytes) -> None:
        """Forward an already-encoded message unchanged (relays: space link, bag replay)."""
        self._sink(payload)
        self.bus.stats.published[self.topic.name] += 1

    def matched(self) -> bool | None:
        """Whether the network knows a subscriber for this key now (None: the bus cannot tell)."""
        return self.bus._matching(self._handle)

    def close(self) -> None:
        pass


class Bus:
    """Common logic of the real and fake buses."""

    def __init__(self, source: str, clock: Clock | None = None):
        self.source = source
        self.clock: Clock = clock or WallClock()
        self.stats = BusStats()
        self._reject_logged: dict[str, float] = {}
        self._closed = False
        # Set by run_service: the bus of a service that is not one of topics.GROUND_TRUTH_READERS
        # refuses sim/ subscriptions (tools and tests keep the default, unrestricted).
        self.enforce_ground_truth_rule = False

    # --- subclass hooks ---------------------------------------------------------------------
    def _declare_publisher(self, key: str, qos: T.QoS) -> tuple[Callable[[bytes], None], object]:
        raise NotImplementedError

    def _declare_subscriber(self, pattern: str, cb: RawCallback, ordered: str | None = None) -> object:
        raise NotImplementedError

    def _matching(self, handle: object) -> bool | None:
        return None

    # --- typed API ----------------------------------------------------------------------------
    def publisher(self, topic: T.Topic | str, *, block: bool = False, **parts: str) -> Publisher:
        """`block`: this publisher waits rather than drops under congestion, whatever the topic's QoS
        says (a bag replay must deliver every message; the live rover may drop a stale status)."""
        t = _as_topic(topic)
        key = t.key(**parts)
        qos = dataclasses.replace(t.qos, congestion="block") if block else t.qos
        sink, handle = self._declare_publisher(key, qos)
        return Publisher(self, t, key, sink, handle)

    def subscribe(self, topic: T.Topic | str, callback: MessageCallback, *, ordered: str | None = None,
                  **parts: str) -> object:
        """Subscribe to a topic (all instances of a templated key unless `parts` pin them).

        `ordered`: subscriptions given the same name are delivered by one thread, in the order this
        session received their messages. Otherwise each subscription has a thread of its own and
        nothing orders one's messages against another's (docs/graph.md, "One thread per subscriber")."""
        t = _as_topic(topic)
        pattern = t.key(**parts) if parts else t.pattern
        self._check_ground_truth(pattern)
        return self._declare_subscriber(pattern, lambda key, payload: self._deliver(t, key, payload, callback),
                                        ordered)

    def subscribe_raw(self, pattern: str, callback: RawCallback) -> object:
        """Undecoded payloads (logger, `grains topic echo`)."""
        self._check_ground_truth(pattern)
        return self._declare_subscriber(pattern, callback)

    def _check_ground_truth(self, pattern: str) -> None:
        if self.enforce_ground_truth_rule and T.may_match_ground_truth(pattern):
            raise PermissionError(f"{self.source} may not subscribe to {pattern!r}: sim/ ground truth is "
                                  f"only for {sorted(T.GROUND_TRUTH_READERS)}")

    def decode(self, topic: T.Topic, payload: bytes) -> Message | None:
        try:
            return topic.type.model_validate_json(payload)
        except (ValidationError, ValueError) as exc:
            self.stats.rejected[topic.name] += 1
            now = time.monotonic()
            if now - self._reject_logged.get(topic.name, 0.0) > 5.0:   # rate-limited
                self._reject_logged[topic.name] = now
                log.warning("%s: rejected malformed %s payload (%d so far): %s", self.source, topic.name,
                            self.stats.rejected[topic.name], str(exc).splitlines()[0][:200])
            return None

    def _deliver(self, topic: T.Topic, key: str, payload: bytes, callback: MessageCallback) -> None:
        msg = self.decode(topic, payload)
        if msg is None:
            return
        self.stats.received[topic.name] += 1
        try:
            callback(msg, key)
        except Exception:  # a bug in one callback must not kill the receive thread
            self.stats.callback_errors += 1
            log.exception("%s: callback for %s failed", self.source, topic.name)

    # liveliness and queries: overridden by ZenohBus; the fake supports the subset tests need
    def liveliness_token(self, key: str) -> object:
        raise NotImplementedError

    def liveliness_get(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        raise NotImplementedError

    def liveliness_subscribe(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        """callback(key, alive) for every token matching `pattern`, those alive now included."""
        raise NotImplementedError

    def close(self) -> None:
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- the real bus --------------------------------------------------------------------------------
def _zenoh_qos(qos: T.QoS) -> dict:
    import zenoh

    priority = {
        "real_time": zenoh.Priority.REAL_TIME, "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
        "interactive_low": zenoh.Priority.INTERACTIVE_LOW, "data_high": zenoh.Priority.DATA_HIGH,
        "data": zenoh.Priority.DATA, "data_low": zenoh.Priority.DATA_LOW,
        "background": zenoh.Priority.BACKGROUND,
    }[qos.priority]
    congestion = zenoh.CongestionControl.BLOCK if qos.congestion == "block" else zenoh.CongestionControl.DROP
    return {"priority": priority, "congestion_control": congestion, "express": qos.express}


def open_session(cfg: dict, retry_s: float = 10.0):
    """Open a zenoh session, retrying while the router is not up yet (a client's open fails at once)."""
    import zenoh

    from shared.zenoh_config import to_zenoh

    deadline = time.monotonic() + retry_s
    delay = 0.05
    while True:
        try:
            return zenoh.open(to_zenoh(cfg))
        except Exception as exc:  # zenoh raises ZError
            if time.monotonic() >= deadline:
                raise ConnectionError(f"cannot open zenoh session ({cfg.get('connect')}): {exc}") from exc
            time.sleep(delay)   # pacing a retry, not synchronisation
            delay = min(delay * 2, 0.5)


def open_cli_bus(name: str, connect: str, credentials_file: str | None = None, retry_s: float = 1.0,
                 segment: T.Segment = "rover") -> "ZenohBus":
    """A bus for a command-line tool: presents the operator's credentials (shared/credentials.py),
    and if the router refuses them (a router without auth refuses credentials too), tries without.
    It declares the operator's session token, so `grains status` lists the operator as connected."""
    from shared import credentials
    from shared.zenoh_config import client_config

    creds = credentials.for_client(credentials_file)
    attempts = [creds, None] if creds is not None and not credentials_file else [creds]
    error: Exception | None = None
    for attempt in attempts:
        try:
            bus = ZenohBus(name, client_config(connect, credentials=attempt), retry_s=retry_s)
        except ConnectionError as exc:
            error = exc
            continue
        bus.liveliness_token(T.session_liveliness_key(credentials.CLIENT_ROLE, segment))
        return bus
    raise ConnectionError(f"no router at {connect} would take this session: {error}")


class ZenohBus(Bus):
    """Bus over a zenoh session. Keeps every declared entity so close() undeclares them all."""

    def __init__(self, source: str, cfg: dict, clock: Clock | None = None, retry_s: float = 10.0):
        super().__init__(source, clock)
        self.session = open_session(cfg, retry_s)
        self._entities: list = []
        self._ordered: dict[str, tuple[_queue.SimpleQueue, threading.Thread]] = {}
        self._lock = threading.Lock()

    def _keep(self, entity):
        with self._lock:
            self._entities.append(entity)
        return entity

    def _declare_publisher(self, key: str, qos: T.QoS):
        pub = self._keep(self.session.declare_publisher(key, **_zenoh_qos(qos)))
        return pub.put, pub

    def _matching(self, handle: object) -> bool | None:
        return handle.matching_status.matching if handle is not None else None

    def _declare_subscriber(self, pattern: str, cb: RawCallback, ordered: str | None = None):
        if ordered is None:
            def on_sample(sample):
                cb(str(sample.key_expr), sample.payload.to_bytes())
            return self._keep(self.session.declare_subscriber(pattern, on_sample))
        import zenoh
        queue = self._ordered_queue(ordered)

        # Runs on zenoh's receive thread, which hands a link's messages over in the order they came:
        # it only enqueues, so that thread never waits on a callback (one thread delivers the group).
        def enqueue(sample):
            queue.put((cb, str(sample.key_expr), sample.payload.to_bytes()))
        return self._keep(self.session.declare_subscriber(pattern, zenoh.handlers.Callback(enqueue, indirect=False)))

    def _ordered_queue(self, name: str) -> "_queue.SimpleQueue":
        with self._lock:
            if name not in self._ordered:
                q: _queue.SimpleQueue = _queue.SimpleQueue()
                worker = threading.Thread(target=_deliver_in_order, args=(q,), name=f"bus-ordered-{name}",
                                          daemon=True)
                self._ordered[name] = (q, worker)
                worker.start()
            return self._ordered[name][0]

    def queryable(self, key: str, handler: Callable[[bytes | None], bytes]) -> object:
        def on_query(query):
            try:
                payload = query.payload.to_bytes() if query.payload is not None else None
                query.reply(key, handler(payload))
            except Exception:
                log.exception("%s: queryable %s failed", self.source, key)
        return self._keep(self.session.declare_queryable(key, on_query))

    def query(self, key: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
        out = []
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def liveliness_token(self, key: str) -> object:
        return self._keep(self.session.liveliness().declare_token(key))

    def liveliness_subscribe(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        import zenoh

        def on_sample(sample):
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        return self._keep(self.session.liveliness().declare_subscriber(pattern, on_sample, history=True))

    def liveliness_get(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=timeout_s)
                if r.ok is not None]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            entities, self._entities = self._entities, []
        for e in reversed(entities):     # undeclare before closing, or close() can hang
            try:
                e.undeclare()
            except Exception:
                pass
        with self._lock:
            ordered, self._ordered = list(self._ordered.values()), {}
        for q, _worker in ordered:       # what was received before the undeclare is still delivered
            q.put(None)
        for _q, worker in ordered:
            worker.join(timeout=2.0)
        self.session.close()


def _deliver_in_order(q: "_queue.SimpleQueue") -> None:
    while (item := q.get()) is not None:
        cb, key, payload = item
        cb(key, payload)        # _deliver: a failing callback is counted and logged there


# --- the in-memory bus for unit tests ------------------------------------------------------------
class FakeNetwork:
    """An in-memory 'router'. Delivery is synchronous, in the publisher's thread."""

    def __init__(self):
        self._subs: list[tuple[str, RawCallback, "FakeBus"]] = []
        self._tokens: dict[str, "FakeBus"] = {}
        self._live_subs: list[tuple[str, Callable[[str, bool], None], "FakeBus"]] = []
        self._lock = threading.RLock()
        self.log: list[tuple[str, bytes]] = []       # everything ever put, for assertions

    def bus(self, source: str, clock: Clock | None = None) -> "FakeBus":
        return FakeBus(self, source, clock)

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.log.append((key, payload))
            subs = [s for s in self._subs if T.key_matches(s[0], key)]
        for _pattern, cb, _owner in subs:
            cb(key, payload)

    def messages(self, topic: T.Topic | str) -> list[Message]:
        t = _as_topic(topic)
        return [t.type.model_validate_json(p) for k, p in self.log if t.matches(k)]


class FakeBus(Bus):
    def __init__(self, net: FakeNetwork, source: str, clock: Clock | None = None):
        super().__init__(source, clock)
        self.net = net

    def _declare_publisher(self, key: str, qos: T.QoS):
        return (lambda payload: self.net.put(key, payload)), None

    def _declare_subscriber(self, pattern: str, cb: RawCallback, ordered: str | None = None):
        entry = (pattern, cb, self)     # delivery is synchronous: every subscription is in order
        with self.net._lock:
            self.net._subs.append(entry)
        return entry

    def liveliness_token(self, key: str) -> object:
        with self.net._lock:
            self.net._tokens[key] = self
            subs = [s for s in self.net._live_subs if T.key_matches(s[0], key)]
        for _pattern, cb, _owner in subs:
            cb(key, True)
        return key

    def liveliness_subscribe(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        entry = (pattern, callback, self)
        with self.net._lock:
            self.net._live_subs.append(entry)
            alive = [k for k in self.net._tokens if T.key_matches(pattern, k)]
        for key in alive:
            callback(key, True)
        return entry

    def liveliness_get(self, pattern: str, timeout_s: float = 1.0) -> list[str]:
        with self.net._lock:
            return sorted(k for k in self.net._tokens if T.key_matches(pattern, k))

    def close(self) -> None:
        """Like a process that ends: its subscriptions go, its tokens vanish for everyone else."""
        with self.net._lock:
            self.net._subs = [s for s in self.net._subs if s[2] is not self]
            self.net._live_subs = [s for s in self.net._live_subs if s[2] is not self]
            gone = [k for k, owner in self.net._tokens.items() if owner is self]
            for k in gone:
                del self.net._tokens[k]
            subs = list(self.net._live_subs)
        for key in gone:
            for pattern, cb, _owner in subs:
                if T.key_matches(pattern, key):
                    cb(key, False)
        super().close()
