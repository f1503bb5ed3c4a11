"""The one registry of Zenoh keys: every key, its message type, rate, QoS and bookkeeping.

Publishers, subscribers, the logger, the summariser, health checks and tests all read this table;
no key string is written anywhere else. Keys are rooted per segment:
  rover/...   onboard network (what the rover's services speak)
  ground/...  ground segment network (behind the space link)
  sim/...     simulator ground truth: onboard services must never subscribe to these
A key may hold `{placeholder}` parts (e.g. the service of a heartbeat); `Topic.key(**parts)` fills
them and `Topic.pattern` is the wildcard expression that subscribes to all of them.

QoS by purpose (the classes below; health also has liveliness tokens and a heartbeat deadline):
  never lost, latency matters (stop, commands, results, alarms): BLOCK, real-time/interactive, express
  never lost, volume (force samples, probe state, summaries): BLOCK, data priority
  latest value is enough (status, map previews): DROP
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from shared import messages as m

Segment = Literal["rover", "ground", "sim"]
Priority = Literal["real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background"]
Congestion = Literal["block", "drop"]


@dataclass(frozen=True)
class QoS:
    priority: Priority = "data"
    congestion: Congestion = "block"
    express: bool = False


CRITICAL = QoS("real_time", "block", True)
COMMAND = QoS("interactive_high", "block", True)
STREAM = QoS("data", "block", False)
LATEST = QoS("data_low", "drop", False)
HEALTH = QoS("interactive_low", "block", False)


@dataclass(frozen=True)
class Topic:
    name: str                       # symbolic name used in code and CLIs
    key_template: str
    type: type[m.Message]
    qos: QoS
    rate_hz: float | None           # expected rate (None = event driven)
    logged: bool                    # the MCAP logger records it
    summarised: bool                # the summariser digests it for the downlink
    description: str
    # The roles (ROLES below) allowed to put on this key; the routers' access control is generated
    # from it (shared/acl.py). A templated key lets each listed role put only its own instance (the
    # placeholder filled with its role name); EVERY_ROLE means every role of the key's segment.
    publishers: tuple[str, ...] = ()

    @property
    def segment(self) -> Segment:
        return self.key_template.split("/", 1)[0]  # type: ignore[return-value]

    @property
    def placeholders(self) -> tuple[str, ...]:
        return tuple(re.findall(r"{(\w+)}", self.key_template))

    @property
    def pattern(self) -> str:
        """Key expression matching every instance of this topic."""
        return re.sub(r"{\w+}", "*", self.key_template)

    def key(self, **parts: str) -> str:
        missing = set(self.placeholders) - parts.keys()
        if missing:
            raise KeyError(f"topic {self.name} needs {sorted(missing)}")
        return self.key_template.format(**parts)

    def matches(self, key: str) -> bool:
        return key_matches(self.pattern, key)


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for the subset we use: `*` one chunk, `**` any chunks."""
    p_chunks, k_chunks = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p_chunks):
            return j == len(k_chunks)
        if p_chunks[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k_chunks) + 1))
        if j == len(k_chunks):
            return False
        return (p_chunks[i] == "*" or p_chunks[i] == k_chunks[j]) and rec(i + 1, j + 1)

    return rec(0, 0)


# Who may speak: one identity (Zenoh username, credential file) per role, and the routers it connects
# to. Services are roles under their registry name; `operator` is every human-facing tool (CLI, demo
# harness, tests driving a graph); `supervisor` is `grains up`. The routers' access control is
# generated from these and from each topic's `publishers` (shared/acl.py).
ROLES: dict[str, tuple[Segment, ...]] = {
    "sim": ("rover",),
    "ft_reader": ("rover",),
    "arm_driver": ("rover",),
    "jamming_detector": ("rover",),
    "explorer": ("rover",),
    "logger": ("rover",),
    "summariser": ("rover",),
    "space_link": ("rover", "ground"),      # the only role that carries data between the segments
    "ground_station": ("ground",),
    "operator": ("rover", "ground"),
    "supervisor": ("rover", "ground"),
}
EVERY_ROLE = ("*",)


