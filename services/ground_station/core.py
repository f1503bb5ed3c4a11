"""Ground station core (pure: no zenoh): exactly-once in-order delivery, the archive, the dashboard.

`GroundLedger` is the ground end of the space link protocol (services/space_link/core.py): a
summary copy is validated, stored, acknowledged; summaries are delivered strictly in
`summary_seq` order per `link_epoch`, duplicates (retransmissions whose ack was lost or late) are
re-acknowledged and dropped, out-of-order ones are held back until the gap is filled. The ledger is
sqlite3 (same reasons as the link's outbox): the delivered watermark and the held-back copies
survive a restart, so a restarted ground station neither delivers a summary twice nor loses one it
has acknowledged. Delivered summaries are kept in the ledger too (the authoritative archive); the
MCAP archive (the logger's recorder core, services/logger/core.py, written by the service shell)
is the export for Foxglove and `grains ground --report`.

`GroundView` is what the dashboard shows: age of the newest summary, the rover time it speaks for,
alarms, slides, the map as ASCII, health. The same class serves the ground station and the
read-only `grains ground` viewer.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from pydantic import ValidationError

from shared.durable import open_durable
from shared.map_grid import decode_map_grid  # noqa: F401 (re-exported)
from shared.messages import DownlinkSummary

NS = 1_000_000_000


def validate(payload: bytes) -> tuple[DownlinkSummary | None, str]:
    """Parse and sanity-check a summary; returns (summary, "") or (None, why it was rejected)."""
    try:
        s = DownlinkSummary.model_validate_json(payload)
    except (ValidationError, ValueError) as exc:
        return None, str(exc).splitlines()[0][:200]
    if s.header.schema_name != DownlinkSummary.SCHEMA:
        return None, "unstamped header"
    if s.summary_seq < 1 or not s.link_epoch:
        return None, "no link sequence (not from the space link)"
    if s.window_end_ns < s.window_start_ns or s.dropped_items < 0:
        return None, "inconsistent window"
    return s, ""


class GroundLedger:
    def __init__(self, path: str = ":memory:"):
        self._lock = threading.Lock()
        self._db = open_durable(
            path,
            "CREATE TABLE IF NOT EXISTS watermark (epoch TEXT PRIMARY KEY, upto INTEGER NOT NULL)",
            "CREATE TABLE IF NOT EXISTS held (epoch TEXT, seq INTEGER, payload BLOB, PRIMARY KEY (epoch, seq))",
            "CREATE TABLE IF NOT EXISTS delivered (epoch TEXT, seq INTEGER, payload BLOB, "
            "arrived_wall_ns INTEGER, PRIMARY KEY (epoch, seq))",
            "CREATE TABLE IF NOT EXISTS operator_acks (alarm_id INTEGER, severity TEXT, kind TEXT, text TEXT, "
            "operator TEXT, acked_wall_ns INTEGER, alarm_ert_ns INTEGER, alarm_rover_ns INTEGER)")
        self.duplicates = 0
        self.held_back = 0

    def accept(self, summary: DownlinkSummary, payload: bytes, arrived_wall_ns: int
               ) -> tuple[str, list[DownlinkSummary]]:
        """Store one copy. Returns (status, summaries delivered now in order); status is one of
        "delivered", "held", "duplicate". Every status is acknowledged by the caller."""
        epoch, seq = summary.link_epoch, summary.summary_seq
        with self._lock:
            row = self._db.execute("SELECT upto FROM watermark WHERE epoch=?", (epoch,)).fetchone()
            upto = row[0] if row else 0
            if seq <= upto or self._db.execute("SELECT 1 FROM held WHERE epoch=? AND seq=?",
                                               (epoch, seq)).fetchone():
                self.duplicates += 1
                return "duplicate", []
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("INSERT INTO held VALUES (?, ?, ?)", (epoch, seq, payload))
            delivered = []
            while True:
                nxt = self._db.execute("SELECT payload FROM held WHERE epoch=? AND seq=?", (epoch, upto + 1)).fetchone()
                if nxt is None:
                    break
                upto += 1
                self._db.execute("DELETE FROM held WHERE epoch=? AND seq=?", (epoch, upto))
                self._db.execute("INSERT INTO delivered VALUES (?, ?, ?, ?)", (epoch, upto, nxt[0], arrived_wall_ns))
                delivered.append(DownlinkSummary.model_validate_json(nxt[0]))
            self._db.execute("INSERT OR REPLACE INTO watermark VALUES (?, ?)", (epoch, upto))
            self._db.execute("COMMIT")
        if not delivered:
            self.held_back += 1
            return "held", []
        return "delivered", delivered

    def delivered(self, epoch: str | None = None) -> list[tuple[str, int]]:
        with self._lock:
            q = "SELECT epoch, seq FROM delivered" + (" WHERE epoch=?" if epoch else "") + " ORDER BY rowid"
            return list(self._db.execute(q, (epoch,) if epoch else ()))

    def record_ack(self, rec: dict) -> None:
        """An operator's acknowledgement of an alarm on the live page (services/ground_station/live.py)."""
        with self._lock:
            self._db.execute("INSERT INTO operator_acks VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             (rec["alarm_id"], rec["severity"], rec["kind"], rec["text"], rec["operator"],
                              rec["acked_wall_ns"], rec["alarm_ert_ns"], rec["alarm_rover_ns"]))

    def acks(self) -> list[dict]:
        with self._lock:
            cur = self._db.execute("SELECT * FROM operator_acks ORDER BY rowid")
            names = [c[0] for c in cur.description]
            return [dict(zip(names, row)) for row in cur]

    def close(self) -> None:
        with self._lock:
            self._db.close()


