"""Every message of the GRAINS system, as pydantic v2 models sharing one envelope.

The wire format is JSON (pydantic `model_dump_json`): ~2 us to encode a small message, far below
one Zenoh hop, readable by Foxglove and by humans with `grains topic echo`. Each model declares a
schema name and version; the header carries them, so a receiver rejects a payload of the wrong
type or of an incompatible version instead of misreading it (see shared/bus.py).

Units: SI (m, s, N, N m), timestamps in integer nanoseconds. `stamp_ns` is the sender's clock:
monotonic wall time on the rover, the simulator's clock in the sim profile (shared/clock.py);
`wall_ns` is always the sender's UNIX wall time, for humans and the ground.
"""
from __future__ import annotations

from enum import Enum
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


# Every model on the wire. NaN and infinities travel as the JSON strings "NaN", "Infinity" (valid
# JSON, read back as floats): pydantic's default writes null, which every receiver then rejected, so
# e.g. an alarm with an unknown probe position (NaN) never arrived anywhere (found by the fuzz suite).
WIRE_CONFIG = ConfigDict(extra="forbid", ser_json_inf_nan="strings")


class Header(BaseModel):
    """The envelope of every message."""
    model_config = WIRE_CONFIG

    schema_name: str = ""          # e.g. "grains.WrenchSample"
    schema_version: int = 0
    stamp_ns: int = 0              # sender's clock (sim clock in the sim profile)
    wall_ns: int = 0               # sender's UNIX time
    seq: int = 0                   # per (publisher, key), starts at 1
    source: str = ""               # service name of the sender
    valid: bool = True             # False: the sender knows this value is not trustworthy


class Message(BaseModel):
    """Base of every payload. Subclasses set SCHEMA and VERSION."""
    model_config = WIRE_CONFIG

    SCHEMA: ClassVar[str] = "grains.Message"
    VERSION: ClassVar[int] = 1

    header: Header = Field(default_factory=Header)

    @model_validator(mode="after")
    def _schema_matches(self):
        h = self.header
        # An unstamped header (built locally, not yet published) is accepted; a stamped one must match.
        if h.schema_name and (h.schema_name != self.SCHEMA or h.schema_version != self.VERSION):
            raise ValueError(
                f"schema mismatch: payload says {h.schema_name}/{h.schema_version}, "
                f"expected {self.SCHEMA}/{self.VERSION}")
        return self


Vec2 = tuple[float, float]


# --- time -------------------------------------------------------------------------------------
class ClockTick(Message):
    """The simulator's clock (sim profile only), like ROS /clock."""
    SCHEMA: ClassVar[str] = "grains.ClockTick"
    sim_time_ns: int
    speed: float = 1.0              # requested real-time factor; 0 = as fast as consumers allow


class FlowAck(Message):
    """A consumer's progress on a stream, so a faster-than-real-time sim can apply back-pressure."""
    SCHEMA: ClassVar[str] = "grains.FlowAck"
    consumer: str
    stream: str                     # registry topic name, e.g. "wrench"
    last_seq: int
    # Holding its acks on purpose and alive (the detector while the fit it needs is in flight): it
    # moves on without more samples, so a flow gate must not release it for standing still.
    busy: bool = False


# --- sensing ------------------------------------------------------------------------------------
class WrenchSample(Message):
    """One 6-axis F/T sample in the probe frame (x-y horizontal), tared at rake start."""
    SCHEMA: ClassVar[str] = "grains.WrenchSample"
    fx: float
    fy: float
    fz: float
    tx: float
    ty: float
    tz: float
    f_xy: float                     # |(fx, fy)|: the drag force the detector watches
    sample_ns: int                  # when the sensor took it (sensor clock mapped to the bus clock)
    sensor_seq: int                 # the sensor's own counter (gaps = lost frames)
    tared: bool = False
    rake_id: int | None = None


class RakeState(str, Enum):
    IDLE = "idle"
    PENETRATING = "penetrating"
    RAKING = "raking"
    STOPPED = "stopped"             # halted by a stop or a fail-safe
    RETRACTING = "retracting"
    FAULT = "fault"


