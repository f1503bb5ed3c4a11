"""arm_driver: executes rake commands on the arm, safely.

Subscribes: rover/arm/cmd/rake (RakeCommand), rover/arm/cmd/stop (StopCommand: the arm is halted
            in the subscriber's own thread, before anything else), rover/ft/wrench (WrenchSample:
            force freshness and the hard force cap), rover/health/jamming_detector (Heartbeat:
            armed? alive? -> refuse / dead-man halt)
Publishes:  rover/arm/state (ProbeState, at most 50 Hz of the controller's state reports, and
            every transition), rover/arm/result (RakeResult, one per command)
Arm link:   `--backend sim` talks to the simulator's controller over rover/hw/arm/{cmd,state}
            (services.arm_driver.backend.SimArmBackend); `--backend ur` drives a UR e-Series arm through
            ur_rtde (services/arm_driver/ur_rtde_backend.py).
See services/arm_driver/core.py for the rake sequence and the fail-safes.
"""
from __future__ import annotations

import logging
import sys
import threading

from services.arm_driver.core import DETECTOR_SERVICE, FORCE_SERVICE, ArmDriverCore, DriverConfig, Limits
from services.arm_driver.backend import SimArmBackend
from shared.flow import FlowAcker
from shared.lifecycle import Service, run_service
from shared.topics import LIVELINESS_PREFIX

log = logging.getLogger("grains.arm_driver")


def _bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def _floats(n: int):
    def parse(text: str) -> tuple[float, ...]:
        values = tuple(float(v) for v in text.split(","))
        if len(values) != n:
            raise ValueError(f"expected {n} comma-separated numbers, got {text!r}")
        return values
    return parse


class ArmDriver(Service):
    name = "arm_driver"

    @classmethod
    def add_arguments(cls, p):
        d, lim = DriverConfig(), Limits()
        p.add_argument("--backend", choices=["sim", "ur"], default="sim")
        p.add_argument("--ur-host", default="192.168.1.10", help="UR controller address (--backend ur)")
        p.add_argument("--ur-origin", type=_floats(3), default=(0.0, 0.0, 0.0),
                       help="bed frame origin (surface) in the UR base frame, x,y,z m")
        p.add_argument("--workspace", type=_floats(4), default=lim.workspace, help="x_min,x_max,y_min,y_max (m)")
        p.add_argument("--max-depth", type=float, default=lim.max_depth_m)
        p.add_argument("--calibration-area", type=_floats(4), default=None,
                       help="x_min,x_max,y_min,y_max of the object-free sample container: calibration rakes "
                            "are accepted there without an armed detector")
        p.add_argument("--require-detector", type=_bool, default=d.require_detector,
                       help="refuse rakes unless jamming_detector is armed; halt if its heartbeat stops")
        p.add_argument("--force-deadline-s", type=float, default=d.force_deadline_s)
        p.add_argument("--detector-deadline-s", type=float, default=d.detector_deadline_s)
        p.add_argument("--force-deadline-wall-s", type=float, default=None, help="default: --force-deadline-s")
        p.add_argument("--detector-deadline-wall-s", type=float, default=None, help="default: --detector-deadline-s")
        p.add_argument("--force-limit-n", type=float, default=d.force_limit_n)
        p.add_argument("--tare-dwell-s", type=float, default=d.tare_dwell_s)
        p.add_argument("--penetrate-speed", type=float, default=0.02, help="m/s")
        p.add_argument("--flow-ack", action="store_true", help="publish FlowAck (sim profile back-pressure)")

    def setup(self):
        a = self.args
        if a.backend == "ur":
            from services.arm_driver.ur_rtde_backend import UrRtdeBackend
            self.backend = UrRtdeBackend(a.ur_host, origin=a.ur_origin)
        else:
            self.backend = SimArmBackend(self.bus)
        limits = Limits(workspace=tuple(a.workspace), max_depth_m=a.max_depth,
                        calibration_area=tuple(a.calibration_area) if a.calibration_area else None)
        config = DriverConfig(require_detector=a.require_detector, force_deadline_s=a.force_deadline_s,
                              detector_deadline_s=a.detector_deadline_s, force_limit_n=a.force_limit_n,
                              force_deadline_wall_s=a.force_deadline_wall_s,
                              detector_deadline_wall_s=a.detector_deadline_wall_s,
                              tare_dwell_s=a.tare_dwell_s, penetrate_speed_m_s=a.penetrate_speed)
        pub_state = self.bus.publisher("probe_state")
        pub_result = self.bus.publisher("rake_result")
        self.core = ArmDriverCore(self.backend, self.clock, pub_state.put, pub_result.put, limits, config)
        self.bus.subscribe("stop", lambda msg, _k: self.core.on_stop(msg))
        # The driver reads every force sample (force cap, stale force): in the sim profile it holds a
        # faster-than-real-time sim with FlowAcks, so sim time never outruns its view of the force.
        self.acker = FlowAcker(self.bus, self.name) if a.flow_ack else None

        def on_wrench(msg, _key):
            self.core.on_wrench(msg)
            if self.acker is not None:
                self.acker.processed(msg.sensor_seq)
        # The detector's progress on the force stream: the dead-man that counts samples, not seconds.
        # Its acks and the samples come in one ordered delivery: on threads of their own the samples
        # ran up to 42 ahead of acks already received (97 halted a demo; docs/graph.md).
        self.bus.subscribe("wrench", on_wrench, ordered="force")
        self.bus.subscribe("flow_ack", lambda msg, _k: self.core.on_detector_ack(msg), ordered="force",
                           consumer=DETECTOR_SERVICE)
        self.bus.subscribe("heartbeat", lambda msg, _k: self.core.on_detector_heartbeat(msg),
                           service=DETECTOR_SERVICE)
        self.bus.subscribe("rake_cmd", lambda msg, _k: self.core.on_rake_cmd(msg))
        for peer in (FORCE_SERVICE, DETECTOR_SERVICE):   # a dead source halts the rake at once
            key = f"{LIVELINESS_PREFIX}/{peer}"
            self.bus.liveliness_subscribe(key, lambda _key, alive, peer=peer: self.core.on_peer_liveliness(peer, alive))
        self.ready = False
        self.detail = "connecting to the arm controller"

    def run(self):
        while not self.stop.is_set():
            try:
                self.backend.connect(timeout_s=2.0)
                break
            except ConnectionError as exc:
                log.warning("%s; retrying", exc)
        if self.stop.is_set():
            return
        self.ready, self.detail = True, "connected"
        status = threading.Thread(target=self._status_loop, name="status", daemon=True)
        status.start()
        self.core.run(self.stop)
        status.join(timeout=1.0)

    def _status_loop(self):
        while not self.stop.wait(0.05):
            if self.acker is not None:
                self.acker.tick()
            self.counters.update(self.core.counters)
            self.detail = f"{self.core.phase.value} rake={self.core.rake_id}"

    def close(self):
        self.backend.close()


def main(argv: list[str] | None = None) -> int:
    return run_service(ArmDriver, argv)


if __name__ == "__main__":
    sys.exit(main())