# --- what the operator sees -----------------------------------------------------------------------
@dataclass
class GroundView:
    light_delay_s: float = 0.0
    last_summary: DownlinkSummary | None = None
    last_arrival_wall_ns: int | None = None
    received: int = 0
    rejected: int = 0
    last_reject: str = ""
    alarms: list[dict] = field(default_factory=list)
    rake_results: list[dict] = field(default_factory=list)
    health: dict[str, dict] = field(default_factory=dict)
    map: dict | None = None
    force: dict | None = None
    dropped_items: int = 0

    def on_reject(self, why: str) -> None:
        self.rejected += 1
        self.last_reject = why

    def on_summary(self, s: DownlinkSummary, arrived_wall_ns: int) -> None:
        self.last_summary, self.last_arrival_wall_ns = s, arrived_wall_ns
        self.received += 1
        self.dropped_items += s.dropped_items
        for item in s.items:
            if item.kind in ("alarm", "stop", "fault"):
                self.alarms.append({"kind": item.kind, "rover_ns": item.rover_ns, **item.body})
                del self.alarms[:-50]
            elif item.kind == "rake_result":
                self.rake_results.append(item.body)
                del self.rake_results[:-50]
            elif item.kind == "health":
                self.health[item.body.get("service", "?")] = item.body
            elif item.kind == "map":
                self.map = item.body
            elif item.kind == "force_stats":
                self.force = item.body

    def render(self, now_wall_ns: int | None = None, width: int = 78) -> str:
        now = now_wall_ns or time.time_ns()
        lines = ["GRAINS ground station".ljust(width)]
        s = self.last_summary
        if s is None:
            lines.append(f"no summary yet (light delay {self.light_delay_s:.1f} s); rejected {self.rejected}")
            return "\n".join(lines)
        age = (now - self.last_arrival_wall_ns) / NS
        speaks_for = (now - s.header.wall_ns) / NS
        lines.append(f"newest summary #{s.summary_seq} (epoch {s.link_epoch}) arrived {age:.1f} s ago; "
                     f"received {self.received}, rejected {self.rejected}, dropped items {self.dropped_items}")
        lines.append(f"it speaks for the rover as it was {speaks_for:.1f} s ago "
                     f"(window to rover t={s.window_end_ns / NS:.1f} s; one-way light delay {self.light_delay_s:.1f} s)")
        if self.force:
            f = self.force
            lines.append(f"force f_xy: mean {f.get('mean', 0):.2f} N  max {f.get('max', 0):.2f} N  "
                         f"sd {f.get('sd', 0):.2f} N  (n={f.get('n', 0)})")
        lines.append(f"alarms / stops / faults ({len(self.alarms)}):")
        for a in self.alarms[-5:]:
            lines.append(f"  {a['kind']:6s} rover t={a['rover_ns'] / NS:9.1f} s  "
                         + " ".join(f"{k}={v}" for k, v in a.items() if k not in ('kind', 'rover_ns'))[:width - 30])
        if self.map:
            m = self.map
            lines.append(f"map: slides {m.get('slides_done')}/{m.get('slides_budget')}, "
                         f"{m.get('observations')} observations")
            lines.extend("  " + row for row in ascii_map(m))
        lines.append("health:")
        for name, h in sorted(self.health.items()):
            lines.append(f"  {name:18s} {'ready' if h.get('ready') else 'NOT READY':9s} up {h.get('uptime_s', 0):7.0f} s  "
                         f"{h.get('detail', '')[:30]}")
        return "\n".join(lines)


def ascii_map(body: dict, shades: str = " .:-=+*#%@") -> list[str]:
    nx, ny, values = decode_map_grid(body)
    if len(values) != nx * ny:
        return ["(map grid malformed)"]
    rows = []
    for j in reversed(range(ny)):          # y up
        rows.append("".join(shades[min(len(shades) - 1, int(v * (len(shades) - 1) + 0.5))]
                            for v in values[j * nx:(j + 1) * nx]))
    return rows