class ProbeState(Message):
    """Tool pose and motion, at the arm controller rate."""
    SCHEMA: ClassVar[str] = "grains.ProbeState"
    x: float
    y: float
    z: float                        # tool tip height relative to the bed surface (negative = buried)
    vx: float = 0.0
    vy: float = 0.0
    state: RakeState = RakeState.IDLE
    rake_id: int | None = None
    progress: float = 0.0           # 0..1 along the commanded path
    path_s_m: float = 0.0           # arc length travelled in this rake


# --- commands -------------------------------------------------------------------------------------
class RakeCommand(Message):
    SCHEMA: ClassVar[str] = "grains.RakeCommand"
    rake_id: int
    start: Vec2
    goal: Vec2
    kind: Literal["spiral", "linear"] = "spiral"
    cr: float = 0.02
    av: float = 0.01
    mv: float = 0.2
    depth: float = 0.04             # m below the surface
    requester: str = ""
    # "calibration": a rake in the object-free sample container, accepted without an armed
    # detector (there is nothing to hit, and the detector cannot be armed before it is calibrated),
    # but only inside the arm driver's configured calibration area; force cap and stale-force
    # fail-safes still apply.
    purpose: Literal["survey", "calibration"] = "survey"


class RakeOutcome(str, Enum):
    REACHED_GOAL = "reached_goal"
    STOPPED_BY_DETECTOR = "stopped_by_detector"
    STOPPED_BY_OPERATOR = "stopped_by_operator"
    STALE_FORCE = "stale_force"                 # fail-safe: no fresh force samples
    DETECTOR_DEADMAN = "detector_deadman"       # fail-safe: detector heartbeat missing
    DETECTOR_NOT_ARMED = "detector_not_armed"   # refused: no calibration loaded
    PENETRATION_FAILED = "penetration_failed"
    REFUSED = "refused"                         # invalid command
    FORCE_LIMIT = "force_limit"                 # hard safety cap exceeded
    BUSY = "busy"
    CONTROLLER_FAULT = "controller_fault"       # the arm controller faulted or did not finish the path


class RakeResult(Message):
    SCHEMA: ClassVar[str] = "grains.RakeResult"
    rake_id: int
    outcome: RakeOutcome
    reason: str = ""
    start: Vec2 | None = None
    stop_xy: Vec2 | None = None
    path_s_m: float = 0.0
    duration_s: float = 0.0
    halt_latency_ns: int | None = None  # stop received -> arm halted


STOP_REASON_ALARM = "granular jamming"   # the detector's StopCommand.reason for an alarm (read back by replay and tools)


class StopCommand(Message):
    """The low-latency stop key: the arm halts within one control tick."""
    SCHEMA: ClassVar[str] = "grains.StopCommand"
    reason: str
    rake_id: int | None = None
    trigger_seq: int | None = None      # the wrench sample that triggered it
    z: float | None = None


# --- arm controller link (rover/hw/...: the driver <-> controller stream, RTDE-like) -----------------
class PathSpec(BaseModel):
    """A raking path the controller follows itself (shared.trajectory.TrajectorySpec on the wire)."""
    model_config = WIRE_CONFIG
    kind: Literal["spiral", "linear"]
    start: Vec2
    goal: Vec2
    mv: float
    cr: float = 0.02
    av: float = 0.01
    rate_hz: float = 500.0


class ArmHwCommand(Message):
    """Driver -> arm controller. `halt` is applied by the controller as soon as it arrives."""
    SCHEMA: ClassVar[str] = "grains.ArmHwCommand"
    cmd_id: int
    op: Literal["penetrate", "move_path", "halt", "retract", "servo"]
    rake_id: int | None = None
    x: float | None = None          # penetrate / servo target (bed frame, m)
    y: float | None = None
    z: float | None = None          # servo target height (m, negative = buried)
    depth_m: float | None = None    # penetrate: depth below the surface
    speed_m_s: float | None = None  # penetrate / retract vertical speed
    path: PathSpec | None = None    # move_path


