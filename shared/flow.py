"""Back-pressure for a faster-than-real-time sim: a consumer tells how far it has got in a stream.

The sim (FlowGate below) never emits sample n while a declared consumer has
acknowledged less than n - lag. A consumer calls `processed(seq)` after handling each sample and
`tick()` now and then: it acks every `every` samples and, when idle, at least every `idle_s` wall
seconds (so the sim learns that it is there, and where it is).
"""
from __future__ import annotations

import logging
import threading
import time

from shared.messages import FlowAck

log = logging.getLogger("grains.sim")


class FlowAcker:
    def __init__(self, bus, consumer: str, stream: str = "wrench", every: int = 4, idle_s: float = 0.1):
        self._pub = bus.publisher("flow_ack", consumer=consumer)
        self.consumer, self.stream, self.every, self.idle_s = consumer, stream, every, idle_s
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

    def tick(self) -> None:
        if time.monotonic() - self._last_wall >= self.idle_s:
            self.ack()


class FlowGate:
    """Back-pressure: sample n waits until every declared consumer acknowledged >= n - lag."""

    def __init__(self, consumers: list[str], lag: int):
        self.consumers = consumers
        self.lag = lag
        self.acks = {c: 0 for c in consumers}
        self._joined: set[str] = set()
        self._last_raw = {c: 0 for c in consumers}
        self.sent = 0                   # the last sample the sim has emitted
        self._cond = threading.Condition()
        self.waits = 0

    def on_ack(self, consumer: str, last_seq: int) -> None:
        if consumer not in self.acks:
            return
        with self._cond:
            if consumer not in self._joined or last_seq < self._last_raw[consumer]:
                # A consumer that (re)appears cannot have seen what was sent before: count it as
                # caught up at this moment, or it would wait for samples the sim never sends.
                self._joined.add(consumer)
                self.acks[consumer] = max(last_seq, self.sent)
            else:
                self.acks[consumer] = max(self.acks[consumer], last_seq)
            self._last_raw[consumer] = last_seq
            self._cond.notify_all()

    def wait_for(self, seq: int, stop: threading.Event) -> bool:
        if not self.consumers:
            return True
        with self._cond:
            self.sent = seq - 1
            waited_since = None
            while min(self.acks.values()) < seq - self.lag:
                if stop.is_set():
                    return False
                if waited_since is None:
                    waited_since, self.waits = time.monotonic(), self.waits + 1
                elif time.monotonic() - waited_since > 5.0:
                    slow = sorted(c for c, a in self.acks.items() if a < seq - self.lag)
                    log.warning("sim held at sample %d: waiting for %s", seq, ", ".join(slow))
                    waited_since = time.monotonic()
                self._cond.wait(0.1)
        return True
