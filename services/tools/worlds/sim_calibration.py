"""Offline calibration in the simulator (paper Fig. 3-A, Table 2): rake the object-free sample container.

`calibrate_in_sim(material, ...)` rakes the `sample_container` scene (services/sim/scenes), filled
with `material`, along spiral paths (CR 0.02 m, AV 0.01 m, 4 cm deep) at MV 0.2 .. 0.7, in-process
with the simulator library, and hands the traces to `calibration.calibrate` (the same code that
calibrates recorded CSV rakes). Pure: no zenoh, no processes.

Rake lengths (the scene's own suggested rakes are ~70 s each, too short for a 2000-sample window
at low MV): every MV gets at least `min_scored` scored samples (default CALIBRATION_RAKE_SPANS = 24
online rake spans of 2000 samples: the threshold is an extreme quantile of the max over a rake, and
its tail model needs a few hundred excursions), spread over CALIBRATION_FILLS = 8 fills of the
container: beds differ more than one bed's lanes do, and a threshold from one fill does not hold on
the next (docs/falsealarm.md, seventeenth session). A pass along one lane may be at most
`MAX_LANE_M` long (the container keeps >= 10 cm between a spiral and its walls, because the
simulator's failure wedge feels walls like objects); when one pass cannot give enough samples, the
MV gets several passes in parallel lanes, each a separate run with its own start transient (pooled
by `calibrate`), and when one container's MAX_LANES lanes are not enough, the container is
refilled (a fresh bed) for the next lanes. Each MV rakes its own freshly prepared containers (their
own bed seeds), like re-filling the sample container between MVs, so one MV's wake never disturbs
another's. Calibration time is a one-off on the rover, cheap in the sim. The F/T sensor is tared at the start of every pass (offset of the held rod), as
ft_reader does on the rover.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from services.jamming_detector.calibration import (CALIBRATION_SCORE_WINDOW, DEFAULT_ALPHA, DEFAULT_RAKE_SPAN,
                                                   DEFAULT_SCORE_PATH_MM, DEFAULT_SCORE_PATH_XI, Calibration,
                                                   CalibrationRun, WarmStart, calibrate)
from services.jamming_detector.core import DEFAULT_MIN_CONSECUTIVE, DetectorConfig, PeriodSizing
from shared.trajectory import FS_FT_HZ, period_prior_samples, revolution_length_m, speed_m_s

CALIBRATION_MVS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
CAL_CR_M = 0.02
CAL_AV_M = 0.01
CAL_DEPTH_M = 0.04
SCENE = "sample_container"
LANE_X0_M = 0.12          # lanes start 12 cm from the x_min wall ...
MAX_LANE_M = 0.36         # ... and end >= 10 cm before x_max (bed 0.62 m, spiral reaches goal + CR)
LANE_Y0_M = 0.10
LANE_PITCH_M = 0.075      # a CR 0.02 spiral sweeps 4 cm sideways; its loosened band ~1 cm more
MAX_LANES = 6             # y 0.10 .. 0.475 (+4 cm sweep): >= 10 cm from the y_max wall
CALIBRATION_RAKE_SPANS = 24
CALIBRATION_FILLS = 8


def rake_samples(length_m: float, mv: float, cr: float = CAL_CR_M, av: float = CAL_AV_M,
                 fs: float = FS_FT_HZ) -> int:
    """Samples of a spiral rake advancing length_m (revolutions x revolution length / speed)."""
    return int(length_m / av * revolution_length_m(cr, av) / speed_m_s(mv) * fs)


def plan_passes(mv: float, needed_per_mv: int, overhead: int, fs: float = FS_FT_HZ,
                min_passes: int = 1) -> tuple[int, float]:
    """(number of passes, lane length) giving >= needed_per_mv scored samples at this MV,
    in at least min_passes passes."""
    full = rake_samples(MAX_LANE_M, mv, fs=fs) - overhead
    if full <= 0:
        raise ValueError(f"MV {mv:g}: a {MAX_LANE_M} m pass is shorter than the {overhead}-sample "
                         f"start skip + training window")
    passes = max(1, min_passes, math.ceil(needed_per_mv / full))
    per_pass = math.ceil(needed_per_mv / passes) + overhead + 50      # a little slack for the end stop
    length = MAX_LANE_M
    while length > 0.01 and rake_samples(length - 0.005, mv, fs=fs) >= per_pass:
        length -= 0.005
    return passes, round(length, 3)


def fill_count(passes: int, fills: int) -> int:
    """Fills the passes go round: `fills`, more when a fill would need over MAX_LANES lanes."""
    return max(1, fills, math.ceil(passes / MAX_LANES))


def rake_container(material: str, mv: float, *, passes: int, length_m: float, planet: str | float = "earth",
                   seed: int = 0, fs: float = FS_FT_HZ, fills: int = 1) -> list[CalibrationRun]:
    """Object-free spiral passes at one MV in freshly prepared containers of `material`: the passes
    go round `fills` fills (more when a fill would need over MAX_LANES lanes), lane by lane; the
    first fill's seed is the one earlier versions used."""
    from services.sim.ft_model import FTSensorModel
    from services.sim.physics import GranularBed, simulate_trace
    from services.sim.scene import load_scene

    scene = load_scene(SCENE).with_material(material)
    fills = fill_count(passes, fills)
    beds: dict[int, tuple[int, object]] = {}
    runs = []
    for k in range(passes):
        lane, fill = divmod(k, fills)
        if fill not in beds:
            key = [seed, int(round(mv * 1000))] + ([fill] if fill else [])
            bed_seed = int(np.random.SeedSequence(key).generate_state(1)[0])
            beds[fill] = (bed_seed, GranularBed(scene, seed=bed_seed, planet=planet))
        bed_seed, bed = beds[fill]
        y = LANE_Y0_M + lane * LANE_PITCH_M
        sensor = FTSensorModel(rate_hz=fs, seed=bed_seed + 7919 + lane)
        tare = sensor.offset.copy()
        tr = simulate_trace(scene, "spiral", (LANE_X0_M, y), (LANE_X0_M + length_m, y), mv, cr=CAL_CR_M,
                            av=CAL_AV_M, depth_m=CAL_DEPTH_M, fs=fs, planet=planet, bed=bed, sensor=sensor)
        f_xy = np.hypot(tr.fx_N - tare[0], tr.fy_N - tare[1])
        if tr.contact.any():
            raise RuntimeError(f"calibration pass {k} at MV {mv:g} touched a wall or object: scene too small")
        runs.append(CalibrationRun(mv=mv, t_s=tr.t_s, f_xy=f_xy,
                                   source=f"sim:{SCENE}[{material}] mv{mv:g} lane{lane} {length_m:g}m seed{bed_seed}"))
    return runs