class ArmHwState(Message):
    """Arm controller -> driver: every 5th 500 Hz control tick while moving (100 Hz), 10 Hz at rest, and
    at once after a halt or a mode change."""
    SCHEMA: ClassVar[str] = "grains.ArmHwState"
    tick: int                       # controller cycle counter
    t_ns: int                       # controller time (the sim clock in the sim)
    x: float
    y: float
    z: float                        # tool tip height relative to the bed surface
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    mode: Literal["idle", "penetrating", "moving", "halted", "retracting", "fault"] = "idle"
    last_cmd_id: int = 0            # the last command the controller accepted
    halt_cmd_id: int | None = None  # the halt that stopped the current motion
    progress: float = 0.0           # along the current path, 0..1
    path_s_m: float = 0.0
    fault: str = ""


# --- detection ------------------------------------------------------------------------------------
class JammingAlarm(Message):
    SCHEMA: ClassVar[str] = "grains.JammingAlarm"
    VERSION: ClassVar[int] = 2      # v2: z_score and score (v1 had an ambiguous z)
    rake_id: int | None
    x: float                        # probe position when the alarm fired
    y: float
    z_score: float                  # z of the triggering sample, (f_xy - mu) / sigma
    score: float                    # the detection statistic that crossed the threshold
    threshold: float
    f_xy: float
    mu: float
    sigma: float
    trigger_seq: int
    sample_ns: int


class CalibrationRow(BaseModel):
    model_config = WIRE_CONFIG
    mv: float
    period_prior: float
    rmse: float
    max_z: float
    n_segments: int = 0
    # the row's threshold at the calibration's rake span (None: no tail model): a rake at this MV is
    # scored at it, or higher for a longer rake
    threshold: float | None = None


class CalibrationInfo(Message):
    """The calibration the detector has loaded (published on load and on request)."""
    SCHEMA: ClassVar[str] = "grains.CalibrationInfo"
    material: str
    mv_star: float
    t_star: float
    threshold: float
    cr: float
    av: float
    fs: float
    train_window: int
    horizon: int
    rows: list[CalibrationRow] = []
    # Most revolutions of the rake the detector may skip (data-driven start transient): a rake at MV*
    # is blind for train_window + skip_cap_periods x T(rake) samples. None: a sample-count
    # calibration (skip = train_window // 4 samples).
    skip_cap_periods: float | None = None
    # Revolutions of a rake before its first scored sample with a warm-started calibration (skip +
    # first window, in the rake's own period: train_window no longer matters). None: as above.
    blind_periods: float | None = None


class DetectorStatus(Message):
    """Per-refit status of the online detector (latest value)."""
    SCHEMA: ClassVar[str] = "grains.DetectorStatus"
    armed: bool
    reason: str = ""
    rake_id: int | None = None
    trained: bool = False
    last_z: float | None = None
    period_samples: float | None = None
    refits: int = 0
    refit_ms: float | None = None
    processed_seq: int = 0
    upload: str = ""                # outcome of the latest calibration upload ("accepted: ..." / "rejected: why")


class DetectorRake(Message):
    """The live detector's record of one rake, for an exact offline replay (jamming_detector/replay.py):
    state "started" at the first wrench sample fed to the rake's detector, "ended" when it stops feeding it."""
    SCHEMA: ClassVar[str] = "grains.DetectorRake"
    rake_id: int | None
    state: Literal["started", "ended"]
    first_seq: int                  # sensor_seq of the first sample fed (its sample_ns is the time origin)
    t0_ns: int
    start_ns: int                   # stamp of the RAKING transition: samples taken earlier are not fed
    cr: float
    av: float
    mv: float
    material: str
    calibration_created: str = ""
    config: dict                    # the rake's DetectorConfig (dataclass fields; init_hyper as a dict)
    last_seq: int | None = None     # ended: sensor_seq of the last sample fed
    n_samples: int = 0              # ended: samples fed
    stop_reason: str = ""           # ended: reason of the stop the detector sent ("" = none)
    stop_seq: int | None = None
    stop_z: float | None = None
    max_z: float | None = None      # ended: largest score (z, |z| if two-sided) of the rake; None = none scored


