"""ArmBackend for a real UR e-Series arm through ur_rtde (optional extra `ur`: pip install ur-rtde).

Nothing connects until `connect()`: constructing the backend is safe anywhere (the tests do it).
Poses: the bed frame (origin on the surface, z up) is offset by `origin` from the UR base frame;
the tool points straight down (rotation vector (0, pi, 0)). Motions:
  penetrate  moveL above the point, then moveL down at `penetrate_speed_m_s`; a protective stop
             (the arm met something hard) means the penetration failed.
  move_path  shared.trajectory waypoints streamed with servoL at 500 Hz (initPeriod/waitPeriod)
             in a thread of this backend, like the controller-side path of the simulator.
  halt       servoStop + stopL at `halt_decel_m_s2`, callable from any thread.
State: a reader thread polls RTDEReceiveInterface at the controller rate and feeds on_status.
This backend is constructed in tests but has not been driven against an arm yet.
"""
from __future__ import annotations

import itertools
import math
import threading
import time

from services.arm_driver.backend import ArmBackend, ArmStatus
from shared.trajectory import CONTROL_RATE_HZ, TrajectorySpec, waypoints

TOOL_DOWN_RV = (0.0, math.pi, 0.0)


class UrRtdeBackend(ArmBackend):
    def __init__(self, host: str, *, origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 penetrate_speed_m_s: float = 0.02, travel_speed_m_s: float = 0.1, accel_m_s2: float = 0.5,
                 halt_decel_m_s2: float = 10.0, clearance_m: float = 0.01, servo_lookahead_s: float = 0.05,
                 servo_gain: float = 600):
        import rtde_control  # noqa: F401  (fail at construction if the extra is missing)
        import rtde_receive  # noqa: F401
        self.host = host
        self.origin = origin
        self.penetrate_speed, self.travel_speed = penetrate_speed_m_s, travel_speed_m_s
        self.accel, self.halt_decel, self.clearance = accel_m_s2, halt_decel_m_s2, clearance_m
        self.lookahead, self.gain = servo_lookahead_s, servo_gain
        self._ctrl = self._recv = None
        self._status: ArmStatus | None = None
        self._status_callbacks = []
        self._mode = "idle"
        self._ids = itertools.count(1)
        self._halted = threading.Event()
        self._halt_id = 0
        self._last_cmd = 0
        self._done_cmd = 0
        self._progress = 0.0
        self._s_m = 0.0
        self._stop_reader = threading.Event()
        self._path_thread: threading.Thread | None = None

    # --- frames ---------------------------------------------------------------------------------
    def _to_base(self, x: float, y: float, z: float) -> list[float]:
        ox, oy, oz = self.origin
        return [x + ox, y + oy, z + oz, *TOOL_DOWN_RV]

    def _to_bed(self, pose) -> tuple[float, float, float]:
        ox, oy, oz = self.origin
        return pose[0] - ox, pose[1] - oy, pose[2] - oz

    # --- link -------------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        import rtde_control
        import rtde_receive
        try:
            self._recv = rtde_receive.RTDEReceiveInterface(self.host, CONTROL_RATE_HZ)
            self._ctrl = rtde_control.RTDEControlInterface(self.host, CONTROL_RATE_HZ)
        except RuntimeError as exc:
            raise ConnectionError(f"UR controller at {self.host}: {exc}") from exc
        threading.Thread(target=self._reader, name="ur-state", daemon=True).start()

    def close(self) -> None:
        self._stop_reader.set()
        if self._ctrl is not None:
            self._ctrl.stopScript()
            self._ctrl.disconnect()
        if self._recv is not None:
            self._recv.disconnect()

    def _reader(self) -> None:
        tick = 0
        period = 1.0 / CONTROL_RATE_HZ
        while not self._stop_reader.wait(period):
            tick += 1
            x, y, z = self._to_bed(self._recv.getActualTCPPose())
            v = self._recv.getActualTCPSpeed()
            if self._recv.isProtectiveStopped():
                self._mode = "fault"
            st = ArmStatus(tick, time.monotonic_ns(), x, y, z, v[0], v[1], self._mode, self._done_cmd,
                           self._progress, self._s_m, "protective stop" if self._mode == "fault" else "",
                           self._halt_id or None, time.monotonic_ns())
            self._status = st
            for cb in list(self._status_callbacks):
                cb(st)

    def status(self) -> ArmStatus | None:
        return self._status

    # --- motions ---------------------------------------------------------------------------------
    def penetrate(self, x, y, depth_m, *, rake_id, timeout_s, stop=None):
        self._halted.clear()
        cmd = next(self._ids)
        self._mode = "penetrating"
        self._ctrl.moveL(self._to_base(x, y, self.clearance), self.travel_speed, self.accel)
        ok = self._ctrl.moveL(self._to_base(x, y, -depth_m), self.penetrate_speed, self.accel)
        self._done_cmd = cmd
        if self._halted.is_set():
            return False, "halted during penetration"
        if not ok or self._recv.isProtectiveStopped():
            self._mode = "fault"
            return False, "protective stop while penetrating: the probe met an object"
        self._mode = "idle"
        return True, ""

    def move_path(self, spec: TrajectorySpec, *, rake_id) -> int:
        cmd = next(self._ids)
        wp = waypoints(spec, rate_hz=CONTROL_RATE_HZ)
        depth = self._status.z if self._status else 0.0
        self._halted.clear()
        self._mode = "moving"

        def follow():
            dt = 1.0 / CONTROL_RATE_HZ
            for i in range(len(wp)):
                if self._halted.is_set():
                    return
                t0 = self._ctrl.initPeriod()
                self._ctrl.servoL(self._to_base(float(wp.x_m[i]), float(wp.y_m[i]), depth), 0.0, 0.0, dt,
                                  self.lookahead, self.gain)
                self._progress, self._s_m = float(wp.progress[i]), float(wp.s_m[i])
                self._ctrl.waitPeriod(t0)
            self._ctrl.servoStop()
            self._progress = 1.0
            self._mode = "idle"
            self._done_cmd = cmd
        self._path_thread = threading.Thread(target=follow, name="ur-path", daemon=True)
        self._path_thread.start()
        return cmd

    def path_done(self, cmd_id: int) -> bool:
        return self._done_cmd >= cmd_id and self._mode == "idle"

    def halt(self) -> int:
        self._halt_id = next(self._ids)
        self._halted.set()
        if self._ctrl is not None:
            self._ctrl.servoStop(self.halt_decel)
            self._ctrl.stopL(self.halt_decel)
        self._mode = "halted"
        return self._halt_id

    def wait_halted(self, halt_id: int, timeout_s: float) -> ArmStatus | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self._status
            if st is not None and math.hypot(st.vx, st.vy) < 1e-3 and (st.halt_cmd_id or 0) >= halt_id:
                return st
            time.sleep(1.0 / CONTROL_RATE_HZ)   # polling the controller state at its own rate
        return None

    def retract(self, *, timeout_s, stop=None) -> bool:
        st = self._status
        if st is None:
            return False
        self._mode = "retracting"
        ok = self._ctrl.moveL(self._to_base(st.x, st.y, self.clearance), self.penetrate_speed, self.accel)
        self._mode = "idle" if ok else "fault"
        return bool(ok)

    def servo(self, x, y, z) -> int:
        cmd = next(self._ids)
        self._ctrl.moveL(self._to_base(x, y, z), self.travel_speed, self.accel, True)
        self._done_cmd = cmd
        return cmd
