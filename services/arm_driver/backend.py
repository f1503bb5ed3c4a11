"""The arm controller interface the arm driver drives, and its client for the simulated controller.

`ArmBackend` is what arm_driver needs from an arm: connect, penetrate at a point, follow a raking
path at the controller rate, halt at once (from any thread), retract, servo to a pose, and the
latest controller state. Two implementations:
  SimArmBackend   (here)  the simulated controller in the sim process, over the RTDE-like link
                          `arm_hw_cmd` / `arm_hw_state` (rover/hw/arm/...) on the bus
  UrRtdeBackend   (services/arm_driver/ur_rtde_backend.py) a UR e-Series arm through ur_rtde

Paths are sent whole (a PathSpec: shared.trajectory parameters) and the controller generates the
500 Hz waypoints with the same shared.trajectory code, as a UR controller runs a motion it was
given rather than being streamed setpoints over a link that may jitter. Waits take deadlines on
the service clock (sim time in the sim profile) and a stop event, so nothing blocks forever.
"""
from __future__ import annotations

import abc
import itertools
import threading
import time
from dataclasses import dataclass
from typing import Callable

from shared import topics as T
from shared.clock import Clock
from shared.messages import ArmHwCommand, ArmHwState, PathSpec
from shared.trajectory import CONTROL_RATE_HZ, TrajectorySpec

WAIT_SLICE_S = 0.02     # wall-time granularity of waits (conditions are also notified at once)


@dataclass(frozen=True)
class ArmStatus:
    """The controller's latest report, as seen by the driver."""
    tick: int
    t_ns: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    mode: str                   # idle | penetrating | moving | halted | retracting | fault
    last_cmd_id: int
    progress: float
    path_s_m: float
    fault: str
    halt_cmd_id: int | None
    received_mono_ns: int       # wall monotonic time the driver received it (latency figures)