_TOPICS: list[Topic] = [
    # time and flow control (sim profile)
    Topic("clock", "rover/clock", m.ClockTick, STREAM, 20.0, True, False,
          "simulator clock; every service follows it in the sim profile",
          publishers=("sim",)),
    Topic("flow_ack", "rover/flow/{consumer}", m.FlowAck, STREAM, 20.0, False, False,
          "consumer progress on a stream: back-pressure for a faster-than-real-time sim; the arm "
          "driver's dead-man reads the detector's (samples it has not scored)",
          publishers=("ft_reader", "arm_driver", "jamming_detector", "logger")),
    # sensing and the arm
    Topic("wrench", "rover/ft/wrench", m.WrenchSample, STREAM, 62.5, True, True,
          "tared 6-axis F/T samples from ft_reader: 62.5 Hz while the probe moves (a rake, its tare "
          "dwell, 1 s after it), 6.25 Hz at rest (ft_reader's FT_CONFIG rest divisor, docs/graph.md)",
          publishers=("ft_reader",)),
    Topic("probe_state", "rover/arm/state", m.ProbeState, STREAM, 50.0, True, False,
          "tool pose and raking state: the controller state at most every 20 ms, plus every transition",
          publishers=("arm_driver",)),
    Topic("rake_cmd", "rover/arm/cmd/rake", m.RakeCommand, COMMAND, None, True, True,
          "rake commands to the arm driver",
          publishers=("explorer", "operator")),
    Topic("stop", "rover/arm/cmd/stop", m.StopCommand, CRITICAL, None, True, True,
          "stop key: the arm halts within one control tick",
          publishers=("jamming_detector", "explorer", "operator", "supervisor")),
    Topic("rake_result", "rover/arm/result", m.RakeResult, COMMAND, None, True, True,
          "outcome of every rake command",
          publishers=("arm_driver",)),
    # arm controller link (RTDE-like; the sim stands in for the controller): arm_driver <-> controller
    Topic("arm_hw_cmd", "rover/hw/arm/cmd", m.ArmHwCommand, CRITICAL, None, False, False,
          "motion commands and halts to the arm controller (only arm_driver sends them)",
          publishers=("arm_driver",)),
    Topic("arm_hw_state", "rover/hw/arm/state", m.ArmHwState, QoS("data_high", "block", False), 50.0,
          False, False, "tool pose and controller mode every 10th 500 Hz control tick while moving, 5 Hz at "
          "rest, at once on a halt or mode change (only arm_driver reads it)",
          publishers=("sim",)),
    # detection
    Topic("alarm", "rover/detector/alarm", m.JammingAlarm, COMMAND, None, True, True,
          "granular jamming alarm (after the stop key)",
          publishers=("jamming_detector",)),
    Topic("detector_status", "rover/detector/status", m.DetectorStatus, LATEST, None, True, True,
          "detector armed/trained state per refit (event driven: rake start and end, refits, uploads)",
          publishers=("jamming_detector",)),
    Topic("calibration", "rover/detector/calibration", m.CalibrationInfo, COMMAND, None, True, True,
          "the calibration the detector loaded",
          publishers=("jamming_detector",)),
    Topic("calibration_cmd", "rover/detector/cmd/calibration", m.CalibrationUpload, COMMAND, None, True, False,
          "calibration uploads to the detector (validated, saved, installed; outcome in detector_status)",
          publishers=("operator",)),
    Topic("detector_rake", "rover/detector/rake", m.DetectorRake, STREAM, None, True, False,
          "per rake: the detector's config, first/last sample fed, its stop (exact offline replay)",
          publishers=("jamming_detector",)),
    Topic("detector_refit", "rover/detector/refit", m.DetectorRefit, STREAM, None, True, False,
          "per refit: window end and install samples, fitted hyperparameters (exact offline replay)",
          publishers=("jamming_detector",)),
    # exploration
    Topic("observation", "rover/explorer/observation", m.ExplorationObservation, STREAM, None, True, False,
          "presence observations (0 / 7) fed to the map",
          publishers=("explorer",)),
    Topic("map", "rover/explorer/map", m.MapSummary, COMMAND, None, True, True,
          "presence map mean/variance and outlines after each slide",
          publishers=("explorer",)),
    Topic("explore_cmd", "rover/explorer/cmd", m.ExploreCommand, COMMAND, None, True, True,
          "exploration requests to the explorer",
          publishers=("operator",)),
    Topic("explore_status", "rover/explorer/status", m.ExploreStatus, COMMAND, None, True, True,
          "exploration progress, end and fail-safe stops (with the reason)",
          publishers=("explorer",)),
    # health
    Topic("heartbeat", "rover/health/{service}", m.Heartbeat, HEALTH, 2.0, True, True,
          "per-service heartbeat; watchdogs and `grains status` read it",
          publishers=EVERY_ROLE),
    Topic("supervisor_status", "rover/supervisor/status", m.SupervisorStatus, LATEST, 1.0, True, True,
          "process table of the supervisor (also answered as a query)",
          publishers=("supervisor",)),
    # downlink and ground
    Topic("downlink", "rover/downlink/summary", m.DownlinkSummary, STREAM, None, True, False,
          "summaries queued for the space link",
          publishers=("summariser",)),
    Topic("downlink_intake_ack", "rover/downlink/intake_ack", m.LinkAck, STREAM, None, False, False,
          "space link -> summariser: this summary_seq is in the persistent queue (stop re-offering it)",
          publishers=("space_link",)),
    Topic("link_ack_rover", "rover/downlink/ack", m.LinkAck, STREAM, None, False, False,
          "ground acknowledgements delivered back to the rover side of the link",
          publishers=("space_link",)),
    Topic("ground_summary", "ground/downlink/summary", m.DownlinkSummary, STREAM, None, False, False,
          "summaries as they arrive on the ground",
          publishers=("space_link",)),
    Topic("ground_ack", "ground/downlink/ack", m.LinkAck, STREAM, None, False, False,
          "ground station acknowledgements, carried back by the link",
          publishers=("ground_station",)),
    Topic("ground_heartbeat", "ground/health/{service}", m.Heartbeat, HEALTH, 2.0, False, False,
          "ground segment heartbeats",
          publishers=EVERY_ROLE),
    # benchmarks (never logged)
    Topic("bench_ping", "rover/bench/ping", m.WrenchSample, STREAM, None, False, False,
          "bus benchmark: ping",
          publishers=("operator",)),
    Topic("bench_pong", "rover/bench/pong", m.WrenchSample, STREAM, None, False, False,
          "bus benchmark: pong",
          publishers=("operator",)),
    # simulator ground truth
    Topic("truth", "sim/truth/probe", m.TruthSample, STREAM, 62.5, True, False,
          "gap to the nearest object and contact flag (ground truth)",
          publishers=("sim",)),
    Topic("scene", "sim/truth/scene", m.SceneTruth, COMMAND, None, True, False,
          "buried objects of the running scene (ground truth)",
          publishers=("sim",)),
    Topic("sim_world", "sim/control/world", m.SimWorldCommand, COMMAND, None, True, False,
          "harness -> sim: load another scene/material (the arm must be idle)",
          publishers=("operator",)),
    Topic("sim_fault", "sim/control/fault", m.SimFaultCommand, COMMAND, None, True, False,
          "fault-injection harness -> sim: misbehaving simulated hardware (a frozen sensor)",
          publishers=("operator",)),
]

