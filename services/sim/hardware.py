"""Hardware stand-ins of the simulator: the arm controller and the F/T sensor's CAN output.

Pure library (numpy, cantools, python-can message objects; no bus, no zenoh): services/sim/main.py
wires them to the bus and to a CAN interface.

SimArmController plays a UR-like controller at 500 Hz: `command(ArmHwCommand)` may arrive from
any thread (a halt takes effect at once: the tool freezes where it is, and the next state report
says so); `tick(t_ns)` advances one control cycle; `state()` is the report. Motions:
  penetrate  the approach above the start point is not simulated (the tool is placed above it),
             then the tip goes down at `penetrate_speed_m_s`; the bed decides beforehand whether
             the probe can get there (`bed.penetrate`), otherwise the controller faults.
  move_path  follows shared.trajectory waypoints generated from the PathSpec, one per tick.
  retract    lifts the tip to `clearance_m` above the surface.
  servo      straight line to a pose at `servo_speed_m_s`.
The bed is live (`begin_rake` .. `end_rake`) from the end of the penetration to the retraction.

FtCanEncoder (shared/ft300.py, re-exported) turns one sensor reading into the three frames of
shared/ft300.dbc.
"""
from __future__ import annotations

import math
import threading

from shared.ft300 import FtCanEncoder  # noqa: F401 (re-exported: the sim's sensor stand-in)
from shared.messages import ArmHwCommand
from shared.trajectory import TrajectorySpec, waypoints



