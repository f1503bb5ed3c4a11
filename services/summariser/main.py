"""Summariser service (rover): the downlink digest.

Subscribes to: every topic the registry marks `summarised` (shared/topics.py summarised_topics()),
and downlink_intake_ack (the space link has persisted a summary).
Publishes: downlink (rover/downlink/summary), one DownlinkSummary per `--window-s` of the service
clock, at most `--budget-bytes` encoded; re-offers a summary the link has not acknowledged.
"""
from __future__ import annotations

import sys
import threading

from shared import topics as T
from shared.lifecycle import Service, run_service
from services.summariser.core import IntakeTracker, Summariser


class SummariserService(Service):
    name = "summariser"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--budget-bytes", type=int, default=4096, help="encoded bytes per summary")
        parser.add_argument("--window-s", type=float, default=10.0, help="summary period (service clock)")
        parser.add_argument("--reoffer-s", type=float, default=2.0,
                            help="re-offer a summary the link has not acknowledged after this long")

    def setup(self):
        self.core = Summariser(self.args.budget_bytes, start_ns=self.clock.now_ns())
        self.intake = IntakeTracker(self.args.reoffer_s)
        self._lock = threading.Lock()       # callbacks run on zenoh threads, windows on ours
        self.pub = self.bus.publisher("downlink")
        for t in T.summarised_topics():
            self.bus.subscribe(t, lambda msg, _key, name=t.name: self._on(name, msg))
        self.bus.subscribe("downlink_intake_ack", lambda ack, _key: self._on_intake(ack.summary_seq))

    def _on(self, name, msg):
        with self._lock:
            self.core.on_message(name, msg)

    def _on_intake(self, seq):
        with self._lock:
            self.intake.acked(seq)

    def run(self):
        while not self.stop.is_set():
            if not self.clock.sleep(min(0.5, self.args.window_s), self.stop):
                break
            self.tick(self.clock.now_ns())

    def tick(self, now: int) -> None:
        """Re-offer what the link has not taken; close the window when it is due."""
        with self._lock:
            reoffers = self.intake.due(now)
            summary = None
            if now >= self.core.window_start_ns + int(self.args.window_s * 1e9):
                summary = self.core.close_window(now)
        for payload in reoffers:
            self.pub.put_raw(payload)
        if summary is not None:
            self.pub.put(summary, stamp_ns=now)
            with self._lock:
                self.intake.published(summary.summary_seq, summary.model_dump_json().encode(), now)
        self.counters.update(summaries=self.core.seq, dropped_items=self.core.dropped_total,
                             superseded=self.core.superseded, unacked_intake=self.intake.unacked,
                             reoffers=self.intake.reoffers)


def main(argv=None) -> int:
    return run_service(SummariserService, argv)


if __name__ == "__main__":
    sys.exit(main())