class DetectorRefit(Message):
    """One refit of the live detector, published when it lands (installed before the sample installed_seq
    is scored, or failed): with DetectorRake, what an offline replay needs to install every prediction
    at the same sample as live."""
    SCHEMA: ClassVar[str] = "grains.DetectorRefit"
    rake_id: int | None
    refit: int                      # 1, 2, ... within the rake
    window_end_seq: int             # sensor_seq of the sample after which the training window was taken
    window_end_index: int           # its index in the rake (0 = the first sample fed)
    installed_seq: int              # sensor_seq of the sample whose scoring the prediction preceded
    installed_index: int
    ok: bool                        # False: the fit failed, the previous prediction stayed
    engine: str
    hyper: dict[str, float] | None = None       # fitted hyperparameters (engines.Hyper fields)
    init_hyper: dict[str, float] | None = None  # the warm start of the fit (None: cold start)
    optimized: bool = False
    fit_ms: float | None = None
    lag_samples: int = 0            # samples scored between taking the window and installing


class CalibrationUpload(Message):
    """Harness / ground -> detector: validate, save as <material>.json and install this calibration."""
    SCHEMA: ClassVar[str] = "grains.CalibrationUpload"
    upload_id: int = 0
    material: str
    calibration: dict               # the whole calibration file (jamming_detector Calibration.to_dict())
    requester: str = ""


# --- exploration ------------------------------------------------------------------------------------
PRESENCE = 7.0   # observation value where jamming was detected (paper, text S7/S8)
ABSENCE = 0.0    # observation value every 1 cm of raking without jamming


class ExplorationObservation(Message):
    SCHEMA: ClassVar[str] = "grains.ExplorationObservation"
    x: float
    y: float
    value: float                    # 0 = no jamming, 7 = jamming (paper text S8)
    slide: int
    # a 7's confidence (0, 1]: how sure the explorer is that the alarm marks an object (the detector's
    # margin over its threshold, a wake or wall alarm; services/explorer/planner.py alarm_confidence).
    # None: a 0, or a sender that does not rate its alarms.
    confidence: float | None = None


class ExploreCommand(Message):
    """Start an exploration (BPES, paper text S8): `slides` rakes inside the search bounds."""
    SCHEMA: ClassVar[str] = "grains.ExploreCommand"
    explore_id: int
    slides: int = 20
    bounds: tuple[float, float, float, float]   # x_min, x_max, y_min, y_max (m)
    x_init: Vec2                    # assumed object-free (with the rake's blind stretch around it)
    kind: Literal["spiral", "linear"] = "spiral"
    seed: int = 0
    mv: float | None = None         # None: the explorer's default
    requester: str = ""
    # The container's inner walls (x_min, x_max, y_min, y_max), if known: the ground between them
    # (less a wall clearance) and `bounds` is assumed object-free, as the paper's objects lie inside
    # the search area, and alarms next to the walls are the walls' (services/explorer/safety.py).
    container: tuple[float, float, float, float] | None = None
    # > 0: done once the map holds this many outlines, before the slide budget is used up
    until_outlines: int = Field(0, ge=0)


class ExploreStatus(Message):
    """Progress and end of an exploration: state running | done | failed (fail-safe stop) | refused."""
    SCHEMA: ClassVar[str] = "grains.ExploreStatus"
    explore_id: int
    state: Literal["running", "done", "failed", "refused"]
    reason: str = ""
    slides_done: int = 0
    slides_budget: int = 0
    alarms: int = 0
    # The map this status speaks of: header.seq of the explorer's last MapSummary (0: none yet) and its
    # outline count. A reader that wants the final map waits for that seq (the two keys race).
    map_seq: int = 0
    outlines: int = 0
    # Wall seconds the arm waited on the explorer before each rake so far (the previous result, or the
    # start, to this rake's command: the planner, the map and the status in between).
    plan_wall_s: list[float] = Field(default_factory=list)


