"""jamming_detector: the GRAINS online detector as a service (paper Fig. 3-B).

Subscribes: rover/arm/cmd/rake (RakeCommand: rake_id, CR/AV/MV -> the eq. S2 period prior of the
            rake), rover/arm/state (ProbeState: the RAKING transition resets the detector for that
            rake, the end of the rake stops it, the latest pose goes into alarms), rover/ft/wrench
            (WrenchSample: |F_xy| scored on arrival).
Publishes:  rover/arm/cmd/stop (StopCommand) FIRST on an alarm, then rover/detector/alarm
            (JammingAlarm); rover/detector/status (DetectorStatus) per refit and on changes;
            rover/detector/calibration (CalibrationInfo) on load, on an accepted upload and at every rake
            command; rover/detector/rake (DetectorRake: the rake's config and first sample fed, then its
            last sample and stop) and rover/detector/refit (DetectorRefit: window end, install sample and
            hyperparameters of every refit) -- the schedule `grains detect --bag` replays exactly
            (services/jamming_detector/replay.py);
            rover/flow/jamming_detector (FlowAck on the wrench stream, last_seq = the sensor_seq of
            the last sample processed, every `--ack-every` samples); heartbeat ready = armed.

Arming: the calibration of `--material` (`--calibration-dir/<material>.json`, or `--calibration
FILE`) must load, else the detector is not armed (ready False, the detail says why) and the arm
driver, which requires an armed detector, refuses to rake. An upload on rover/detector/cmd/calibration
(CalibrationUpload) is validated, saved atomically and installed; a rake already running keeps the
settings it started with. The rake runner, its fail-safes and threads: service_core.py.
"""
from __future__ import annotations

import sys
import threading

from services.jamming_detector.service_core import (REASON_ALARM, REASON_BEHIND, DetectorServiceCore, Outputs,
                                                    Settings)
from shared.lifecycle import Service, run_service

__all__ = ["JammingDetector", "REASON_ALARM", "REASON_BEHIND", "main"]


class JammingDetector(Service):
    name = "jamming_detector"

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--material", default="sand", help="granular material of the bed (selects the calibration)")
        p.add_argument("--calibration-dir", default="deploy/calibration", help="folder of <material>.json files")
        p.add_argument("--calibration", default=None, help="calibration file (overrides --calibration-dir)")
        p.add_argument("--ack-every", type=int, default=8, help="FlowAck every N wrench samples")
        p.add_argument("--hold-margin", type=int, default=128,
                       help="hold FlowAcks while a refit is in flight and fewer samples of the horizon are left")

    def setup(self):
        a, bus = self.args, self.bus
        settings = Settings(material=a.material, calibration_dir=a.calibration_dir, calibration=a.calibration,
                            ack_every=a.ack_every, hold_margin=a.hold_margin)
        out = Outputs(stop=bus.publisher("stop").put, alarm=bus.publisher("alarm").put,
                      status=bus.publisher("detector_status").put, calibration=bus.publisher("calibration").put,
                      rake=bus.publisher("detector_rake").put, refit=bus.publisher("detector_refit").put,
                      ack=bus.publisher("flow_ack", consumer=self.name).put)
        self.core = core = DetectorServiceCore(settings, self.clock, out, self.counters)
        self._worker = threading.Thread(target=core.run_refits, args=(self.stop,), name="refit", daemon=True)
        self._worker.start()
        bus.subscribe("rake_cmd", lambda msg, _k: core.on_rake_cmd(msg))
        bus.subscribe("probe_state", lambda msg, _k: core.on_probe_state(msg))
        bus.subscribe("wrench", self._on_wrench)
        bus.subscribe("calibration_cmd", lambda msg, _k: core.on_calibration_upload(msg))
        core.start()

    def _on_wrench(self, msg, _key) -> None:
        self.core.on_wrench(msg)
        self.beat_if_due()          # alive = keeping up with the force stream, whatever the CPU load

    def heartbeat(self):
        self.core.keepalive()       # at least once a wall second, also while sim time is held
        self.ready, self.detail = self.core.armed, self.core.detail   # ready = armed
        return super().heartbeat()

    def close(self) -> None:
        self.stop.set()
        self._worker.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    return run_service(JammingDetector, argv)


if __name__ == "__main__":
    sys.exit(main())
