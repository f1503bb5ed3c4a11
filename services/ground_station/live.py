"""The live ground page's data model (pure: no zenoh, no sockets, no wall clock of its own).

Fed with what the ground segment received (DownlinkSummary copies in delivery order, each with its
earth-received time) and ticked with the ground's time; it keeps what the page shows:
  datums       every summary item flattened, with its two times: the rover stamp (`rover_ns`, the
               rover's clock: sim time in the sim profile) and the earth-received time (`ert_ns`,
               ground wall clock); the page filters and plots on either
  latest       the latest value of every summarised key (registry key, e.g. rover/health/explorer),
               with its staleness rule: a key with a registry rate is stale when the rover wall time it
               speaks for is older than max(1/rate, summary window) + the link's light delay + GRACE_S
  alarms       jamming alarms, arm faults (fail-safe rake ends), process faults, detector disarmed,
               services not ready, services down (summaries still arrive but without their heartbeat
               past its staleness limit), link outages (no summary for two windows + GRACE_S); each with a severity, active or cleared, and
               acknowledged by the operator (`ack`: the caller records it durably)
  commands     rake, stop and exploration commands with their outcome, both times of each
  gaps         after a link outage: the latest values before it and what changed since
  map, detection  the newest presence map and detection trace of the last stopped rake
Times are ints in ns; every method that depends on time takes `now_ns` (tests drive it).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from shared import topics as T
from shared.messages import DownlinkSummary, SummaryItem

NS = 1_000_000_000
GRACE_S = 1.0                   # summariser tick (0.5 s) + delivery jitter on top of the expected period
CRITICAL, WARNING, INFO = "critical", "warning", "info"

# summary item kind -> registry topic name (generic digests are named after their topic)
KIND_TOPIC = {"alarm": "alarm", "stop": "stop", "rake_result": "rake_result", "rake_cmd": "rake_cmd",
              "calibration": "calibration", "map": "map", "health": "heartbeat",
              "supervisor": "supervisor_status", "force_stats": "wrench", "detection": "alarm"}


def item_key(item: SummaryItem) -> str:
    """The registry key an item speaks for (a fault is a rake result or a supervisor's process)."""
    if item.kind == "fault":
        return T.topic("supervisor_status" if "process" in item.body else "rake_result").key()
    if item.kind == "detection":
        return "rover/detector/alarm#trace"
    name = KIND_TOPIC.get(item.kind, item.kind)
    if name not in T.TOPICS:
        return f"rover/?/{item.kind}"
    t = T.topic(name)
    return t.key(service=item.body.get("service", "?")) if t.placeholders else t.key()


def describe(item: SummaryItem) -> str:
    """One line a person reads in the latest-value table."""
    b, k = item.body, item.kind
    if k == "force_stats":
        return f"f_xy mean {b.get('mean')} N, max {b.get('max')} N, sd {b.get('sd')} N (n={b.get('n')})"
    if k == "health":
        return f"{'ready' if b.get('ready') else 'NOT READY'}, up {b.get('uptime_s')} s {b.get('detail', '')}".strip()
    if k == "map":
        return (f"{b.get('nx')}x{b.get('ny')} cells, slides {b.get('slides_done')}/{b.get('slides_budget')}, "
                f"{b.get('observations')} observations, {len(b.get('outlines') or [])} outline(s)")
    if k == "supervisor":
        procs = b.get("processes") or []
        bad = [p[0] for p in procs if p[1] != "running"]
        return f"{b.get('profile')}: {len(procs)} processes" + (f", not running: {', '.join(bad)}" if bad else ", all running")
    if k == "detection":
        return f"rake {b.get('rake_id')}: {len(b.get('f') or [])} force / {len(b.get('z') or [])} z points"
    text = ", ".join(f"{key}={val}" for key, val in b.items() if not isinstance(val, (list, dict)))
    return text[:160]


@dataclass
class Alarm:
    id: int
    condition: str          # "event:<n>" for momentary alarms, else the condition it tracks
    severity: str
    kind: str
    text: str
    rover_ns: int | None
    ert_ns: int
    active: bool = True
    cleared_ert_ns: int | None = None
    acked_by: str = ""
    acked_ert_ns: int | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class LiveModel:
    light_delay_s: float = 0.0
    max_datums: int = 5000
    datums: deque = field(default_factory=deque)
    latest: dict = field(default_factory=dict)
    alarms: list = field(default_factory=list)
    commands: dict = field(default_factory=dict)
    gaps: list = field(default_factory=list)
    map: dict | None = None
    detection: dict | None = None
    received: int = 0
    last_ert_ns: int | None = None
    window_s: float = 10.0           # the summaries' window (rover clock), learnt from what arrives
    link_down: bool = False
    version: int = 0                 # bumped on every change the page should see
    _next_datum: int = 1
    _next_alarm: int = 1
    _active: dict = field(default_factory=dict)     # condition -> Alarm

    # --- intake -------------------------------------------------------------------------------------
    def on_summary(self, s: DownlinkSummary, ert_ns: int) -> None:
        if s.window_end_ns > s.window_start_ns:
            self.window_s = (s.window_end_ns - s.window_start_ns) / NS
        if self.link_down:
            self._link_restored(ert_ns)
        self.received += 1
        self.last_ert_ns = ert_ns
        for item in s.items:
            self._on_item(item, s, ert_ns)
        self.version += 1

    def _on_item(self, item: SummaryItem, s: DownlinkSummary, ert_ns: int) -> None:
        key = item_key(item)
        datum = {"id": self._next_datum, "key": key, "kind": item.kind, "rover_ns": item.rover_ns,
                 "ert_ns": ert_ns, "seq": s.summary_seq, "body": item.body}
        self._next_datum += 1
        if item.kind not in ("map", "detection"):      # the big ones: only the newest is kept below
            self.datums.append(datum)
            while len(self.datums) > self.max_datums:
                self.datums.popleft()
        topic = T.topic_for_key(key)
        rate = topic.rate_hz if topic else None
        stale_after = None if not rate else max(1.0 / rate, self.window_s) + self.light_delay_s + GRACE_S
        self.latest[key] = {"key": key, "kind": item.kind, "text": describe(item), "rover_ns": item.rover_ns,
                            "ert_ns": ert_ns, "rover_wall_ns": s.header.wall_ns, "stale_after_s": stale_after}
        b, k = item.body, item.kind
        if k == "map":
            self.map = {**b, "rover_ns": item.rover_ns, "ert_ns": ert_ns}
        elif k == "detection":
            self.detection = {**b, "rover_ns": item.rover_ns, "ert_ns": ert_ns}
        elif k == "alarm":
            self._raise(f"event:{datum['id']}", WARNING, "jamming alarm",
                        f"rake {b.get('rake_id')}: z {b.get('z')} over threshold {b.get('threshold')} "
                        f"at ({b.get('x')}, {b.get('y')}), f_xy {b.get('f_xy')} N", item.rover_ns, ert_ns, momentary=True)
        elif k == "fault" and "process" in b:
            self._raise(f"event:{datum['id']}", CRITICAL, "process fault",
                        f"{b.get('process')} {b.get('state')} after {b.get('restarts')} restart(s): {b.get('reason')}",
                        item.rover_ns, ert_ns, momentary=True)
        elif k == "fault":
            self._raise(f"event:{datum['id']}", CRITICAL, "arm fault",
                        f"rake {b.get('rake_id')} ended {b.get('outcome')}: {b.get('reason')}", item.rover_ns, ert_ns,
                        momentary=True)
        elif k == "health":
            svc = b.get("service", "?")
            self._clear(f"down:{svc}", ert_ns)
            if svc == "jamming_detector":
                self._condition("disarmed", not b.get("ready"), WARNING, "detector disarmed",
                                f"the jamming detector is not armed: {b.get('detail', '')}", item.rover_ns, ert_ns)
            else:
                self._condition(f"notready:{svc}", not b.get("ready"), WARNING, "service not ready",
                                f"{svc} reports not ready: {b.get('detail', '')}", item.rover_ns, ert_ns)
        if k in ("rake_cmd", "rake_result", "fault", "stop", "explore_cmd", "explore_status"):
            self._command(k, b, item.rover_ns, ert_ns)

    # --- command history ----------------------------------------------------------------------------
    def _command(self, k: str, b: dict, rover_ns: int, ert_ns: int) -> None:
        def entry(cid, kind, detail=""):
            e = self.commands.get(cid)
            if e is None:
                e = self.commands[cid] = {"id": cid, "kind": kind, "detail": detail, "rover_ns": None, "ert_ns": None,
                                          "outcome": "", "outcome_rover_ns": None, "outcome_ert_ns": None}
            return e

        def outcome(e, text):
            e.update(outcome=text, outcome_rover_ns=rover_ns, outcome_ert_ns=ert_ns)

        if k == "rake_cmd":
            e = entry(f"rake:{b.get('rake_id')}", "rake")
            e.update(detail=f"rake {b.get('rake_id')}: {b.get('kind')} {b.get('start')} -> {b.get('goal')}, mv {b.get('mv')}",
                     rover_ns=rover_ns, ert_ns=ert_ns)
        elif k in ("rake_result", "fault") and "process" not in b:
            e = entry(f"rake:{b.get('rake_id')}", "rake", f"rake {b.get('rake_id')} (command not received)")
            outcome(e, f"{b.get('outcome')}" + (f": {b['reason']}" if b.get("reason") else ""))
            stop = self.commands.get(f"stop:{b.get('rake_id')}")
            if stop is not None:
                outcome(stop, f"arm halted: {b.get('outcome')}")
        elif k == "stop":
            e = entry(f"stop:{b.get('rake_id')}", "stop")
            e.update(detail=f"stop rake {b.get('rake_id')}: {b.get('reason')} (z {b.get('z')})",
                     rover_ns=rover_ns, ert_ns=ert_ns)
            if not e["outcome"]:
                e["outcome"] = "sent (awaiting the rake result)"
        elif k == "explore_cmd":
            e = entry(f"explore:{b.get('explore_id')}", "explore")
            e.update(detail=f"explore {b.get('explore_id')}: {b.get('slides')} slides in {b.get('bounds')}",
                     rover_ns=rover_ns, ert_ns=ert_ns)
        elif k == "explore_status":
            e = entry(f"explore:{b.get('explore_id')}", "explore", f"explore {b.get('explore_id')} (command not received)")
            outcome(e, f"{b.get('state')}: slide {b.get('slides_done')}/{b.get('slides_budget')}, "
                       f"{b.get('alarms')} alarm(s)" + (f", {b['reason']}" if b.get("reason") else ""))
        while len(self.commands) > 300:
            del self.commands[next(iter(self.commands))]

    # --- alarms -------------------------------------------------------------------------------------
    def _raise(self, condition, severity, kind, text, rover_ns, ert_ns, momentary=False) -> Alarm:
        a = Alarm(self._next_alarm, condition, severity, kind, text, rover_ns, ert_ns, active=not momentary)
        self._next_alarm += 1
        self.version += 1
        self.alarms.append(a)
        if not momentary:
            self._active[condition] = a
        # keep every unacknowledged one; drop the oldest acknowledged and cleared ones beyond 300
        while len(self.alarms) > 300:
            old = next((x for x in self.alarms if x.acked_by and not x.active), None)
            if old is None:
                break
            self.alarms.remove(old)
        return a

    def _clear(self, condition: str, ert_ns: int) -> None:
        a = self._active.pop(condition, None)
        if a is not None:
            a.active, a.cleared_ert_ns = False, ert_ns
            self.version += 1

    def _condition(self, condition, on, severity, kind, text, rover_ns, ert_ns) -> None:
        if on and condition not in self._active:
            self._raise(condition, severity, kind, text, rover_ns, ert_ns)
        elif not on:
            self._clear(condition, ert_ns)

    def ack(self, alarm_id: int, operator: str, now_ns: int) -> dict | None:
        """Acknowledge one alarm; returns the record to store (None: unknown id or already acknowledged)."""
        a = next((x for x in self.alarms if x.id == alarm_id), None)
        if a is None or a.acked_by:
            return None
        a.acked_by, a.acked_ert_ns = operator or "operator", now_ns
        self.version += 1
        rec = {"alarm_id": a.id, "severity": a.severity, "kind": a.kind, "text": a.text, "operator": a.acked_by,
               "acked_wall_ns": now_ns, "alarm_ert_ns": a.ert_ns, "alarm_rover_ns": a.rover_ns}
        return rec

    # --- time ---------------------------------------------------------------------------------------
    def outage_after_s(self) -> float:
        """No summary for this long (ground time) = the link is out: two windows and the grace."""
        return 2 * self.window_s + GRACE_S

    def is_stale(self, key: str, now_ns: int) -> bool:
        row = self.latest.get(key)
        if row is None or row["stale_after_s"] is None:
            return False
        return (now_ns - row["rover_wall_ns"]) / NS > row["stale_after_s"]

    def tick(self, now_ns: int) -> None:
        """Time-driven conditions: a link outage; a service whose heartbeat went stale (link up)."""
        if self.last_ert_ns is not None and not self.link_down \
                and (now_ns - self.last_ert_ns) / NS > self.outage_after_s():
            self.link_down = True
            self.gaps.append({"start_ert_ns": self.last_ert_ns, "end_ert_ns": None,
                              "before": {k: r["text"] for k, r in self.latest.items()}, "events": 0})
            del self.gaps[:-10]
            self._raise("link", WARNING, "link outage",
                        f"no summary for {self.outage_after_s():.1f} s (window {self.window_s:.1f} s, "
                        f"light delay {self.light_delay_s:.1f} s)", None, now_ns)
        if not self.link_down:
            for key, row in self.latest.items():
                if row["kind"] != "health":
                    continue
                svc = key.rsplit("/", 1)[-1]
                # down = summaries kept coming after its heartbeat was due, without one (a quiet link
                # is a link outage, not every service down)
                due_ns = row["rover_wall_ns"] + int(row["stale_after_s"] * NS)
                if self.last_ert_ns > due_ns and self.is_stale(key, now_ns) and f"down:{svc}" not in self._active:
                    self._raise(f"down:{svc}", CRITICAL, "service down",
                                f"no heartbeat of {svc} for {row['stale_after_s']:.1f} s", row["rover_ns"], now_ns)

    def _link_restored(self, ert_ns: int) -> None:
        self.link_down = False
        self._clear("link", ert_ns)
        if self.gaps:
            self.gaps[-1]["end_ert_ns"] = ert_ns

    # --- what the page gets -------------------------------------------------------------------------
    def gap_view(self) -> list[dict]:
        """Per outage: every key whose latest value differs from before it (or is new)."""
        out = []
        for g in self.gaps:
            changed = [{"key": k, "before": g["before"].get(k, "(none)"), "after": r["text"],
                        "rover_ns": r["rover_ns"], "ert_ns": r["ert_ns"]}
                       for k, r in sorted(self.latest.items()) if g["before"].get(k) != r["text"]
                       and (g["end_ert_ns"] is not None and r["ert_ns"] >= g["end_ert_ns"])]
            out.append({"start_ert_ns": g["start_ert_ns"], "end_ert_ns": g["end_ert_ns"], "changed": changed})
        return out

    def state(self, now_ns: int, since_datum: int = 0) -> dict:
        """Everything the page needs (datums only after `since_datum`), JSON-ready."""
        return {
            "now_ns": now_ns, "version": self.version, "light_delay_s": self.light_delay_s,
            "window_s": self.window_s, "received": self.received, "last_ert_ns": self.last_ert_ns,
            "link_down": self.link_down, "outage_after_s": self.outage_after_s(),
            "datums": [d for d in self.datums if d["id"] > since_datum],
            "last_datum": self._next_datum - 1,
            "latest": sorted(self.latest.values(), key=lambda r: r["key"]),
            "alarms": [a.as_dict() for a in self.alarms],
            "commands": list(self.commands.values()),
            "gaps": self.gap_view(),
            "map": self.map, "detection": self.detection,
        }
