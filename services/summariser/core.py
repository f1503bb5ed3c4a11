"""Summariser core (pure: no zenoh): digests the summarised topics into budgeted DownlinkSummaries.

Input: every message on a topic the registry marks `summarised` (shared/topics.py). Each becomes a
compact `SummaryItem` (a digest, not the message: the rover's MCAP keeps the full record):
  priority 0  alarm, stop, fault (a rake ending in a fail-safe, a process failed or in backoff)
  priority 1  rake_result, rake_cmd, calibration; detection: the trace of a rake the detector stopped
              (f_xy binned to its max over the last DETECTION_SPAN_S before the stop, and the z scores the
              detector's status reported: one per refit, the stop's own z last), at most a quarter budget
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

import json
import math
from collections import deque
from dataclasses import dataclass, field

from shared.map_grid import encode_digits
from shared.messages import (CalibrationInfo, DetectorStatus, DownlinkSummary, Header, Heartbeat, JammingAlarm, MapSummary,
                             Message, RakeCommand, RakeOutcome, RakeResult, StopCommand, SummaryItem,
                             SupervisorStatus, WrenchSample)

NS = 1_000_000_000
FAIL_SAFE_OUTCOMES = {RakeOutcome.STALE_FORCE, RakeOutcome.DETECTOR_DEADMAN, RakeOutcome.DETECTOR_NOT_ARMED,
                      RakeOutcome.PENETRATION_FAILED, RakeOutcome.FORCE_LIMIT}
# A stamped header at its largest plausible size, so the budget covers the envelope too.
_HEADER_RESERVE = Header(schema_name=DownlinkSummary.SCHEMA, schema_version=DownlinkSummary.VERSION, stamp_ns=10**19, wall_ns=10**19,
                         seq=10**9, source="summariser_xxxxxxxx", valid=False)


DETECTION_SPAN_S = 10.0       # of force and z before a stop, in the detection trace
DETECTION_BINS = 60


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


@dataclass
class DetectionTrace:
    """Recent f_xy samples and detector z scores, cut into a `detection` item when the detector stops a rake."""
    force: deque = field(default_factory=lambda: deque(maxlen=1000))    # (sample_ns, f_xy, rake_id): 16 s at 62.5 Hz
    z: deque = field(default_factory=lambda: deque(maxlen=200))         # (stamp_ns, z, rake_id)
    threshold: float | None = None
    pending: list = field(default_factory=list)                        # stops not yet cut: (rake_id, stamp_ns, z)

    def body(self, rake_id, stop_ns: int, stop_z, max_bytes: int) -> dict:
        lo = stop_ns - int(DETECTION_SPAN_S * NS)
        f = [(t, v) for t, v, r in self.force if r == rake_id and lo <= t <= stop_ns]
        z = [((t - stop_ns) / NS, v) for t, v, r in self.z if r == rake_id and lo <= t < stop_ns]
        if stop_z is not None:
            z.append((0.0, stop_z))
        bins = DETECTION_BINS
        while True:
            dt = DETECTION_SPAN_S / bins
            peaks: dict[int, float] = {}
            for t, v in f:      # the max per bin: a spike the detector saw stays visible
                i = min(bins - 1, int((t - lo) / NS / dt))
                peaks[i] = max(peaks.get(i, v), v)
            first = min(peaks, default=0)
            body = {"rake_id": rake_id, "f_t0_s": _r(-DETECTION_SPAN_S + (first + 0.5) * dt), "f_dt_s": _r(dt),
                    "f": [_r(peaks.get(i), 2) for i in range(first, max(peaks, default=-1) + 1)],
                    "z_t": [_r(t, 2) for t, _ in z[-40:]], "z": [_r(v, 2) for _, v in z[-40:]],
                    "threshold": _r(self.threshold), "stop_z": _r(stop_z), "stop_t_s": 0.0}
            if len(json.dumps(body)) <= max_bytes or bins <= 10:
                return body
            bins //= 2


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
        self._trace = DetectionTrace()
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
            self._trace.force.append((msg.sample_ns, msg.f_xy, msg.rake_id))
        elif isinstance(msg, DetectorStatus):
            if msg.last_z is not None and msg.rake_id is not None:
                self._trace.z.append((msg.header.stamp_ns, msg.last_z, msg.rake_id))
            self._latest("detector_status", "", 3, msg, {"armed": msg.armed, "reason": msg.reason[:60],
                                                         "rake_id": msg.rake_id, "trained": msg.trained,
                                                         "last_z": _r(msg.last_z), "refits": msg.refits})
        elif isinstance(msg, JammingAlarm):
            self._trace.threshold = msg.threshold
            self._event("alarm", 0, msg, {"rake_id": msg.rake_id, "x": _r(msg.x), "y": _r(msg.y), "z": _r(msg.z_score), "score": _r(msg.score),
                                          "f_xy": _r(msg.f_xy), "threshold": _r(msg.threshold),
                                          "trigger_seq": msg.trigger_seq})
        elif isinstance(msg, StopCommand):
            self._event("stop", 0, msg, {"reason": msg.reason[:80], "rake_id": msg.rake_id, "z": _r(msg.z)})
            self._trace.pending.append((msg.rake_id, msg.header.stamp_ns, msg.z))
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
            self._trace.threshold = msg.threshold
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
        for rake_id, stop_ns, z in self._trace.pending[-1:]:      # the last stopped rake of the window
            items.append(SummaryItem(kind="detection", priority=1, rover_ns=stop_ns,
                                     body=self._trace.body(rake_id, stop_ns, z, self.budget_bytes // 4)))
        self._trace.pending.clear()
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