class MapSummary(Message):
    """The presence map: mean and variance on a regular grid (row-major, y rows), and outlines."""
    SCHEMA: ClassVar[str] = "grains.MapSummary"
    x0: float
    y0: float
    dx: float
    nx: int
    ny: int
    mean: list[float]
    var: list[float]
    slides_done: int
    slides_budget: int
    observations: int
    outlines: list[list[Vec2]] = []
    collisions: int = 0


# --- health ---------------------------------------------------------------------------------------
class Heartbeat(Message):
    SCHEMA: ClassVar[str] = "grains.Heartbeat"
    service: str
    pid: int
    uptime_s: float
    ready: bool = True              # e.g. detector armed, sensor streaming
    detail: str = ""
    rejected: int = 0               # malformed payloads dropped by this service's bus
    published: dict[str, int] = {}  # topic name -> messages published since start
    counters: dict[str, float] = {}


class ProcessStatus(BaseModel):
    model_config = WIRE_CONFIG
    name: str
    state: str                      # starting | running | backoff | failed | stopped
    pid: int | None = None
    restarts: int = 0
    last_exit: int | None = None
    last_heartbeat_age_s: float | None = None
    reason: str = ""


class SupervisorStatus(Message):
    """What `grains status` asks the supervisor for."""
    SCHEMA: ClassVar[str] = "grains.SupervisorStatus"
    profile: str
    processes: list[ProcessStatus]


# --- downlink ----------------------------------------------------------------------------------------
class SummaryItem(BaseModel):
    model_config = WIRE_CONFIG
    kind: str                       # "alarm", "fault", "rake_result", "map", "health", "force_stats", ...
    priority: int                   # 0 = most urgent
    rover_ns: int                   # rover stamp of what it speaks for
    body: dict


class DownlinkSummary(Message):
    SCHEMA: ClassVar[str] = "grains.DownlinkSummary"
    summary_seq: int
    window_start_ns: int
    window_end_ns: int
    items: list[SummaryItem]
    dropped_items: int = 0          # digested but over the byte budget
    link_epoch: str = ""            # set by the space link: its queue's identity (seq space)


class LinkAck(Message):
    """Ground -> rover acknowledgement over the same delayed link."""
    SCHEMA: ClassVar[str] = "grains.LinkAck"
    summary_seq: int
    link_epoch: str = ""            # which link queue's sequence space summary_seq belongs to


# --- sim ground truth (sim/... keys: never read by onboard code) -----------------------------------
class TruthSample(Message):
    SCHEMA: ClassVar[str] = "grains.TruthSample"
    x: float
    y: float
    gap_m: float
    contact: bool
    nearest_object: str | None = None
    rake_id: int | None = None


class SceneTruth(Message):
    SCHEMA: ClassVar[str] = "grains.SceneTruth"
    scene: str
    material: str
    planet: str
    objects: list[dict]


class SimWorldCommand(Message):
    """Test/demo harness -> sim: replace the world (like resetting a Gazebo world). Sim-only key."""
    SCHEMA: ClassVar[str] = "grains.SimWorldCommand"
    scene: str
    material: str | None = None     # refill the scene's bed with this material
    planet: str | None = None
    seed: int | None = None
    packing: float | None = None


class SimFaultCommand(Message):
    """Fault-injection harness -> sim: make the simulated hardware misbehave (sim-only key).
    freeze_sensor: the F/T sensor repeats its last reading for `duration_s` of wall time."""
    SCHEMA: ClassVar[str] = "grains.SimFaultCommand"
    kind: Literal["freeze_sensor"]
    duration_s: float = 3.0


ALL_MESSAGES: tuple[type[Message], ...] = (
    SimWorldCommand, SimFaultCommand,
    ClockTick, FlowAck, WrenchSample, ProbeState, RakeCommand, RakeResult, StopCommand,
    JammingAlarm, CalibrationInfo, DetectorStatus, DetectorRake, DetectorRefit, CalibrationUpload, ExplorationObservation, MapSummary, ExploreCommand,
    ExploreStatus, Heartbeat,
    DownlinkSummary, LinkAck, TruthSample, SceneTruth, SupervisorStatus, ArmHwCommand, ArmHwState,
)
