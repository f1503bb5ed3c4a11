"""The space link's store-and-forward protocol (pure: no zenoh, no wall clock; time comes in as ns).

Rover side: every DownlinkSummary offered by the summariser goes into a persistent `Outbox` first
(sqlite3, see below) and gets the link's own dense sequence number `summary_seq` in the link's
sequence space `link_epoch`. The summariser hears an intake acknowledgement and stops re-offering it.
Then the summary is transmitted through the simulated downlink `Channel` (one-way light delay,
bandwidth, random loss, outage windows) and retransmitted until the ground's `LinkAck` for that
seq comes back through the uplink `Channel` (same delay, loss and outages). A retransmission is
due `rto` after the previous copy finished leaving the transmitter; `rto` must exceed the round trip
(2 x delay + serialisation), the default is 2.5 x delay + 1 s. During a scheduled outage the rover
holds its queue (contact windows are known in advance, like DSN passes); frames that are already in
flight keep flying. Anything put on the air during an outage (e.g. a ground ack) is lost.

Ground side (services/ground_station/core.py `GroundLedger`): dedups by (link_epoch, summary_seq),
delivers in order, holds back out-of-order summaries, and acks every copy it has stored.

The outbox is sqlite3 (atomic, durable transactions: a SIGKILL never leaves a torn record) and every
summary carries the outbox's random `link_epoch` (a replaced outbox restarts its seqs at 1); the
reasoning: docs/link.md.

What a restart of the link process loses: frames in flight on the simulated radio (as a real one
would). Everything unacknowledged is still in the outbox and is transmitted again at start.
"""
from __future__ import annotations

import hashlib
import heapq
import secrets
import threading
from dataclasses import dataclass, field

import numpy as np

from shared.durable import open_durable
from shared.link_delay import DELAY_PRESETS_S, parse_delay  # noqa: F401 (re-exported)
from shared.messages import DownlinkSummary, LinkAck

NS = 1_000_000_000
@dataclass(frozen=True)
class LinkParams:
    delay_s: float = DELAY_PRESETS_S["moon"]
    bandwidth_bps: float | None = 1024.0          # bytes per second, None = unlimited
    loss: float = 0.0                             # probability a frame is lost
    outages: tuple[tuple[float, float], ...] = ()  # (start_s, duration_s) after the link's start
    rto_s: float | None = None                    # retransmission timeout; None = 2.5 x delay + 1 s
    seed: int = 0

    @property
    def rto(self) -> float:
        return self.rto_s if self.rto_s is not None else 2.5 * self.delay_s + 1.0


@dataclass
class ChannelStats:
    frames: int = 0
    bytes: int = 0
    lost_random: int = 0
    lost_outage: int = 0
    delivered: int = 0


class Channel:
    """One direction of the delayed link. Frames leave one after another at `bandwidth_bps`."""

    def __init__(self, params: LinkParams, start_ns: int, rng: np.random.Generator):
        self.params = params
        self.start_ns = start_ns
        self.rng = rng
        self.free_at_ns = start_ns
        self._in_flight: list[tuple[int, int, bytes]] = []   # (arrival_ns, order, payload)
        self._order = 0
        self.stats = ChannelStats()

    def in_outage(self, t_ns: int) -> bool:
        t = (t_ns - self.start_ns) / NS
        return any(start <= t < start + dur for start, dur in self.params.outages)

    def outage_end_ns(self, t_ns: int) -> int:
        t = (t_ns - self.start_ns) / NS
        ends = [start + dur for start, dur in self.params.outages if start <= t < start + dur]
        return self.start_ns + int(max(ends) * NS) if ends else t_ns

    def send(self, payload: bytes, now_ns: int) -> int:
        """Put a frame on the air; returns when it has finished leaving (for retransmission timers)."""
        tx_start = max(now_ns, self.free_at_ns)
        bw = self.params.bandwidth_bps
        tx_end = tx_start + (int(len(payload) / bw * NS) if bw else 0)
        self.free_at_ns = tx_end
        self.stats.frames += 1
        self.stats.bytes += len(payload)
        if self.in_outage(tx_start):
            self.stats.lost_outage += 1
        elif self.params.loss > 0 and self.rng.random() < self.params.loss:
            self.stats.lost_random += 1
        else:
            heapq.heappush(self._in_flight, (tx_end + int(self.params.delay_s * NS), self._order, payload))
            self._order += 1
        return tx_end

    def due(self, now_ns: int) -> list[bytes]:
        out = []
        while self._in_flight and self._in_flight[0][0] <= now_ns:
            out.append(heapq.heappop(self._in_flight)[2])
        self.stats.delivered += len(out)
        return out

    @property
    def in_flight(self) -> int:
        return len(self._in_flight)


