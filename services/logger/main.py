"""The MCAP logger service: records every key the registry marks `logged` into rotated MCAP files.

Subscribes to: the pattern of every `logged` topic of its segment (shared/topics.logged_topics),
  raw payloads, unchanged. The publishers of those keys use BLOCK congestion control (registry
  QoS), so the network never drops silently; inside this process the receive callback only
  enqueues into a bounded queue, and a full queue is a counted drop (heartbeat counter `dropped`).
  (zenoh 1.x subscribers carry no QoS of their own: priority, reliability and congestion control
  are the publishers', set from the registry by shared/bus.py.)
Publishes: `flow_ack` (consumer "logger", stream "wrench", last_seq = the `sensor_seq` of the last
  wrench sample written, the counter the simulator's flow gate and ft_reader's own ack use; every 4th
  sample and within 0.1 s of wall time) so a
  faster-than-real-time simulator can wait for the logger (list "logger" in its --flow-consumers), and its
  heartbeat with counters written / dropped / queue_depth / queue_high_water / rejected / files /
  bytes, write_errors, dropped_disk_full.
Disk full (any OSError writing a file): the file is given up where it stands (readable up to its
  last complete chunk; `grains bag recover`), heartbeat ready=False with the error in its detail,
  records are dropped and counted (dropped_disk_full) while the flow acks go on, so nothing else
  stops; every `--retry-s` a new file is tried.
Files: `--out DIR/grains_<start>_<NNN>.mcap` (see services/logger/core.py for the layout); on
  SIGINT/SIGTERM the queue is drained and every file is finished (summary + indexes). A file whose
  writer died is salvaged with `grains bag recover`.
"""
from __future__ import annotations

import logging
import math
import sys
import time

from shared import topics as T
from shared.flow import FlowAcker
from shared.lifecycle import Service, run_service
from services.logger import foxglove
from services.logger.core import DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_S, Discard, IngestQueue, McapRecorder

log = logging.getLogger("grains.logger")

ACK_STREAM = "wrench"
ACK_FIELD = "sensor_seq"
# Ack every 4th wrench sample written (like ft_reader and the detector, under the sim's --flow-lag 8)
# and what is written within shared.flow's ACK_IDLE_S in any case: an ack per sample was a quarter of
# the messages the sim had to read while raking. No keepalive: the logger acks only progress.
ACK_EVERY = 4


class Logger(Service):
    name = "logger"

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--out", default="runs/latest", help="folder of the MCAP files (created)")
        parser.add_argument("--rotate-mb", type=float, default=256.0, help="start a new file at this size (0: never)")
        parser.add_argument("--rotate-s", type=float, default=0.0, help="start a new file after this long (0: never)")
        parser.add_argument("--chunk-kib", type=float, default=DEFAULT_CHUNK_BYTES / 1024)
        parser.add_argument("--flush-s", type=float, default=DEFAULT_FLUSH_S,
                            help="close the open chunk after this long: the most a crash can lose")
        parser.add_argument("--queue", type=int, default=100_000, help="receive queue capacity (records)")
        parser.add_argument("--no-foxglove-views", dest="foxglove_views", action="store_false",
                            help="do not add the /foxglove/* channels (map grid, scene, probe pose) for Foxglove's panels")
        parser.add_argument("--retry-s", type=float, default=5.0, help="after a write error (disk full), try a new file this often")

    def setup(self) -> None:
        a = self.args
        self.recorder = McapRecorder(
            a.out, T.logged_topics(self.segment), chunk_bytes=int(a.chunk_kib * 1024), flush_s=a.flush_s,
            rotate_bytes=int(a.rotate_mb * 1e6) if a.rotate_mb > 0 else None,
            rotate_s=a.rotate_s if a.rotate_s > 0 else None, progress_fields={ACK_STREAM: ACK_FIELD},
            views=foxglove.FoxgloveView() if a.foxglove_views else None)
        self.ingest = IngestQueue(a.queue)
        self.discard = Discard(self.recorder)    # stands in for the recorder while the disk is full
        self._subs = [self.bus.subscribe_raw(t.pattern, self.ingest.offer) for t in self.recorder.topics]
        self.acker = FlowAcker(self.bus, self.name, stream=ACK_STREAM, every=ACK_EVERY, keepalive_s=math.inf)
        self.write_errors = 0
        self.dropped_disk_full = 0
        self._disk_error: str | None = None
        self._retry_at = 0.0
        self.detail = f"recording to {a.out}"
        log.info("logger: recording %d topics to %s", len(self._subs), a.out)

    def run(self) -> None:
        while not self.stop.is_set():
            if self._disk_error is not None and time.monotonic() >= self._retry_at:
                self._disk_error = None          # try again: the next record opens a new file
            try:
                self.ingest.drain_into(self.recorder if self._disk_error is None else self.discard,
                                       timeout_s=0.05)
            except OSError as exc:
                self._on_write_error(exc)
            self._maybe_ack()
            self._update_counters()

    def _on_write_error(self, exc: OSError) -> None:
        self.write_errors += 1
        self.dropped_disk_full += 1              # the record whose write failed
        self._disk_error = f"{exc.strerror or exc}"
        self._retry_at = time.monotonic() + self.args.retry_s
        log.error("logger: writing %s failed (%s): file given up, dropping records, retry in %.0f s",
                  self.recorder.current_path, exc, self.args.retry_s)
        self.recorder.abandon()

    def _maybe_ack(self, force: bool = False) -> None:
        seq = self.recorder.stats.progress.get(ACK_STREAM, 0)
        if seq != self.acker.last_seq:
            self.acker.processed(seq)
        if force:
            self.acker.flush()
        else:
            self.acker.tick()

    def _update_counters(self) -> None:
        st, q = self.recorder.stats, self.ingest
        self.counters.update(
            written=st.written, dropped=q.dropped, queue_depth=q.depth(), queue_high_water=q.high_water,
            queue_capacity=q.maxsize, rejected=st.rejected + st.unknown_key, files=st.files,
            bytes=self.recorder.bytes_written())
        self.counters.update(write_errors=self.write_errors,
                             dropped_disk_full=self.dropped_disk_full + self.discard.dropped)
        path = self.recorder.current_path
        self.ready = self._disk_error is None
        if self._disk_error is not None:
            self.detail = f"write failed ({self._disk_error}): dropping records"
        else:
            self.detail = f"recording to {path}" if path else f"waiting for messages ({self.args.out})"

    def close(self) -> None:
        for sub in self._subs:           # stop intake, then write what is already queued
            try:
                sub.undeclare()
            except Exception:
                pass
        try:
            while self.ingest.drain_into(self.recorder if self._disk_error is None else self.discard, timeout_s=0.0):
                pass
            self.recorder.finish()
        except OSError as exc:
            self._on_write_error(exc)
        self._maybe_ack(force=True)
        self._update_counters()
        log.info("logger: %d messages in %d file(s), %d dropped, %d rejected: %s",
                 self.recorder.stats.written, self.recorder.stats.files, self.ingest.dropped,
                 self.recorder.stats.rejected, ", ".join(str(p) for p in self.recorder.paths))


def main(argv: list[str] | None = None) -> int:
    return run_service(Logger, argv)


if __name__ == "__main__":
    sys.exit(main())