def calibration_overhead(mv: float, *, sizing: PeriodSizing | None = None, train_window: int | None = None,
                         horizon: int | None = None, refit_every: int | None = None, fs: float = FS_FT_HZ) -> int:
    """Most unscored samples at the start of a calibration pass at this MV (largest skip + window)."""
    if sizing is not None and train_window is None and horizon is None and refit_every is None:
        cfg = DetectorConfig(threshold=1.0, period_prior_s=1.0,
                             **sizing.samples(period_prior_samples(CAL_CR_M, CAL_AV_M, mv, fs)))
    else:
        h = horizon or 1000
        cfg = DetectorConfig(threshold=1.0, period_prior_s=1.0, train_window=train_window or 2000, horizon=h,
                             refit_every=min(refit_every or h, h))
    return cfg.max_skip + cfg.train_window


def calibrate_in_sim(material: str, planet: str | float = "earth", seed: int = 0, *,
                     train_window: int | None = None, horizon: int | None = None,
                     sizing: PeriodSizing | None = None, warm_start: WarmStart | None = None,
                     mvs: tuple[float, ...] = CALIBRATION_MVS, min_scored: int | None = None,
                     refit_every: int | None = None, min_consecutive: int = DEFAULT_MIN_CONSECUTIVE,
                     two_sided: bool = False, threshold_margin: float = 0.0, trend: bool = True,
                     engine: str = "fast", fs: float = FS_FT_HZ, score_window: int = CALIBRATION_SCORE_WINDOW,
                     score_path_mm: float | None = DEFAULT_SCORE_PATH_MM,
                     score_path_xi: float | None = DEFAULT_SCORE_PATH_XI,
                     threshold_rule: str = "evt", mv_rule: str = "tied_slowest", alpha: float = DEFAULT_ALPHA,
                     rake_span: int = DEFAULT_RAKE_SPAN, fills: int = CALIBRATION_FILLS,
                     progress: Callable[[str], None] | None = None) -> Calibration:
    """Table 2 for `material` from simulated object-free rakes (see the module docstring)."""
    from services.sim.materials import get_material

    get_material(material)                  # unknown material: ValueError before any work
    needed = min_scored if min_scored is not None else CALIBRATION_RAKE_SPANS * rake_span
    runs: list[CalibrationRun] = []
    for mv in mvs:
        overhead = calibration_overhead(mv, sizing=sizing, train_window=train_window, horizon=horizon,
                                        refit_every=refit_every, fs=fs)
        passes, length = plan_passes(mv, needed, overhead, fs, min_passes=fills)
        if progress:
            progress(f"{material} MV {mv:g}: raking {passes} pass(es) of {length:g} m "
                     f"(~{rake_samples(length, mv, fs=fs)} samples each) in {min(fill_count(passes, fills), passes)} fill(s)")
        runs += rake_container(material, mv, passes=passes, length_m=length, planet=planet, seed=seed, fs=fs,
                               fills=fills)
    return calibrate(runs, CAL_CR_M, CAL_AV_M, fs=fs, train_window=train_window, horizon=horizon,
                     refit_every=refit_every, sizing=sizing, warm_start=warm_start, min_consecutive=min_consecutive, two_sided=two_sided,
                     threshold_margin=threshold_margin, trend=trend, material=material, engine=engine,
                     score_window=score_window, score_path_mm=score_path_mm, score_path_xi=score_path_xi,
                     threshold_rule=threshold_rule, mv_rule=mv_rule, alpha=alpha,
                     rake_span=rake_span, progress=progress)