class Outbox:
    """The rover's persistent queue of summaries not yet acknowledged by the ground."""

    def __init__(self, path: str = ":memory:"):
        self._lock = threading.Lock()
        # payload is cleared once acked; the row (seq, digest) stays so a late re-offer is no new summary
        self._db = open_durable(
            path,
            "CREATE TABLE IF NOT EXISTS meta (k TEXT PRIMARY KEY, v TEXT)",
            "CREATE TABLE IF NOT EXISTS outbox (seq INTEGER PRIMARY KEY AUTOINCREMENT, "
            "digest TEXT UNIQUE NOT NULL, payload BLOB, acked INTEGER NOT NULL DEFAULT 0)")
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('epoch', ?)", (secrets.token_hex(4),))
            self.epoch: str = self._db.execute("SELECT v FROM meta WHERE k='epoch'").fetchone()[0]
            # in-memory mirror of the unacked rows: the link scans it every step
            self._pending: dict[int, bytes] = dict(
                self._db.execute("SELECT seq, payload FROM outbox WHERE acked=0 ORDER BY seq"))

    def intake(self, payload: bytes) -> tuple[int | None, str]:
        """Store an offered summary. Returns (link seq, "new") or (old seq, "duplicate") for a re-offer,
        or (None, "gap") when an earlier summary of the same publisher has not been taken yet: the
        queue keeps each publisher's order (header.seq consecutive; seq 1 = the publisher restarted),
        the publisher re-offers everything unacknowledged in order."""
        digest = hashlib.sha256(payload).hexdigest()
        summary = DownlinkSummary.model_validate_json(payload)
        src, h = summary.header.source, summary.header.seq
        with self._lock:
            row = self._db.execute("SELECT seq FROM outbox WHERE digest=?", (digest,)).fetchone()
            if row:
                return row[0], "duplicate"
            row = self._db.execute("SELECT v FROM meta WHERE k=?", ("next:" + src,)).fetchone()
            if row is not None and h != 1 and h != int(row[0]):
                return None, "gap" if h > int(row[0]) else "duplicate"
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", ("next:" + src, str(h + 1)))
            seq = self._db.execute("INSERT INTO outbox (digest) VALUES (?)", (digest,)).lastrowid
            stamped = summary.model_copy(update={"summary_seq": seq, "link_epoch": self.epoch})
            encoded = stamped.model_dump_json().encode()
            self._db.execute("UPDATE outbox SET payload=? WHERE seq=?", (encoded, seq))
            self._db.execute("COMMIT")
            self._pending[seq] = encoded
        return seq, "new"

    def pending(self) -> list[tuple[int, bytes]]:
        with self._lock:
            return list(self._pending.items())     # seqs only grow: insertion order is seq order

    def has_pending(self) -> bool:
        with self._lock:
            return bool(self._pending)

    def ack(self, seq: int) -> bool:
        """Mark acknowledged; True if it was pending."""
        with self._lock:
            if seq not in self._pending:
                return False
            self._db.execute("UPDATE outbox SET acked=1, payload=NULL WHERE seq=?", (seq,))
            del self._pending[seq]
            return True

    def counts(self) -> dict[str, int]:
        with self._lock:
            total, acked = self._db.execute("SELECT COUNT(*), COALESCE(SUM(acked), 0) FROM outbox").fetchone()
        return {"queued_total": total, "acked": acked, "pending": total - acked}

    def close(self) -> None:
        with self._lock:
            self._db.close()


@dataclass
class StepResult:
    to_ground: list[bytes] = field(default_factory=list)      # summaries arriving on the ground now
    acks_to_rover: list[LinkAck] = field(default_factory=list)  # ground acks arriving on the rover now


class SpaceLink:
    """Both ends of the link: outbox + downlink channel, and the uplink channel carrying acks back."""

    def __init__(self, outbox: Outbox, params: LinkParams, start_ns: int):
        self.outbox = outbox
        self.params = params
        rng = np.random.default_rng(params.seed)
        self.down = Channel(params, start_ns, rng)
        self.up = Channel(params, start_ns, rng)
        self._last_tx_end: dict[int, int] = {}   # seq -> when its latest copy finished leaving
        self.retransmissions = 0
        self.foreign_acks = 0
        self._lock = threading.Lock()

    def offer(self, payload: bytes) -> tuple[int | None, str]:
        """A summary from the rover network: persist it (the caller acks the intake unless "gap")."""
        return self.outbox.intake(payload)

    def ground_ack(self, payload: bytes, now_ns: int) -> None:
        """An ack published on the ground network: put it on the uplink."""
        with self._lock:
            self.up.send(payload, now_ns)

    def step(self, now_ns: int) -> StepResult:
        out = StepResult()
        with self._lock:
            out.to_ground = self.down.due(now_ns)
            for raw in self.up.due(now_ns):
                ack = LinkAck.model_validate_json(raw)
                if ack.link_epoch != self.outbox.epoch:
                    self.foreign_acks += 1
                    continue
                if self.outbox.ack(ack.summary_seq):
                    self._last_tx_end.pop(ack.summary_seq, None)
                out.acks_to_rover.append(ack)
            if self.down.in_outage(now_ns):
                return out     # scheduled outage: hold the queue
            rto_ns = int(self.params.rto * NS)
            for seq, payload in self.outbox.pending():
                last = self._last_tx_end.get(seq)
                if last is not None and now_ns < last + rto_ns:
                    continue
                if last is not None:
                    self.retransmissions += 1
                self._last_tx_end[seq] = self.down.send(payload, now_ns)
        return out

    def quiet(self) -> bool:
        """Nothing on the air either way and nothing unacknowledged: no step has anything to do
        until a summary or a ground ack comes in."""
        with self._lock:
            return not (self.down.in_flight or self.up.in_flight or self.outbox.has_pending())

    def stats(self) -> dict[str, float]:
        d = {f"down_{k}": v for k, v in vars(self.down.stats).items()}
        d.update({f"up_{k}": v for k, v in vars(self.up.stats).items()})
        d.update(self.outbox.counts())
        d.update(retransmissions=self.retransmissions, foreign_acks=self.foreign_acks,
                 in_flight=self.down.in_flight)
        return d
