"""GRAINS jamming detector: periodic-GP z-score detector core, GP engines and offline calibration.

Pure library (numpy/scipy/sklearn, never zenoh); the detector service and the CLI wrap it.
    core         Detector (hot path + split refit API), DetectorConfig, Decision, run_trace
    engines      GPEngine protocol, FourierPeriodicEngine ("fast"), SklearnEngine ("sklearn")
    calibration  calibrate() -> Calibration (Table 2), JSON save/load
    csvio        read_force_csv (t_s, fx_N, fy_N)
    synthetic    synthetic periodic force traces for tests and benches
    bench        `grains bench gp`
"""
from services.jamming_detector.calibration import Calibration, CalibrationRow, CalibrationRun, calibrate, format_table
from services.jamming_detector.core import Decision, Detector, DetectorConfig, Prediction, TraceResult, run_trace
from services.jamming_detector.engines import (FourierPeriodicEngine, GPEngine, Hyper, HyperBounds, SklearnEngine,
                                               make_engine)

__all__ = ["Calibration", "CalibrationRow", "CalibrationRun", "calibrate", "format_table", "Decision", "Detector",
           "DetectorConfig", "Prediction", "TraceResult", "run_trace", "FourierPeriodicEngine", "GPEngine", "Hyper",
           "HyperBounds", "SklearnEngine", "make_engine"]