class ArmBackend(abc.ABC):
    control_rate_hz: float = CONTROL_RATE_HZ

    @abc.abstractmethod
    def connect(self, timeout_s: float = 5.0) -> None:
        """Open the link; raise ConnectionError if the controller does not answer in time."""

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def status(self) -> ArmStatus | None:
        """The latest controller state (None before the first)."""

    @abc.abstractmethod
    def penetrate(self, x: float, y: float, depth_m: float, *, rake_id: int | None, timeout_s: float,
                  stop: threading.Event | None = None) -> tuple[bool, str]:
        """Go to (x, y) above the bed and push the tip down to `depth_m`. (ok, reason)."""

    @abc.abstractmethod
    def move_path(self, spec: TrajectorySpec, *, rake_id: int | None) -> int:
        """Start following the path at the controller rate; returns a command id."""

    @abc.abstractmethod
    def path_done(self, cmd_id: int) -> bool:
        """True once the path started by `cmd_id` has reached its goal."""

    @abc.abstractmethod
    def halt(self) -> int:
        """Stop all motion now (callable from any thread, never blocks on the link)."""

    @abc.abstractmethod
    def wait_halted(self, halt_id: int, timeout_s: float) -> ArmStatus | None:
        """Wait until the controller reports the halt applied; the report, or None on timeout."""

    @abc.abstractmethod
    def retract(self, *, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Lift the tip above the surface."""

    @abc.abstractmethod
    def servo(self, x: float, y: float, z: float) -> int:
        """Move to a pose (the controller interpolates at its own rate)."""

    def link_down(self) -> bool:
        """The link to the controller is known lost (the driver halts and answers at once)."""
        return False

    def on_status(self, callback: Callable[[ArmStatus], None]) -> None:
        """Call `callback` for every controller state (in the link's receive thread)."""
        self._status_callbacks.append(callback)

    _status_callbacks: list


def status_from_state(s: ArmHwState) -> ArmStatus:
    return ArmStatus(s.tick, s.t_ns, s.x, s.y, s.z, s.vx, s.vy, s.mode, s.last_cmd_id, s.progress,
                     s.path_s_m, s.fault, s.halt_cmd_id, time.monotonic_ns())


class SimArmBackend(ArmBackend):
    """Client of the simulated arm controller over `arm_hw_cmd` / `arm_hw_state`."""

    def __init__(self, bus, clock: Clock | None = None):
        self.bus = bus
        self.clock = clock or bus.clock
        self._status: ArmStatus | None = None
        self._first_halted: ArmStatus | None = None
        self._cond = threading.Condition()
        self._ids = itertools.count(int(time.time() * 1000) % 1_000_000_000)   # distinct per driver run
        self._id_lock = threading.Lock()
        self._status_callbacks = []
        self._pub = bus.publisher("arm_hw_cmd")     # a halt must work even before connect() returns
        self._sub = None
        # The far end of the link is whoever the contract says serves the controller state; its
        # liveliness token going is this link's "connection lost" (an RTDE socket closing): waits
        # end at once instead of at their wall fallback (a dead sim left a rake unanswered 110 s).
        self._controllers = {T.liveliness_key(p) for p in T.topic("arm_hw_state").publishers}
        self._lost: set[str] = set()
        self._live_sub = None

    # --- link -----------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        if self._sub is None:
            self._sub = self.bus.subscribe("arm_hw_state", self._on_state)
        if self._live_sub is None:
            self._live_sub = [self.bus.liveliness_subscribe(key, self._on_liveliness) for key in self._controllers]
        deadline = time.monotonic() + timeout_s   # wall time: the sim clock may not run yet
        with self._cond:
            while self._status is None:
                if time.monotonic() >= deadline:
                    raise ConnectionError("no arm controller state on the arm_hw_state link")
                self._cond.wait(WAIT_SLICE_S)

    def close(self) -> None:
        self._status_callbacks.clear()

    def _on_liveliness(self, key: str, alive: bool) -> None:
        with self._cond:
            (self._lost.discard if alive else self._lost.add)(key)
            self._cond.notify_all()

    def link_down(self) -> bool:
        """The controller's end of the link is known gone (its token was seen, then lost)."""
        return bool(self._lost)

    def _on_state(self, msg: ArmHwState, _key: str) -> None:
        st = status_from_state(msg)
        with self._cond:
            self._status = st
            if st.halt_cmd_id is not None and (self._first_halted is None
                                               or st.halt_cmd_id != self._first_halted.halt_cmd_id):
                self._first_halted = st     # the report that first carried this halt (latency figures)
            self._cond.notify_all()
        for cb in list(self._status_callbacks):
            cb(st)

    def _send(self, op: str, **fields) -> int:
        with self._id_lock:
            cmd_id = next(self._ids)
        self._pub.put(ArmHwCommand(cmd_id=cmd_id, op=op, **fields))
        return cmd_id

    def status(self) -> ArmStatus | None:
        return self._status

    def _wait(self, pred: Callable[[ArmStatus], bool], timeout_s: float,
              stop: threading.Event | None = None) -> ArmStatus | None:
        """Wait for a state satisfying `pred`; the deadline runs on the service clock."""
        deadline_ns = self.clock.now_ns() + int(timeout_s * 1e9)
        wall_deadline = time.monotonic() + max(timeout_s * 20, 5.0)   # if the sim clock stalls
        with self._cond:
            while True:
                st = self._status
                if st is not None and pred(st):
                    return st
                if (stop is not None and stop.is_set()) or self.clock.now_ns() >= deadline_ns \
                        or time.monotonic() >= wall_deadline or self.link_down():
                    return None
                self._cond.wait(WAIT_SLICE_S)

    # --- motions -------------------------------------------------------------------------------
    def penetrate(self, x, y, depth_m, *, rake_id, timeout_s, stop=None, speed_m_s: float | None = None):
        cmd_id = self._send("penetrate", rake_id=rake_id, x=x, y=y, depth_m=depth_m, speed_m_s=speed_m_s)
        st = self._wait(lambda s: s.last_cmd_id >= cmd_id and s.mode in ("idle", "fault", "halted"),
                        timeout_s, stop)
        if st is None:
            if self.link_down():
                return False, "the arm controller is gone (its liveliness token was lost)"
            return False, f"penetration not finished within {timeout_s:.1f} s"
        if st.mode == "fault":
            return False, st.fault or "controller fault"
        if st.mode == "halted":
            return False, "halted during penetration"
        return True, ""

    def move_path(self, spec: TrajectorySpec, *, rake_id) -> int:
        path = PathSpec(kind=spec.kind, start=spec.start, goal=spec.goal, mv=spec.mv, cr=spec.cr, av=spec.av,
                        rate_hz=self.control_rate_hz)
        return self._send("move_path", rake_id=rake_id, path=path)

    def path_done(self, cmd_id: int) -> bool:
        st = self._status
        return st is not None and st.last_cmd_id >= cmd_id and st.mode == "idle" and st.progress >= 1.0

    def halt(self) -> int:
        return self._send("halt")

    def wait_halted(self, halt_id: int, timeout_s: float) -> ArmStatus | None:
        if self._wait(lambda s: s.halt_cmd_id is not None and s.halt_cmd_id >= halt_id, timeout_s) is None:
            return None
        return self._first_halted

    def retract(self, *, timeout_s, stop=None, speed_m_s: float | None = None) -> bool:
        cmd_id = self._send("retract", speed_m_s=speed_m_s)
        st = self._wait(lambda s: s.last_cmd_id >= cmd_id and s.mode in ("idle", "fault"), timeout_s, stop)
        return st is not None and st.mode == "idle"

    def servo(self, x, y, z) -> int:
        return self._send("servo", x=x, y=y, z=z)