class SimArmController:
    def __init__(self, bed, *, control_rate_hz: float = 500.0, penetrate_speed_m_s: float = 0.02,
                 retract_speed_m_s: float = 0.05, servo_speed_m_s: float = 0.05, clearance_m: float = 0.01,
                 start_xy: tuple[float, float] = (0.0, 0.0)):
        self.bed = bed
        self.dt = 1.0 / control_rate_hz
        self.penetrate_speed = penetrate_speed_m_s
        self.retract_speed = retract_speed_m_s
        self.servo_speed = servo_speed_m_s
        self.clearance = clearance_m
        self._lock = threading.RLock()
        self.x, self.y = start_xy
        self.z = clearance_m
        self.vx = self.vy = self.vz = 0.0
        self.mode = "idle"
        self.fault = ""
        self.last_cmd_id = 0
        self.halt_cmd_id: int | None = None
        self.tick_count = 0
        self.t_ns = 0
        self.buried = False             # the bed is live (between begin_rake and end_rake)
        self._target_z = self.z
        self._path = None
        self._path_i = 0
        self._servo_target: tuple[float, float, float] | None = None
        self.changed = threading.Event()   # set when a command changed the mode: report at once

    # --- commands (any thread) ----------------------------------------------------------------
    def command(self, cmd: ArmHwCommand) -> None:
        with self._lock:
            self.last_cmd_id = max(self.last_cmd_id, cmd.cmd_id)
            handler = getattr(self, f"_cmd_{cmd.op}")
            handler(cmd)
            self.changed.set()

    def _fail(self, why: str) -> None:
        self.mode, self.fault = "fault", why
        self.vx = self.vy = self.vz = 0.0

    def _cmd_halt(self, cmd: ArmHwCommand) -> None:
        if self.mode in ("penetrating", "moving", "retracting"):
            self.mode = "halted"
        self.vx = self.vy = self.vz = 0.0
        self._servo_target = None       # the path stays: progress and arc length at the halt
        self.halt_cmd_id = cmd.cmd_id

    def _cmd_penetrate(self, cmd: ArmHwCommand) -> None:
        if self.buried or self.z < 0:
            return self._fail("penetrate refused: the probe is already in the bed (retract first)")
        if cmd.x is None or cmd.y is None or not cmd.depth_m or cmd.depth_m <= 0:
            return self._fail("penetrate needs x, y and a positive depth")
        self.fault = ""
        self.x, self.y = float(cmd.x), float(cmd.y)
        if not self.bed.penetrate(self.x, self.y, float(cmd.depth_m)):
            return self._fail(f"penetration failed at ({self.x:.3f}, {self.y:.3f}) to {cmd.depth_m:.3f} m: "
                              "the probe met an object")
        self._depth = float(cmd.depth_m)
        self._target_z = -self._depth
        self._vspeed = cmd.speed_m_s or self.penetrate_speed
        self.mode = "penetrating"

    def _cmd_move_path(self, cmd: ArmHwCommand) -> None:
        if not self.buried or self.mode not in ("idle", "halted"):
            return self._fail(f"move_path refused in mode {self.mode} (buried={self.buried})")
        p = cmd.path
        wp = waypoints(TrajectorySpec(p.kind, tuple(p.start), tuple(p.goal), p.mv, p.cr, p.av), rate_hz=p.rate_hz)
        if math.hypot(wp.x_m[0] - self.x, wp.y_m[0] - self.y) > 1e-3:
            return self._fail("move_path refused: the path does not start at the tool")
        self._path, self._path_i = wp, 0
        self.fault = ""
        self.mode = "moving"

    def _cmd_retract(self, cmd: ArmHwCommand) -> None:
        if self.buried:
            self.bed.end_rake()
            self.buried = False
        self._path = None
        self._target_z = self.clearance
        self._vspeed = cmd.speed_m_s or self.retract_speed
        self.fault = ""
        self.mode = "retracting"

    def _cmd_servo(self, cmd: ArmHwCommand) -> None:
        if self.buried:
            return self._fail("servo refused while the probe is in the bed")
        self._servo_target = (float(cmd.x), float(cmd.y), float(cmd.z))
        self.fault = ""
        self.mode = "moving"

    # --- control cycle ----------------------------------------------------------------------------
    def tick(self, t_ns: int) -> None:
        with self._lock:
            self.tick_count += 1
            self.t_ns = t_ns
            if self.mode == "penetrating" or self.mode == "retracting":
                self._vertical()
            elif self.mode == "moving" and self._path is not None:
                self._follow_path()
            elif self.mode == "moving" and self._servo_target is not None:
                self._follow_servo()

    def _vertical(self) -> None:
        step = self._vspeed * self.dt
        dz = self._target_z - self.z
        if abs(dz) <= step:
            self.z, self.vz = self._target_z, 0.0
            if self.mode == "penetrating":
                self.bed.begin_rake(self.x, self.y, self._depth)
                self.buried = True
            self.mode = "idle"
            self.changed.set()
        else:
            self.vz = math.copysign(self._vspeed, dz)
            self.z += math.copysign(step, dz)

    def _follow_path(self) -> None:
        wp = self._path
        self._path_i = min(self._path_i + 1, len(wp) - 1)
        i = self._path_i
        self.x, self.y = float(wp.x_m[i]), float(wp.y_m[i])
        self.vx, self.vy = float(wp.vx_m_s[i]), float(wp.vy_m_s[i])
        if i == len(wp) - 1:
            self.vx = self.vy = 0.0
            self.mode = "idle"
            self.changed.set()

    def _follow_servo(self) -> None:
        tx, ty, tz = self._servo_target
        d = math.dist((self.x, self.y, self.z), (tx, ty, tz))
        step = self.servo_speed * self.dt
        if d <= step:
            self.x, self.y, self.z = tx, ty, tz
            self.vx = self.vy = self.vz = 0.0
            self._servo_target = None
            self.mode = "idle"
            self.changed.set()
            return
        k = step / d
        self.vx, self.vy, self.vz = ((tx - self.x) / d * self.servo_speed, (ty - self.y) / d * self.servo_speed,
                                     (tz - self.z) / d * self.servo_speed)
        self.x += (tx - self.x) * k
        self.y += (ty - self.y) * k
        self.z += (tz - self.z) * k

    @property
    def progress(self) -> float:
        if self._path is None:
            return 0.0
        if self._path_i == len(self._path) - 1:
            return 1.0
        return float(self._path.progress[self._path_i])

    @property
    def path_s_m(self) -> float:
        return float(self._path.s_m[self._path_i]) if self._path is not None else 0.0

    def state_fields(self) -> dict:
        """Everything an ArmHwState needs (the caller stamps and publishes it)."""
        with self._lock:
            progress, s_m = self.progress, self.path_s_m
            return dict(tick=self.tick_count, t_ns=self.t_ns, x=self.x, y=self.y, z=self.z, vx=self.vx,
                        vy=self.vy, vz=self.vz, mode=self.mode, last_cmd_id=self.last_cmd_id,
                        halt_cmd_id=self.halt_cmd_id, progress=progress, path_s_m=s_m, fault=self.fault)

    def motion(self) -> tuple[float, float, float, float, bool]:
        """(x, y, vx, vy, buried) for the physics step."""
        with self._lock:
            return self.x, self.y, self.vx, self.vy, self.buried