TOPICS: dict[str, Topic] = {t.name: t for t in _TOPICS}
# The only services allowed to subscribe to sim/... keys (enforced by shared/bus.py for every bus a
# service opens through run_service): the simulator itself and the flight recorder, which records
# ground truth next to the rover's data in the sim profile. Onboard services must decide from what
# a rover could measure.
GROUND_TRUTH_READERS = frozenset({"sim", "logger"})


def may_match_ground_truth(pattern: str) -> bool:
    """True if a key expression could match a sim/... key."""
    return pattern.split("/", 1)[0] in ("sim", "*", "**")


LIVELINESS_PREFIX = "rover/alive"   # liveliness tokens: rover/alive/<service>
GROUND_LIVELINESS_PREFIX = "ground/alive"


def router_segment(topic_segment: Segment) -> Segment:
    """The router a key travels on: sim/... keys are on the rover router (the sim is a rover client)."""
    return "ground" if topic_segment == "ground" else "rover"


def put_keys(role: str, segment: Segment) -> list[str]:
    """The key expressions `role` may put on the `segment` router (deny everything else)."""
    if segment not in ROLES.get(role, ()):
        return []
    keys = []
    for t in _TOPICS:
        if router_segment(t.segment) != segment:
            continue
        if t.publishers == EVERY_ROLE or role in t.publishers:
            keys.append(t.key(**{p: role for p in t.placeholders}))
    return keys


def topic(name: str) -> Topic:
    try:
        return TOPICS[name]
    except KeyError:
        raise KeyError(f"unknown topic {name!r}; known: {sorted(TOPICS)}") from None


def topic_for_key(key: str) -> Topic | None:
    for t in _TOPICS:
        if t.matches(key):
            return t
    return None


def liveliness_key(service: str, segment: Segment = "rover") -> str:
    prefix = GROUND_LIVELINESS_PREFIX if segment == "ground" else LIVELINESS_PREFIX
    return f"{prefix}/{service}"


def session_liveliness_key(role: str, segment: Segment = "rover") -> str:
    """The token of a session that is not a service (supervisor, tools): <prefix>/<role>/<pid>, one
    chunk deeper than a service's, so service tables (<prefix>/*) never list it."""
    import os
    return f"{liveliness_key(role, segment)}/{os.getpid()}"


def logged_topics(segment: Segment | None = None) -> list[Topic]:
    return [t for t in _TOPICS if t.logged and (segment is None or t.segment in (segment, "sim"))]


def summarised_topics() -> list[Topic]:
    return [t for t in _TOPICS if t.summarised]
