"""The logger's pure core: raw (key, payload, log_time) records in, rotated MCAP files out.

No zenoh here: the service shell (services/logger/main.py) feeds `IngestQueue.offer` from its
subscriber callbacks and runs `IngestQueue.drain_into(recorder)` in its writer loop. The MCAP
writing itself (`McapRecorder`, file layout) lives in shared/mcap_writer.py: the ground station
archives with it too.
"""
from __future__ import annotations

import queue
import threading
import time

from shared.mcap_writer import (DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_S, McapRecorder, RecorderStats,  # noqa: F401 (re-exported)
                                file_name, header_stamps, schema_bytes)


class IngestQueue:
    """The bounded hand-off between receive callbacks and the writer thread.

    `offer` never blocks (a zenoh callback must return quickly): when the queue is full the record
    is dropped and counted. `high_water` is the deepest the queue has been (backpressure).
    """

    def __init__(self, maxsize: int = 100_000):
        self.maxsize = maxsize
        self._q: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize)
        self.dropped = 0
        self.offered = 0
        self.high_water = 0
        self._lock = threading.Lock()

    def offer(self, key: str, payload: bytes, log_time_ns: int | None = None) -> bool:
        item = (key, payload, time.time_ns() if log_time_ns is None else log_time_ns)
        try:
            self._q.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped += 1
            return False
        with self._lock:
            self.offered += 1
            depth = self._q.qsize()
            if depth > self.high_water:
                self.high_water = depth
        return True

    def depth(self) -> int:
        return self._q.qsize()

    def drain_into(self, recorder: McapRecorder, timeout_s: float = 0.05, max_items: int = 10_000) -> int:
        """Write what is queued (waiting up to `timeout_s` for the first record), then tick the
        recorder's time-bound flush. Returns how many records were taken."""
        taken = 0
        try:
            item = self._q.get(timeout=timeout_s)
        except queue.Empty:
            item = None
        while item is not None:
            recorder.write(*item)
            taken += 1
            if taken >= max_items:
                break
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                item = None
        recorder.tick(time.time_ns())
        return taken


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
