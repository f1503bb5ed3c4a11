"""Space link service: carries summaries from the rover's Zenoh network to the ground's, and acks back.

Holds two sessions: a client of the rover router (--connect, --credentials) and a client of the
ground router (--ground-connect, --ground-credentials).
Rover side: subscribes to downlink (rover/downlink/summary); publishes downlink_intake_ack (the
summary is in the persistent queue) and link_ack_rover (ground acks, after the return delay).
Ground side: publishes ground_summary (ground/downlink/summary) after the one-way delay;
subscribes to ground_ack (ground/downlink/ack) and sends each ack back over the delayed link.

Time is the service clock: `--clock sim` makes delays, outages and retransmission timers follow the
simulator (a 22-minute Mars delay passes in 22 sim-minutes, however fast the sim runs); the loop
polls the protocol core every 10 ms of wall time while anything is on the air or unacknowledged, which
bounds the timing resolution, and sleeps until the next input when the link is quiet.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

from shared import topics as T
from shared.bus import ZenohBus
from shared.lifecycle import Service, read_credentials, run_service
from shared.messages import DownlinkSummary, LinkAck
from shared.zenoh_config import DEFAULT_GROUND_PORT, client_config, endpoint
from services.space_link.core import LinkParams, Outbox, SpaceLink, parse_delay

COUNTERS_S = 0.5
STEP_S = 0.01          # the protocol's timing resolution while anything is on the air or unacknowledged
QUIET_STEP_S = 0.2     # a quiet link waits for its next input instead (most of an idle link's CPU was the 10 ms poll)
DEFAULT_STATE_DIR = Path(os.environ.get("GRAINS_STATE_DIR", Path.home() / ".local" / "state" / "grains"))


def parse_outages(specs: list[str], at: float | None, dur: float | None) -> tuple[tuple[float, float], ...]:
    out = [tuple(float(v) for v in s.split(":", 1)) for s in specs]
    if at is not None:
        out.append((at, dur if dur is not None else 60.0))
    return tuple(out)  # type: ignore[return-value]


class SpaceLinkService(Service):
    name = "space_link"

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--ground-connect", default=endpoint(DEFAULT_GROUND_PORT))
        parser.add_argument("--ground-credentials", default=None)
        parser.add_argument("--delay", default="moon", help="moon (1.3 s) | mars-min (3 min) | mars-max (22 min) | SECONDS")
        parser.add_argument("--bandwidth-bps", type=float, default=1024.0, help="bytes/s; 0 = unlimited")
        parser.add_argument("--loss", type=float, default=0.0, help="probability a frame is lost")
        parser.add_argument("--outage", action="append", default=[], metavar="START:DURATION",
                            help="scheduled outage, seconds after the link's start (repeatable)")
        parser.add_argument("--outage-at", type=float, default=None)
        parser.add_argument("--outage-s", type=float, default=None)
        parser.add_argument("--rto-s", type=float, default=None, help="retransmission timeout (default 2.5 x delay + 1 s)")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--state-dir", default=str(DEFAULT_STATE_DIR), help="where the persistent queue lives")

    def setup(self):
        a = self.args
        params = LinkParams(delay_s=parse_delay(a.delay), bandwidth_bps=a.bandwidth_bps or None, loss=a.loss,
                            outages=parse_outages(a.outage, a.outage_at, a.outage_s), rto_s=a.rto_s, seed=a.seed)
        if params.rto <= 2 * params.delay_s:
            raise ValueError(f"--rto-s {params.rto} must exceed the round trip {2 * params.delay_s} s")
        Path(a.state_dir).mkdir(parents=True, exist_ok=True)
        self.outbox = Outbox(str(Path(a.state_dir) / "space_link_outbox.sqlite"))
        self.link = SpaceLink(self.outbox, params, start_ns=self.clock.now_ns())
        self.ground = ZenohBus(self.name, client_config(a.ground_connect, credentials=read_credentials(a.ground_credentials)),
                               clock=self.clock)
        self.ground.liveliness_token(T.liveliness_key(self.name, "ground"))
        self.to_ground = self.ground.publisher("ground_summary")
        self.intake_ack = self.bus.publisher("downlink_intake_ack")
        self.ack_rover = self.bus.publisher("link_ack_rover")
        self.bus.subscribe("downlink", self._on_summary)
        self._input = threading.Event()     # a summary or a ground ack came: step now
        self.ground.subscribe("ground_ack", self._on_ground_ack)
        self.detail = f"epoch {self.outbox.epoch}, delay {params.delay_s:g} s, rto {params.rto:g} s"

    def _on_ground_ack(self, ack: LinkAck, _key):
        self.link.ground_ack(ack.model_dump_json().encode(), self.clock.now_ns())
        self._input.set()

    def _on_summary(self, summary: DownlinkSummary, _key):
        _seq, status = self.link.offer(summary.model_dump_json().encode())
        self._input.set()
        if status == "gap":
            return      # an earlier one is missing: the summariser re-offers all in order
        self.intake_ack.put(LinkAck(summary_seq=summary.summary_seq, link_epoch=self.outbox.epoch))

    def run(self):
        counted = 0.0
        while not self.stop.is_set():
            self._input.wait(QUIET_STEP_S if self.link.quiet() else STEP_S)
            self._input.clear()
            if self.stop.is_set():
                break
            out = self.link.step(self.clock.now_ns())
            for payload in out.to_ground:
                self.to_ground.put_raw(payload)
            for ack in out.acks_to_rover:
                self.ack_rover.put_raw(ack.model_dump_json().encode())
            # the counters (an SQLite count of the outbox) go out with the 2 Hz heartbeat: refreshed
            # at that pace, not at every 10 ms step (that was most of an idle link's CPU)
            if time.monotonic() - counted >= COUNTERS_S:
                self.counters = {k: float(v) for k, v in self.link.stats().items()}
                counted = time.monotonic()

    def close(self):
        self.ground.close()
        self.outbox.close()


def main(argv=None) -> int:
    return run_service(SpaceLinkService, argv)


if __name__ == "__main__":
    sys.exit(main())
