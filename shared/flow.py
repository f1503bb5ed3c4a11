"""Back-pressure for a faster-than-real-time sim: a consumer tells how far it has got in a stream.

The sim (services/sim/main.py FlowGate) never emits sample n while a declared consumer has
acknowledged less than n - lag. A consumer calls `processed(seq)` after handling each sample and
`tick()` now and then: it acks every `every` samples and, when idle, at least every `idle_s` wall
seconds (so the sim learns that it is there, and where it is).
"""
from __future__ import annotations

import threading
import time

from shared.messages import FlowAck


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
