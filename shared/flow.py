"""Back-pressure for a faster-than-real-time sim: a consumer tells how far it has got in a stream.

The sim (FlowGate below) never emits sample n while a declared consumer has
acknowledged less than n - lag. A consumer calls `processed(seq)` after handling each sample and
`tick()` now and then: it acks every `every` samples, what it processed since its last ack once
`idle_s` wall seconds have passed, and with nothing new every `keepalive_s` (so the sim learns that
it is there, and where it is). An unchanged ack tells the gate nothing new (only progress refreshes
a consumer there), so at the F/T rest rate (6.25 Hz) the 0.1 s repeats were more acks than samples.
"""
from __future__ import annotations

import logging
import threading
import time

from shared.messages import FlowAck

log = logging.getLogger("grains.sim")


# What a consumer processed is acked within this much wall time even short of `every` samples. The
# gate never needs it (its lag > every): at 0.1 s the 6.25 Hz rest stream got an ack per sample.
ACK_IDLE_S = 0.5


class FlowAcker:
    def __init__(self, bus, consumer: str, stream: str = "wrench", every: int = 4, idle_s: float = ACK_IDLE_S,
                 keepalive_s: float = 1.0):
        self._pub = bus.publisher("flow_ack", consumer=consumer)
        self.consumer, self.stream, self.every, self.idle_s = consumer, stream, every, idle_s
        self.keepalive_s = keepalive_s
        self.last_seq = 0
        self._acked = 0
        self._last_wall = 0.0
        self._lock = threading.Lock()

    def processed(self, seq: int) -> None:
        with self._lock:
            self.last_seq = seq
            due = seq - self._acked >= self.every
        if due:
            self.ack()

    def ack(self) -> None:
        # Publish under the lock: two threads acking (the stream callback and the idle tick) must
        # never put an older seq after a newer one, or the sim's gate reads it as a restart and
        # stops waiting for this consumer.
        with self._lock:
            self._acked = self.last_seq
            self._last_wall = time.monotonic()
            self._pub.put(FlowAck(consumer=self.consumer, stream=self.stream, last_seq=self.last_seq))

    def _pending(self) -> bool:
        with self._lock:
            return self.last_seq != self._acked

    def flush(self) -> None:
        """Ack what was processed since the last ack, if anything (at shutdown)."""
        if self._pending():
            self.ack()

    def tick(self) -> None:
        pending = self._pending()
        if time.monotonic() - self._last_wall >= (self.idle_s if pending else self.keepalive_s):
            self.ack()


class FlowGate:
    """Back-pressure: sample n waits until every declared consumer acknowledged >= n - lag.

    No consumer can hold the sim forever: one whose liveliness token is gone (it died) is released
    at once, one whose acks have not moved on for `release_s` of wall time while the sim waits for
    it (hung, restarted and not acking, or acking on but waiting for samples that were lost on the
    way, e.g. while the CAN hub was down) is released then; a released consumer rejoins, caught up,
    with its first ack that differs from where it stood (it moved on, or restarted from 0).
    A consumer that says it is busy (FlowAck.busy: alive, holding its acks for work that needs no
    more samples) is not released for standing still while it keeps saying so, for at most
    `busy_max_s` since its ack last moved on: a first GP fit under a CPU hog took more than 3 s.
    """

    def __init__(self, consumers: list[str], lag: int, release_s: float = 3.0, monotonic=time.monotonic,
                 upstream: str | None = None, busy_max_s: float = 60.0):
        """`upstream`: the consumer the others see the stream through (ft_reader: the rest read its
        wrench samples). When it is released they are too: without it their acks cannot move on."""
        self._now = monotonic
        self.upstream = upstream
        self.consumers = consumers
        self.lag = lag
        self.release_s = release_s
        self.busy_max_s = busy_max_s
        self._busy_wall: dict[str, float] = {}      # when it last said it is busy
        self.acks = {c: 0 for c in consumers}
        self._joined: set[str] = set()
        self._released: set[str] = set()
        self._last_raw = {c: 0 for c in consumers}
        self._last_ack_wall = {c: monotonic() for c in consumers}   # when its ack last moved on
        self.sent = 0                   # the last sample the sim has emitted
        self._cond = threading.Condition()
        self.waits = 0
        self.waited_on = {c: 0 for c in consumers}     # waits that each consumer was behind in: who paces the sim
        self.releases = 0

    def on_liveliness(self, consumer: str, alive: bool) -> None:
        if consumer in self.acks and not alive:
            with self._cond:
                self._release(consumer, "it is gone (liveliness lost)")
                self._cond.notify_all()

    def _release(self, consumer: str, why: str) -> None:
        if consumer not in self._released:
            self._released.add(consumer)
            self.releases += 1
            log.warning("flow control no longer waits for %s: %s", consumer, why)
            if consumer == self.upstream:
                for other in self.acks:
                    if other != consumer:
                        self._release(other, f"{consumer}, whose stream it reads, is released")

    def on_ack(self, consumer: str, last_seq: int, busy: bool = False) -> None:
        if consumer not in self.acks:
            return
        with self._cond:
            if busy:
                self._busy_wall[consumer] = self._now()
            else:
                self._busy_wall.pop(consumer, None)
            before = self.acks[consumer]
            if consumer in self._released:
                if last_seq == self._last_raw[consumer] and last_seq != 0:
                    return      # still where it was released: it rejoins once it moves on (or restarts at 0)
                self._released.discard(consumer)
                self._joined.discard(consumer)      # rejoins below, caught up at this moment
                log.info("flow control waits for %s again", consumer)
            rejoined = consumer not in self._joined or last_seq < self._last_raw[consumer]
            if rejoined:
                # A consumer that (re)appears cannot have seen what was sent before: count it as
                # caught up at this moment, or it would wait for samples the sim never sends.
                self._joined.add(consumer)
                self.acks[consumer] = max(last_seq, self.sent)
            else:
                self.acks[consumer] = max(self.acks[consumer], last_seq)
            self._last_raw[consumer] = last_seq
            if rejoined or self.acks[consumer] > before:
                self._last_ack_wall[consumer] = self._now()
            self._cond.notify_all()

    def _busy(self, consumer: str, now: float) -> bool:
        said = self._busy_wall.get(consumer)
        return (said is not None and now - said <= self.release_s
                and now - self._last_ack_wall[consumer] <= self.busy_max_s)

    def wait_for(self, seq: int, stop: threading.Event) -> bool:
        if not self.consumers:
            return True
        with self._cond:
            self.sent = seq - 1
            waited_since = None
            while True:
                slow = [c for c, a in self.acks.items() if a < seq - self.lag and c not in self._released]
                if not slow:
                    return True
                if stop.is_set():
                    return False
                now = self._now()
                if waited_since is None:
                    waited_since, self.waits = now, self.waits + 1
                    for c in slow:
                        self.waited_on[c] += 1
                for c in slow:
                    if self._busy(c, now):
                        continue
                    if now - max(waited_since, self._last_ack_wall[c]) > self.release_s:
                        self._release(c, f"its ack has not moved on for {self.release_s:g} s of wall time "
                                         f"(hung, or waiting for lost samples?)")
                self._cond.wait(0.1)
