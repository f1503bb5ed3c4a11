"""explorer: the BOA-guided pre-touch exploration strategy (BPES, paper text S8) as a service.

Subscribes: rover/explorer/cmd (ExploreCommand: start an exploration), rover/arm/result (RakeResult
            of the rakes it commanded), rover/detector/alarm (JammingAlarm), rover/arm/state
            (ProbeState: the 0-observations every 1 cm of path actually raked, the heading at the
            stop), rover/health/jamming_detector (Heartbeat: ready = armed, as the arm driver reads
            it) and rover/detector/status (DetectorStatus), rover/detector/calibration
            (CalibrationInfo: material, window -> the detector's blind stretch; until one arrives the
            detector's defaults, window 2000 at 62.5 Hz, and `--material`).
Publishes:  rover/arm/cmd/rake (RakeCommand), rover/explorer/observation (ExplorationObservation:
            0 every 1 cm raked, 7 at an alarm), rover/explorer/map (MapSummary after every slide),
            rover/explorer/status (ExploreStatus: running per slide, done, failed with the reason).
Never subscribes to sim/ ground truth (enforced by the bus) and never learns of collisions.
An ExploreCommand that names the container's walls gives the core its free margin (ground between
the search bounds and the walls is assumed object-free, as the paper's objects lie inside the search
area) and its wall-alarm rule; without it neither is assumed.

The exploration itself (run_exploration over a bus-backed RakeWorld, the safety re-check before
every command, the fail-safes): services/explorer/runner.py.
"""
from __future__ import annotations

import sys
import threading

from services.explorer.runner import ExplorerRunner, Outputs, Settings
from shared.lifecycle import Service, run_service
from shared.messages import DetectorStatus


class ExplorerService(Service):
    name = "explorer"

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--mv", type=float, default=0.2,
                       help="rake motion velocity: the slowest calibrated MV, whose blind stretch (start skip + "
                            "window samples) is the shortest in cm (docs/explorer.md)")
        p.add_argument("--cr", type=float, default=0.02, help="spiral radius (m), also the safety band")
        p.add_argument("--av", type=float, default=0.01, help="spiral advance per revolution (m)")
        p.add_argument("--depth", type=float, default=0.04, help="raking depth (m)")
        p.add_argument("--presence-offset", type=float, default=None,
                       help="m past the stop where a 7 goes (default: the material's, workflow.PRESENCE_OFFSET_M)")
        p.add_argument("--material", default="sand", help="bed material until the detector's CalibrationInfo says")

    def setup(self):
        a, bus = self.args, self.bus
        settings = Settings(mv=a.mv, cr=a.cr, av=a.av, depth=a.depth, presence_offset=a.presence_offset,
                            material=a.material)
        rake_pub = bus.publisher("rake_cmd")

        def rake(cmd):      # a plan that finishes after the stop commands nothing
            if not self.stop.is_set():
                rake_pub.put(cmd)
        out = Outputs(rake=rake, observation=bus.publisher("observation").put,
                      map=bus.publisher("map").put, status=bus.publisher("explore_status").put)
        self.core = core = ExplorerRunner(settings, self.clock, self.stop, out, self.counters)
        self._lock = threading.Lock()
        self._requests: list = []
        self._wake = threading.Event()
        bus.subscribe("calibration", lambda msg, _k: core.on_calibration(msg))
        bus.subscribe("detector_status", lambda msg, _k: core.on_detector(msg))
        bus.subscribe("heartbeat", lambda hb, _k: core.on_detector(DetectorStatus(armed=hb.ready, reason=hb.detail)),
                      service="jamming_detector")
        bus.subscribe("probe_state", lambda msg, _k: core.on_state(msg))
        bus.subscribe("alarm", lambda msg, _k: core.on_alarm(msg))
        bus.subscribe("rake_result", lambda msg, _k: core.on_result(msg))
        bus.subscribe("explore_cmd", self._on_explore_cmd)

    def _on_explore_cmd(self, cmd, _key) -> None:
        with self._lock:
            self._requests.append(cmd)
        self._wake.set()

    def run(self):
        while not self.stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            with self._lock:
                cmd = self._requests.pop(0) if self._requests else None
            if cmd is not None:
                # A slide's planning is seconds of CPU no stop can interrupt (bayes_opt's suggest): it
                # runs in its own thread, so a stop is obeyed within the supervisor's 3 s mid-plan too;
                # the thread, a daemon, ends with the process.
                worker = threading.Thread(target=self.core.explore, args=(cmd,), name="exploration", daemon=True)
                worker.start()
                while worker.is_alive() and not self.stop.is_set():
                    worker.join(timeout=0.2)
                worker.join(timeout=1.0)        # a stopped exploration ends at its next check

    def heartbeat(self):
        self.detail = self.core.detail
        return super().heartbeat()


def main(argv: list[str] | None = None) -> int:
    return run_service(ExplorerService, argv)


if __name__ == "__main__":
    sys.exit(main())
