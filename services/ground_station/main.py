"""Ground station service (ground segment): archives what the space link delivers, acks it, shows it.

Subscribes to: ground_summary (ground/downlink/summary), raw: validated here, malformed or
unsequenced payloads are rejected and counted (heartbeat counter `rejected_summaries`).
Publishes: ground_ack (ground/downlink/ack) for every stored copy, carried back by the link;
its heartbeat on ground/health/ground_station.
Archive: `--archive-dir` holds the ledger (ground_ledger.sqlite: exactly-once, in-order record,
survives restarts) and one MCAP file per run (grains_<start>_NNN.mcap, the logger's recorder
core), the input of `grains ground --report`. Interactive (stdout is a terminal): a live dashboard, redrawn every second.
Live page (`--web-port P`, 0 = any free port; off by default): served on 127.0.0.1 by web.py from the
LiveModel (live.py) of what arrived; the operator's alarm acknowledgements go to the ledger.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
from pathlib import Path

from shared import topics as T
from shared.link_delay import parse_delay
from shared.mcap_writer import McapRecorder
from shared.lifecycle import Service, run_service
from shared.messages import LinkAck
from services.ground_station.core import GroundLedger, GroundView, validate
from services.ground_station.live import LiveModel
from services.ground_station.web import GroundWeb, LiveHub

log = logging.getLogger("grains.ground_station")
DEFAULT_ARCHIVE_DIR = Path(os.environ.get("GRAINS_STATE_DIR", Path.home() / ".local" / "state" / "grains")) / "ground"


class GroundStation(Service):
    name = "ground_station"
    segment = "ground"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--archive-dir", default=str(DEFAULT_ARCHIVE_DIR))
        parser.add_argument("--delay", default="moon", help="the link's one-way delay, for the dashboard")
        parser.add_argument("--dashboard", choices=["auto", "on", "off"], default="auto")
        parser.add_argument("--web-port", type=int, default=None,
                            help="serve the live page on http://127.0.0.1:PORT/ (0 = a free port; default off)")

    def setup(self):
        archive = Path(self.args.archive_dir)
        archive.mkdir(parents=True, exist_ok=True)
        self.ledger = GroundLedger(str(archive / "ground_ledger.sqlite"))
        # one file per run (grains_<start>_NNN.mcap); small chunks flushed every second
        self.mcap = McapRecorder(archive, topics=[T.topic("ground_summary")], chunk_bytes=8192, flush_s=1.0)
        self.summary_key = T.topic("ground_summary").key()
        self.view = GroundView(light_delay_s=parse_delay(self.args.delay))
        self._lock = threading.Lock()
        self._closed = False
        self.ack = self.bus.publisher("ground_ack")
        self.web = None
        self.live = LiveHub(LiveModel(light_delay_s=parse_delay(self.args.delay)))
        if self.args.web_port is not None:
            try:
                self.web = GroundWeb(self.live, self.args.web_port, on_ack=self.ledger.record_ack).start()
            except OSError as exc:      # the page is a convenience: the archive and acks go on without it
                log.error("live page not served on port %s: %s", self.args.web_port, exc)
            else:
                log.info("live page: %s", self.web.url)
                print(f"ground station live page: {self.web.url}", flush=True)
        self.bus.subscribe_raw(T.topic("ground_summary").key(), self._on_payload)

    def _on_payload(self, _key: str, payload: bytes) -> None:
        arrived = time.time_ns()
        summary, why = validate(payload)
        with self._lock:
            if self._closed:
                return
            if summary is None:
                self.view.on_reject(why)
                self.counters["rejected_summaries"] = self.view.rejected
                return
            status, delivered = self.ledger.accept(summary, payload, arrived)
            for s in delivered:
                self.mcap.write(self.summary_key, s.model_dump_json().encode(), arrived)
                self.view.on_summary(s, arrived)
                self.live.update(lambda m, s=s: m.on_summary(s, arrived))
            self.counters.update(delivered=self.view.received, duplicates=self.ledger.duplicates,
                                 held_back=self.ledger.held_back, rejected_summaries=self.view.rejected)
        # ack after the copy is durable in the ledger
        self.ack.put(LinkAck(summary_seq=summary.summary_seq, link_epoch=summary.link_epoch))

    def run(self):
        interactive = self.args.dashboard == "on" or (self.args.dashboard == "auto" and sys.stdout.isatty())
        while not self.stop.wait(1.0):
            with self._lock:
                self.mcap.tick(time.time_ns())
            self.live.update(lambda m: m.tick(time.time_ns()))
            if interactive:
                with self._lock:
                    text = self.view.render()
                sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
                sys.stdout.flush()

    def close(self):
        if self.web is not None:
            self.web.close()
        with self._lock:
            self._closed = True
            self.mcap.finish()
            self.ledger.close()


def main(argv=None) -> int:
    return run_service(GroundStation, argv)


if __name__ == "__main__":
    sys.exit(main())
