"""Summariser core (pure: no zenoh): digests the summarised topics into budgeted DownlinkSummaries.

Input: every message on a topic the registry marks `summarised` (shared/topics.py). Each becomes a
compact `SummaryItem` (a digest, not the message: the rover's MCAP keeps the full record):
  priority 0  alarm, stop, fault (a rake ending in a fail-safe, a process failed or in backoff)
  priority 1  rake_result, rake_cmd, calibration
  priority 2  map (quantised to one digit per cell, downsampled until it fits half the budget)
  priority 3  health (per service), supervisor
  priority 4  force_stats: mean / max / SD of f_xy over the window (from wrench; no samples kept)
Events (alarms, stops, results, commands, faults) accumulate in the window; state-like items
(map, calibration, health per service, supervisor) are superseded by the newest one of their key.

At the end of each window (service clock) the items are packed by (priority, rover time) until the
encoded summary would exceed `budget_bytes`; what does not fit is counted in `dropped_items` and
discarded (it is still in the rover's log). The summary is published on "downlink" and kept until
the space link acknowledges its intake (`downlink_intake_ack`): unacknowledged ones are offered
again, byte for byte and oldest first, so a restarting link loses nothing, its digest dedup sees a
re-offer, and it takes them in the summariser's order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from shared.map_grid import encode_digits
from shared.messages import (CalibrationInfo, DownlinkSummary, Header, Heartbeat, JammingAlarm, MapSummary,
                             Message, RakeCommand, RakeOutcome, RakeResult, StopCommand, SummaryItem,
                             SupervisorStatus, WrenchSample)

NS = 1_000_000_000
FAIL_SAFE_OUTCOMES = {RakeOutcome.STALE_FORCE, RakeOutcome.DETECTOR_DEADMAN, RakeOutcome.DETECTOR_NOT_ARMED,
                      RakeOutcome.PENETRATION_FAILED, RakeOutcome.FORCE_LIMIT}
# A stamped header at its largest plausible size, so the budget covers the envelope too.
_HEADER_RESERVE = Header(schema_name=DownlinkSummary.SCHEMA, schema_version=DownlinkSummary.VERSION, stamp_ns=10**19, wall_ns=10**19,
                         seq=10**9, source="summariser_xxxxxxxx", valid=False)


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(float(x), nd)


def quantise_map(m: MapSummary, max_bytes: int) -> dict:
    """The map as one digit (0..9) per cell for mean and variance, downsampled by 2 until it fits."""
    nx, ny, dx = m.nx, m.ny, m.dx
    mean, var = list(m.mean), list(m.var)
    while True:
        lo, hi = (min(mean), max(mean)) if mean else (0.0, 0.0)
        vhi = max(var) if var else 0.0
        span = (hi - lo) or 1.0
        body = {"x0": _r(m.x0), "y0": _r(m.y0), "dx": _r(dx, 4), "nx": nx, "ny": ny,
                "mean_lo": _r(lo), "mean_hi": _r(hi), "var_hi": _r(vhi, 4),
                "mean_q": encode_digits(mean, lo, span),
                "var_q": encode_digits(var, 0.0, vhi or 1.0),
                "slides_done": m.slides_done, "slides_budget": m.slides_budget,
                "observations": m.observations, "collisions": m.collisions,
                "outlines": [[[_r(x), _r(y)] for x, y in o[:32]] for o in m.outlines[:8]]}
        size = len(SummaryItem(kind="map", priority=2, rover_ns=0, body=body).model_dump_json())
        if size <= max_bytes or nx * ny <= 4:
            return body
        # average 2x2 blocks (odd edges keep their last row / column)
        nnx, nny = math.ceil(nx / 2), math.ceil(ny / 2)

        def down(vals):
            out = []
            for j in range(nny):
                for i in range(nnx):
                    cells = [vals[y * nx + x] for y in (2 * j, 2 * j + 1) if y < ny
                             for x in (2 * i, 2 * i + 1) if x < nx]
                    out.append(sum(cells) / len(cells))
            return out
        mean, var, nx, ny, dx = down(mean), down(var), nnx, nny, dx * 2


@dataclass
class ForceWindow:
    n: int = 0
    total: float = 0.0
    total_sq: float = 0.0
    peak: float = 0.0
    rake_ids: set = field(default_factory=set)

    def add(self, s: WrenchSample) -> None:
        self.n += 1
        self.total += s.f_xy
        self.total_sq += s.f_xy * s.f_xy
        self.peak = max(self.peak, s.f_xy)
        if s.rake_id is not None:
            self.rake_ids.add(s.rake_id)

    def body(self) -> dict:
        mean = self.total / self.n
        sd = math.sqrt(max(0.0, self.total_sq / self.n - mean * mean))
        return {"n": self.n, "mean": _r(mean), "max": _r(self.peak), "sd": _r(sd), "rake_ids": sorted(self.rake_ids)}


class Summariser:
    """Feed it messages with `on_message`, call `close_window(now_ns)` every window."""

    def __init__(self, budget_bytes: int = 4096, start_ns: int = 0):
        if budget_bytes < 512:
            raise ValueError("budget_bytes must be >= 512 (the envelope alone is ~300 bytes)")
        self.budget_bytes = budget_bytes
        self.window_start_ns = start_ns
        self.seq = 0
        self._events: list[SummaryItem] = []
        self._state: dict[tuple[str, str], SummaryItem] = {}
        self._force = ForceWindow()
        self.superseded = 0
        self.dropped_total = 0

    # --- digesting ------------------------------------------------------------------------------
    def _event(self, kind: str, priority: int, msg: Message, body: dict) -> None:
        self._events.append(SummaryItem(kind=kind, priority=priority, rover_ns=msg.header.stamp_ns, body=body))

    def _latest(self, kind: str, key: str, priority: int, msg: Message, body: dict) -> None:
        if (kind, key) in self._state:
            self.superseded += 1
        self._state[(kind, key)] = SummaryItem(kind=kind, priority=priority, rover_ns=msg.header.stamp_ns, body=body)

    def on_message(self, topic_name: str, msg: Message) -> None:
        if isinstance(msg, WrenchSample):
            self._force.add(msg)
        elif isinstance(msg, JammingAlarm):
            self._event("alarm", 0, msg, {"rake_id": msg.rake_id, "x": _r(msg.x), "y": _r(msg.y), "z": _r(msg.z_score), "score": _r(msg.score),
                                          "f_xy": _r(msg.f_xy), "threshold": _r(msg.threshold),
                                          "trigger_seq": msg.trigger_seq})
        elif isinstance(msg, StopCommand):
            self._event("stop", 0, msg, {"reason": msg.reason[:80], "rake_id": msg.rake_id, "z": _r(msg.z)})
        elif isinstance(msg, RakeResult):
            body = {"rake_id": msg.rake_id, "outcome": msg.outcome.value, "reason": msg.reason[:80],
                    "stop_xy": None if msg.stop_xy is None else [_r(v) for v in msg.stop_xy],
                    "path_s_m": _r(msg.path_s_m), "duration_s": _r(msg.duration_s, 2)}
            if msg.outcome in FAIL_SAFE_OUTCOMES:
                self._event("fault", 0, msg, body)
            else:
                self._event("rake_result", 1, msg, body)
        elif isinstance(msg, RakeCommand):
            self._event("rake_cmd", 1, msg, {"rake_id": msg.rake_id, "kind": msg.kind,
                                             "start": [_r(v) for v in msg.start], "goal": [_r(v) for v in msg.goal],
                                             "mv": _r(msg.mv), "depth": _r(msg.depth)})
        elif isinstance(msg, CalibrationInfo):
            self._latest("calibration", "", 1, msg, {"material": msg.material, "mv_star": _r(msg.mv_star),
                                                     "t_star": _r(msg.t_star), "threshold": _r(msg.threshold)})
        elif isinstance(msg, MapSummary):
            self._latest("map", "", 2, msg, quantise_map(msg, self.budget_bytes // 2))
        elif isinstance(msg, Heartbeat):
            self._latest("health", msg.service, 3, msg, {
                "service": msg.service, "ready": msg.ready, "detail": msg.detail[:60],
                "uptime_s": _r(msg.uptime_s, 1), "rejected": msg.rejected, "pid": msg.pid})
        elif isinstance(msg, SupervisorStatus):
            bad = [p for p in msg.processes if p.state in ("failed", "backoff")]
            for p in bad:
                self._event("fault", 0, msg, {"process": p.name, "state": p.state, "restarts": p.restarts,
                                              "reason": p.reason[:80]})
            self._latest("supervisor", "", 3, msg, {"profile": msg.profile,
                                                    "processes": [[p.name, p.state, p.restarts] for p in msg.processes]})
        else:
            # a topic newly marked summarised: a generic, truncated digest until it gets its own
            body = msg.model_dump(mode="json", exclude={"header"})
            self._latest(topic_name, "", 3, msg, {k: v for k, v in list(body.items())[:8]
                                                  if len(str(v)) < 200})

    # --- packing --------------------------------------------------------------------------------
    def close_window(self, now_ns: int) -> DownlinkSummary:
        items = list(self._events) + list(self._state.values())
        if self._force.n:
            items.append(SummaryItem(kind="force_stats", priority=4, rover_ns=now_ns, body=self._force.body()))
        items.sort(key=lambda it: (it.priority, it.rover_ns))
        self.seq += 1
        base = DownlinkSummary(header=_HEADER_RESERVE, summary_seq=self.seq, window_start_ns=self.window_start_ns,
                               window_end_ns=now_ns, items=[], dropped_items=len(items), link_epoch="x" * 16)
        size = len(base.model_dump_json())
        kept = []
        for it in items:
            cost = len(it.model_dump_json()) + 1     # + the comma
            if size + cost <= self.budget_bytes:
                kept.append(it)
                size += cost
        dropped = len(items) - len(kept)
        self.dropped_total += dropped
        summary = DownlinkSummary(summary_seq=self.seq, window_start_ns=self.window_start_ns, window_end_ns=now_ns,
                                  items=kept, dropped_items=dropped)
        self._events.clear()
        self._state.clear()
        self._force = ForceWindow()
        self.window_start_ns = now_ns
        return summary


class IntakeTracker:
    """Summaries published but not yet acknowledged by the space link's intake: offered again."""

    def __init__(self, retry_s: float = 2.0, max_kept: int = 1000):
        self.retry_ns = int(retry_s * NS)
        self.max_kept = max_kept
        self._unacked: dict[int, tuple[bytes, int]] = {}    # summary_seq -> (payload, last offered ns)
        self.reoffers = 0
        self.evicted = 0

    def published(self, seq: int, payload: bytes, now_ns: int) -> None:
        self._unacked[seq] = (payload, now_ns)
        while len(self._unacked) > self.max_kept:       # the link is gone for very long: keep the newest
            del self._unacked[next(iter(self._unacked))]
            self.evicted += 1

    def acked(self, seq: int) -> None:
        self._unacked.pop(seq, None)

    def due(self, now_ns: int) -> list[bytes]:
        """When the oldest is due, all unacknowledged ones, oldest first (the link takes them in order)."""
        if not self._unacked or now_ns - min(last for _p, last in self._unacked.values()) < self.retry_ns:
            return []
        out = [payload for payload, _last in self._unacked.values()]
        self._unacked = {seq: (payload, now_ns) for seq, (payload, _l) in self._unacked.items()}
        self.reoffers += len(out)
        return out

    @property
    def unacked(self) -> int:
        return len(self._unacked)
