"""Exact offline replay of the live detector from a recording: the same decisions it made live.

Pure (no zenoh): reads a bag with shared/bag.py and runs the detector core. Live, refits run in a
background thread, so which prediction scores which sample depends on timing; the service therefore
records its schedule (shared/messages.py DetectorRake, DetectorRefit):
  * per rake: its DetectorConfig, the first wrench sample fed (time origin) and, at the end, the
    last sample fed and the stop it sent;
  * per refit: the sample after which its training window was taken and the sample before whose
    scoring its prediction was installed (plus the fitted and warm-start hyperparameters).
The replay builds a Detector from the recorded config, feeds the recorded wrench samples of the rake
in arrival order exactly as the service does (f_xy, NaN when the header says invalid; t = sample_ns
minus the first sample's), takes each window where the core asks for one (it must be where live took
it), fits it at once and installs the prediction at the recorded sample. A fit is a deterministic
function of the window and its warm start, and the warm start is the previous installed fit, so the
same installs give the same hyperparameters; both are compared with the recorded ones and any
difference is reported (`mismatches`), as is a window taken elsewhere than live (a changed core).

Deterministic fits: multi-threaded BLAS sums in a thread-count dependent order, and the optimiser
amplifies the last-bit differences (docs/detector.md, "Replay"). So every refit, live (the service's
worker) and offline, runs through `deterministic_refit`: single-threaded BLAS for the whole fit and
prediction. The same CPU kernel is still assumed (another OpenBLAS architecture path may round
differently): `hyper="recorded"` replays with the recorded hyperparameters instead of re-optimising
(the GP posterior on the same window at the same hyper), which agrees to ~1e-12 on any machine.

Decision = the first alarm: the sample (index in the rake, sensor_seq, t) and its z; `same_as_live`
when the alarm sample is the live one and z and the rake's max score agree within 1e-9.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from typing import Literal

from services.jamming_detector.core import Detector, DetectorConfig, Prediction, TrainingWindow
from shared.messages import STOP_REASON_ALARM
from services.jamming_detector.engines import Hyper

REASON_ALARM = STOP_REASON_ALARM      # the live service's stop reason for an alarm
Z_TOLERANCE = 1e-9
# Refits on another CPU kernel differ in their last bits (docs/detector.md, "Replay"); decisions
# (alarm sample, z to 1e-9) still agree.
HYPER_RTOL = 1e-6


def preload_fit_libraries() -> None:
    """Import what a refit needs (scipy's BLAS and optimiser, threadpoolctl) ahead of the first one:
    loaded at the first rake's first fit, they cost ~0.45 s while the sim waits on the held acks."""
    import scipy.linalg  # noqa: F401
    import scipy.optimize  # noqa: F401
    import threadpoolctl  # noqa: F401


def deterministic_refit(det: Detector, window: TrainingWindow) -> Prediction | None:
    """`det.refit(window)` with one BLAS / OpenMP thread, whatever the process set (thread-safe
    enough for one refit thread: the limit is process-wide, and the hot path does no BLAS)."""
    preload_fit_libraries()     # scipy's own BLAS must be loaded before every loaded one is limited
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return det.refit(window)


def decision_score(d, config: DetectorConfig) -> float:
    """The score of a scored sample that max_z reports (z, |z| if two-sided), live and offline alike."""
    return abs(d.z) if config.two_sided else d.z


def config_to_dict(config: DetectorConfig) -> dict:
    """A DetectorConfig as JSON-ready data (init_hyper as a dict)."""
    return asdict(config)


def config_from_dict(data: dict) -> DetectorConfig:
    """The DetectorConfig recorded by config_to_dict (fields unknown to this core are ignored)."""
    known = {f.name for f in fields(DetectorConfig)}
    kw = {k: v for k, v in data.items() if k in known}
    if kw.get("init_hyper") is not None:
        kw["init_hyper"] = Hyper.from_dict(kw["init_hyper"])
    return DetectorConfig(**kw)


@dataclass(frozen=True)
class Sample:
    """A wrench sample as the detector sees it."""
    seq: int            # sensor_seq
    sample_ns: int
    f_xy: float
    valid: bool


@dataclass
class LiveRake:
    """What a recording holds about one rake of the live detector."""
    rake_id: int | None
    start: object                       # DetectorRake, state "started"
    end: object | None = None           # DetectorRake, state "ended" (None: the recording stops first)
    refits: list = field(default_factory=list)      # DetectorRefit, in order
    samples: list[Sample] = field(default_factory=list)
    command: object | None = None       # the RakeCommand of this rake id, if recorded
    calibration: object | None = None   # the last CalibrationInfo before the rake started

    @property
    def live_alarm(self) -> tuple[int, float | None] | None:
        e = self.end
        if e is None or e.stop_reason != REASON_ALARM or e.stop_seq is None:
            return None
        return e.stop_seq, e.stop_z


@dataclass
class ReplayResult:
    rake_id: int | None
    alarm_index: int | None
    alarm_seq: int | None
    alarm_t_s: float | None
    alarm_z: float | None
    max_z: float                      # NaN: nothing scored
    threshold: float
    n_samples: int
    n_scored: int
    refits: int
    live_alarm_seq: int | None
    live_alarm_z: float | None
    live_max_z: float | None
    same_as_live: bool
    mismatches: list[str] = field(default_factory=list)
    trace: dict | None = None         # replay_rake(trace=True): per-sample arrays for plots

    def as_json(self) -> dict:
        """The `grains detect --json` answer."""
        finite = math.isfinite(self.max_z)
        return {"alarm": self.alarm_index is not None, "alarm_index": self.alarm_index, "alarm_t_s": self.alarm_t_s,
                "max_z": self.max_z if finite else None, "threshold": self.threshold,
                "live_alarm_seq": self.live_alarm_seq, "same_as_live": self.same_as_live,
                "rake_id": self.rake_id, "alarm_seq": self.alarm_seq, "alarm_z": self.alarm_z,
                "mismatches": self.mismatches}


class ReplayError(ValueError):
    """A recording that cannot be replayed as asked (no detector records, unknown rake)."""


# --- reading ----------------------------------------------------------------------------------------------
REPLAY_TOPICS = ("wrench", "detector_rake", "detector_refit", "rake_cmd", "calibration")


def load_live_rakes(path: str | Path) -> list[LiveRake]:
    """Every rake the live detector recorded in `path`, with the wrench samples it was fed."""
    from shared.bag import iter_messages

    samples: list[Sample] = []
    rakes: list[LiveRake] = []
    positions: list[int] = []             # wrench samples read when each rake's start record came
    commands: dict[int, object] = {}
    calibration = None
    for _key, _log_ns, msg in iter_messages(path, REPLAY_TOPICS):
        name = type(msg).__name__
        if name == "WrenchSample":
            samples.append(Sample(msg.sensor_seq, msg.sample_ns, msg.f_xy, msg.header.valid))
        elif name == "DetectorRake" and msg.state == "started":
            rakes.append(LiveRake(msg.rake_id, msg, command=commands.get(msg.rake_id), calibration=calibration))
            positions.append(len(samples))
        elif name == "DetectorRake":
            r = next((x for x in reversed(rakes) if x.rake_id == msg.rake_id and x.end is None), None)
            if r is not None:
                r.end = msg
        elif name == "DetectorRefit":
            r = next((x for x in reversed(rakes) if x.rake_id == msg.rake_id), None)
            if r is not None:
                r.refits.append(msg)
        elif name == "RakeCommand":
            commands[msg.rake_id] = msg
        elif name == "CalibrationInfo":
            calibration = msg
    by_seq: dict[int, list[int]] = {}
    for i, smp in enumerate(samples):
        by_seq.setdefault(smp.seq, []).append(i)
    starts = []
    for r, pos in zip(rakes, positions):
        # The start record and the first sample race each other to the logger: take the
        # occurrence of first_seq nearest to where the record was logged (a sensor counter may restart).
        found = by_seq.get(r.start.first_seq, [])
        starts.append(min(found, key=lambda i: abs(i - pos)) if found else None)
    for k, (r, i0) in enumerate(zip(rakes, starts)):
        if i0 is None:
            continue
        limit = next((i for i in starts[k + 1:] if i is not None and i > i0), len(samples))
        for smp in samples[i0:limit]:
            if smp.sample_ns >= r.start.start_ns:
                r.samples.append(smp)
            if r.end is not None and smp.seq == r.end.last_seq:
                break
    return rakes


def load_rake(path: str | Path, rake_id: int | None = None) -> LiveRake:
    """The recorded rake `rake_id` (None: the only rake of the recording)."""
    rakes = load_live_rakes(path)
    if not rakes:
        raise ReplayError(f"{path}: no detector_rake records (not recorded by a detector that logs its "
                          f"schedule, or no rake was scored)")
    if rake_id is None:
        ids = sorted({str(r.rake_id) for r in rakes})
        if len(rakes) > 1:
            raise ReplayError(f"{path}: {len(rakes)} rakes recorded ({', '.join(ids)}): choose one with --rake-id")
        chosen = rakes[0]
    else:
        matching = [r for r in rakes if r.rake_id == rake_id]
        if not matching:
            ids = ", ".join(sorted({str(r.rake_id) for r in rakes}))
            raise ReplayError(f"{path}: no detector record of rake {rake_id} (recorded: {ids})")
        chosen = matching[-1]
    if not chosen.samples:
        raise ReplayError(f"{path}: the wrench samples of rake {chosen.rake_id} are not in the recording")
    return chosen


# --- replay -------------------------------------------------------------------------------------------------
def _hyper_differs(a: dict | None, b: dict | None) -> bool:
    if a is None or b is None:
        return (a is None) != (b is None)
    return any(not math.isclose(float(a[k]), float(b.get(k, math.nan)), rel_tol=HYPER_RTOL, abs_tol=0.0)
               for k in a)


def _consistency(live: LiveRake, cfg: DetectorConfig) -> list[str]:
    """The recorded config against the rake command and the calibration in force."""
    notes = []
    cmd = live.command
    if cmd is not None:
        for name in ("cr", "av", "mv"):
            if not math.isclose(getattr(cmd, name), getattr(live.start, name), rel_tol=1e-12):
                notes.append(f"rake command {name} {getattr(cmd, name):g} != detector's {getattr(live.start, name):g}")
    cal = live.calibration
    if cal is not None:
        for name, value in (("train_window", cfg.train_window), ("horizon", cfg.horizon)):
            if not math.isclose(getattr(cal, name), value, rel_tol=1e-12):
                notes.append(f"calibration {name} {getattr(cal, name)} != the rake's {value}")
        # a rake gets its MV row's threshold, raised for a rake longer than the rake span
        # (Calibration.detector_config): never below the row's (the file's for an uncalibrated MV)
        mv = live.start.mv
        row = next((r for r in cal.rows if abs(r.mv - mv) < 1e-9 and r.threshold is not None), None)
        floor = row.threshold if row is not None else cal.threshold
        if cfg.threshold < floor * (1 - 1e-12):
            notes.append(f"calibration threshold {floor} at MV {mv:g} > the rake's {cfg.threshold}")
    return notes


def replay_rake(live: LiveRake, hyper: Literal["refit", "recorded"] = "refit", trace: bool = False) -> ReplayResult:
    """Run the detector over the rake's recorded samples on the live refit schedule. hyper="refit":
    every window is fitted again (the optimiser reproduced); "recorded": the prediction of each window
    at the hyperparameters live fitted (no optimisation; needs them in the refit records).
    trace=True keeps every decision (t_s, x, mu, sigma, z, score) in `ReplayResult.trace`, for plots."""
    cfg = config_from_dict(live.start.config)
    det = Detector(cfg)
    # the posterior at given hyperparameters: the same model, optimisation off
    fixed = Detector(replace(cfg, optimize=False, init_hyper=cfg.init_hyper or Hyper(1.0, 1.0, 1.0, 1.0, 1.0)),
                     det.engine)
    mismatches = _consistency(live, cfg)
    expected = list(live.refits)
    pending = None                        # (record, prediction) awaiting its install sample
    t0 = live.start.t0_ns
    live_stop_seq = live.end.stop_seq if live.end is not None else None
    alarm = None
    alarm_seq = None
    max_stat = -math.inf
    n_scored = 0
    fed = 0
    decisions: list | None = [] if trace else None
    for s in live.samples:
        if pending is not None and s.seq == pending[0].installed_seq:
            rec, pred = pending
            pending = None
            det.install(pred)
            if (pred is not None) != rec.ok:
                mismatches.append(f"refit {rec.refit}: live fit {'succeeded' if rec.ok else 'failed'}, replay's "
                                  f"{'succeeded' if pred is not None else 'failed'}")
            elif pred is not None and _hyper_differs(rec.hyper, pred.hyper.as_dict()):
                mismatches.append(f"refit {rec.refit}: fitted hyper differs from live "
                                  f"({pred.hyper.as_dict()} vs {rec.hyper})")
        d = det.observe(s.f_xy if s.valid else math.nan, (s.sample_ns - t0) / 1e9)
        fed += 1
        if decisions is not None:
            decisions.append(d)
        if d.trained:
            n_scored += 1
            max_stat = max(max_stat, decision_score(d, cfg))
        if d.alarm:
            alarm, alarm_seq = d, s.seq
            break                         # live, the stop ends the feeding
        if s.seq == live_stop_seq:
            break
        if det.needs_refit():
            window = det.take_window()
            rec = expected[0] if expected else None
            if rec is not None and rec.window_end_seq == s.seq:
                expected.pop(0)
                if _hyper_differs(rec.init_hyper, window.init_hyper.as_dict() if window.init_hyper else None):
                    mismatches.append(f"refit {rec.refit}: warm start differs from live")
                if hyper == "recorded" and rec.ok and rec.hyper is not None:
                    at = TrainingWindow(window.t, window.y, window.end_seq, Hyper.from_dict(rec.hyper))
                    pending = (rec, deterministic_refit(fixed, at))
                else:
                    pending = (rec, deterministic_refit(det, window))
            elif rec is not None:
                mismatches.append(f"replay took a window after sample {s.seq}, live after {rec.window_end_seq}: "
                                  f"schedules diverge from here")
                expected.clear()
            # no record left: live never installed this window (the rake ended first)
    if expected:
        mismatches.append(f"{len(expected)} live refit(s) not reproduced (first window after sample "
                          f"{expected[0].window_end_seq})")
    if live.end is not None and alarm is None and fed != live.end.n_samples:
        mismatches.append(f"replay fed {fed} samples, live {live.end.n_samples} (samples missing from the recording?)")
    live_alarm = live.live_alarm
    live_max = live.end.max_z if live.end is not None else None
    max_z = max_stat if n_scored else math.nan
    same = (alarm_seq == (live_alarm[0] if live_alarm else None)
            and _close(alarm.z if alarm else None, live_alarm[1] if live_alarm else None)
            and (live.end is None or _close(max_z if n_scored else None, live_max)))
    return ReplayResult(
        rake_id=live.rake_id, alarm_index=alarm.index if alarm else None, alarm_seq=alarm_seq,
        alarm_t_s=alarm.t_s if alarm else None, alarm_z=alarm.z if alarm else None, max_z=max_z,
        threshold=cfg.threshold, n_samples=fed, n_scored=n_scored, refits=det.n_refits,
        live_alarm_seq=live_alarm[0] if live_alarm else None, live_alarm_z=live_alarm[1] if live_alarm else None,
        live_max_z=live_max, same_as_live=bool(same), mismatches=mismatches,
        trace=None if decisions is None else {k: [getattr(d, k) for d in decisions]
                                              for k in ("t_s", "x", "mu", "sigma", "z", "score")})


def _close(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return abs(a - b) <= Z_TOLERANCE


def replay_bag(path: str | Path, rake_id: int | None = None,
               hyper: Literal["refit", "recorded"] = "refit") -> ReplayResult:
    """load_rake + replay_rake."""
    return replay_rake(load_rake(path, rake_id), hyper)
