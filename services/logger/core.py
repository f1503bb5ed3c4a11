"""The logger's pure core: raw (key, payload, log_time) records in, rotated MCAP files out.

No zenoh here: the service shell (services/logger/main.py) feeds `IngestQueue.offer` from its
subscriber callbacks and runs `IngestQueue.drain_into(recorder)` in its writer loop. The MCAP
writing itself (`McapRecorder`, file layout) lives in shared/mcap_writer.py: the ground station
archives with it too.
"""
from __future__ import annotations

import threading
import time
from collections import deque

from shared.mcap_writer import (DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_S, McapRecorder, RecorderStats,  # noqa: F401 (re-exported)
                                file_name, header_stamps, schema_bytes)


class IngestQueue:
    """The bounded hand-off between receive callbacks and the writer thread.

    `offer` never blocks (a zenoh callback must return quickly): when the queue is full the record
    is dropped and counted. `high_water` is the deepest the queue has been (backpressure).
    The writer is woken once `wake_batch` records wait (or by its own timeout), not per record: at 1x
    a rake sends the logger ~250 records per second one by one, and a thread wake-up per record was
    most of what the writer's loop cost. The sim's flow gate never waits on a smaller backlog than
    that (it holds the sim once 8 samples, >= 16 records, are unacknowledged), so nothing stalls;
    4 rather than 8 keeps the logger's acks close behind at max speed (docs/graph.md).
    """

    def __init__(self, maxsize: int = 100_000, wake_batch: int = 4):
        self.maxsize = maxsize
        self.wake_batch = max(1, int(wake_batch))
        self._items: deque[tuple[str, bytes, int]] = deque()
        self._cond = threading.Condition()
        self.dropped = 0
        self.offered = 0
        self.high_water = 0

    def offer(self, key: str, payload: bytes, log_time_ns: int | None = None) -> bool:
        item = (key, payload, time.time_ns() if log_time_ns is None else log_time_ns)
        with self._cond:
            depth = len(self._items)
            if depth >= self.maxsize:
                self.dropped += 1
                return False
            self._items.append(item)
            self.offered += 1
            depth += 1
            if depth > self.high_water:
                self.high_water = depth
            if depth == self.wake_batch:
                self._cond.notify()
        return True

    def depth(self) -> int:
        return len(self._items)

    def drain_into(self, recorder: McapRecorder, timeout_s: float = 0.05, max_items: int = 10_000) -> int:
        """Write what is queued (waiting up to `timeout_s` for `wake_batch` records), then tick the
        recorder's time-bound flush. Returns how many records were taken."""
        with self._cond:
            if len(self._items) < self.wake_batch and timeout_s > 0:
                self._cond.wait(timeout_s)
            n = min(len(self._items), max_items)
            batch = [self._items.popleft() for _ in range(n)]
        for i, item in enumerate(batch):
            try:
                recorder.write(*item)
            except BaseException:
                # the failing record is the caller's to count; the rest go back, first in line
                with self._cond:
                    self._items.extendleft(reversed(batch[i + 1:]))
                raise
        recorder.tick(time.time_ns())
        return n


class Discard:
    """The recorder's stand-in while the disk is full: counts the record, keeps the flow ack's progress."""

    def __init__(self, recorder: McapRecorder):
        self.recorder = recorder
        self.dropped = 0

    def write(self, key: str, payload: bytes, _log_time_ns: int) -> bool:
        self.dropped += 1
        self.recorder.note_progress(key, payload)
        return False

    def tick(self, _now_ns: int) -> bool:
        return False
