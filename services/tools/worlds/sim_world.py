"""SimWorld: the explorer's RakeWorld over the granular simulator and the real GRAINS detector.

Pure library, in-process (numpy, services.sim physics, services.jamming_detector core; never
zenoh): what `grains bench explore` and the explorer tests rake against. One `GranularBed` per
world, so the bed state (loosened wakes, surcharge) carries over from slide to slide like a real
sandbox that is not re-prepared between slides.

A rake is closed loop, as on the rover: `simulate_trace(..., stop_when=...)` feeds every F/T
sample (tared at the rake start, as ft_reader does) to a fresh `Detector` configured by the
material's calibration (`Calibration.detector_config(cr, av, mv)`: threshold and window rules of
the file, the eq. S2 prior of this rake); the rod stops on the sample the detector alarms on.
The rake's CR/AV are the world's (`cr`, `av`): keep the explorer's `ExplorerConfig.cr` equal to
them, since its safety rule checks the band the spiral really sweeps.

What the explorer gets back (RakeOutcome): positions every `sample_spacing_m` of path actually
travelled (the 0-observations), the stop point, the alarm flag, the heading of the rod at the stop
(the jamming wedge faces it), and `collided`. Collisions are ground truth only and never feed the
decisions: a trace sample with gap <= 0 (contact, overtravel past an obstacle) or a broken rod, or a
penetration whose tip meets the top of an object (footprint within the rod radius, object top
above the commanded depth), which the simulator itself refuses.

Penetration uses `bed.penetrate` (fails above an object, outside the bed, too deep); a rake whose
start cannot be penetrated reports penetrated=False.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.jamming_detector.calibration import Calibration
from services.jamming_detector.core import Detector
from services.sim.ft_model import FTSensorModel
from services.sim.physics import ROD_RADIUS_M, GranularBed, simulate_trace
from services.sim.scene import Scene

from services.explorer.workflow import RakeOutcome

HEADING_SAMPLES = 4     # heading at the stop: displacement over the last few samples (noise-free path)


@dataclass
class RakeRecord:
    """Ground-truth diagnostics of one rake (benchmarks only; the explorer never sees them)."""
    start: tuple[float, float]
    goal: tuple[float, float]
    alarm: bool
    collided: bool
    samples: int
    scored_from_m: float | None       # path length at the first scored sample (the blind stretch)
    gap_at_stop_m: float              # rod surface to the nearest object at the stop (inf: none)
    contact_at_m: float | None        # path length at the first contact (None: none)
    path_xy: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))


class SimWorld:
    """RakeWorld over one persistent simulated bed, with the calibrated GP detector in the loop."""

    def __init__(self, scene: Scene, calibration: Calibration, *, mv: float | None = None, cr: float = 0.02,
                 av: float = 0.01, depth_m: float = 0.04, seed: int = 0, sample_spacing_m: float = 0.01,
                 planet: str | float = "earth", length_scaled_threshold: bool = True):
        if calibration.material != scene.material.name:
            raise ValueError(f"calibration is for {calibration.material!r}, the scene is {scene.material.name!r}")
        self.scene = scene
        self.calibration = calibration
        self.mv = calibration.mv_star if mv is None else float(mv)
        self.cr, self.av, self.depth_m = cr, av, depth_m
        self.seed = seed
        self.sample_spacing_m = sample_spacing_m
        self.bed = GranularBed(scene, seed=seed, planet=planet)
        self.detector_config = calibration.detector_config(cr, av, self.mv)
        self.length_scaled_threshold = length_scaled_threshold
        self.collisions = 0
        self.rakes = 0
        self.penetrations = 0
        self.path_m = 0.0
        self.sim_time_s = 0.0
        self.records: list[RakeRecord] = []

    # -- ground truth (diagnostics and collision counting only) --------------------------------
    def _tip_meets_an_object(self, xy) -> bool:
        return any(o.top_depth_m < self.depth_m and o.distance(float(xy[0]), float(xy[1])) <= ROD_RADIUS_M
                   for o in self.scene.objects)

    # -- RakeWorld ------------------------------------------------------------------------------
    def penetrate(self, xy) -> bool:
        self.penetrations += 1
        if self._tip_meets_an_object(xy):
            self.collisions += 1
        return self.bed.penetrate(float(xy[0]), float(xy[1]), self.depth_m)

    def rake(self, start, goal, kind: str = "spiral") -> RakeOutcome:
        self.rakes += 1
        start = (float(start[0]), float(start[1]))
        goal = (float(goal[0]), float(goal[1]))
        if self.bed._rod is None or math.dist(self.bed._rod, start) > 1e-6:
            # not in the GM at the start (a continuation after the arm lifted): penetrate there
            if not self.penetrate(start):
                return RakeOutcome(penetrated=False, alarm=False, stop_xy=start)
        cal = self.calibration
        det = Detector(cal.rake_config(kind, math.dist(start, goal), self.cr, self.av, self.mv)
                       if self.length_scaled_threshold else cal.detector_config(self.cr, self.av, self.mv))
        sensor = FTSensorModel(rate_hz=self.detector_config.fs, seed=self.seed * 100_003 + 7919 + self.rakes)
        tare = sensor.offset.copy()       # the held rod's reading before the rake
        first_scored: list[int] = []
        margin: list[float] = []


        def stop_when(i: int, t_s: float, w: np.ndarray) -> bool:
            d = det.update(math.hypot(w[0] - tare[0], w[1] - tare[1]), t_s)
            if d.trained and not first_scored:
                first_scored.append(i)
            if d.alarm:
                margin.append(d.score / d.threshold if d.threshold > 0 else math.nan)
            return d.alarm

        tr = simulate_trace(self.scene, kind, start, goal, self.mv, cr=self.cr, av=self.av, depth_m=self.depth_m,
                            fs=self.detector_config.fs, bed=self.bed, sensor=sensor, stop_when=stop_when)
        xy = np.column_stack([tr.x_m, tr.y_m])
        alarm = tr.stopped_index is not None
        touching = (tr.gap_m <= 0.0) | tr.contact
        collided = bool(touching.any() or tr.broken_index is not None)
        self.collisions += int(collided)
        steps = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
        s = np.concatenate([[0.0], np.cumsum(steps)])
        self.path_m += float(s[-1])
        self.sim_time_s += float(tr.t_s[-1]) if len(tr) else 0.0
        marks = np.arange(0.0, s[-1] + 1e-12, self.sample_spacing_m)
        idx = np.minimum(np.searchsorted(s, marks), len(xy) - 1)
        k0 = max(0, len(xy) - 1 - HEADING_SAMPLES)
        d = xy[-1] - xy[k0]
        n = float(np.hypot(*d))
        heading = (float(d[0] / n), float(d[1] / n)) if n > 1e-9 else None
        self.records.append(RakeRecord(start, goal, alarm, collided, len(tr),
                                       float(s[first_scored[0]]) if first_scored else None,
                                       float(tr.gap_m[-1]),
                                       float(s[np.argmax(touching)]) if touching.any() else None, xy))
        return RakeOutcome(penetrated=True, alarm=alarm, stop_xy=(float(xy[-1, 0]), float(xy[-1, 1])),
                           path_xy_samples=[(float(a), float(b)) for a, b in xy[idx]], collided=collided,
                           heading=heading, alarm_margin=margin[0] if alarm and margin else None)
