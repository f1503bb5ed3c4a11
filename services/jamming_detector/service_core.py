"""The jamming detector service's pure core: arming, calibration uploads, and the per-rake runner
that feeds the online detector (core.Detector), stops the arm and records the replay schedule.

No bus, no zenoh: services/jamming_detector/main.py wires the callbacks to the bus and hands the core
one publish function per output (`Outputs`). Threads: bus callbacks call `on_rake_cmd`,
`on_probe_state`, `on_wrench` (the hot path: Detector.observe is O(1), no fit; it also installs landed
predictions and takes training windows, the Detector's one-thread contract) and
`on_calibration_upload`; one worker thread runs `run_refits(stop)`. Every deadline and lag is on the
service clock (the sim clock in the sim).

Per rake: the RAKING transition starts a fresh Detector with the calibration's config for the rake's
CR/AV/MV (from its RakeCommand) and scored span; an end state ends it. The DetectorRake records
(started / ended) and one DetectorRefit per installed refit are the schedule `grains detect --bag`
replays exactly (replay.py). On an alarm the stop goes out first, then the JammingAlarm.

Calibration upload (`on_calibration_upload`): validated (calibration_store.validate_calibration), saved
atomically as calibration_dir/<material>.json, then installed (armed, CalibrationInfo published); a
rejected upload leaves the calibration in force; the outcome is logged and carried by every
DetectorStatus (`upload`). Validation and the fsynced save run outside the hot path's lock.

Fail-safe: when no prediction covers the current sample (the horizon ran out before a refit landed)
the core sends a stop with reason "detector_behind" instead of letting the arm rake blind; the first
prediction must land within one horizon of its window likewise. To make that rare when the sim runs
faster than real time, FlowAcks are held while a refit is in flight and fewer than `hold_margin`
samples of the horizon are left (or no prediction is installed yet). Before the first window is
trained nothing is scored (the start transient never alarms).
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from services.jamming_detector.calibration import Calibration
from services.jamming_detector.calibration_store import CalibrationRejected, save_atomically, validate_calibration
from services.jamming_detector.core import Detector, DetectorConfig, Prediction
from services.jamming_detector.replay import config_to_dict, decision_score, deterministic_refit, preload_fit_libraries
from shared.clock import Clock
from shared.messages import STOP_REASON_ALARM
from shared.messages import (CalibrationInfo, CalibrationUpload, DetectorRake, DetectorRefit, DetectorStatus, FlowAck,
                             JammingAlarm, ProbeState, RakeCommand, RakeState, StopCommand, WrenchSample)

log = logging.getLogger("grains.jamming_detector")

CONSUMER = "jamming_detector"        # the FlowAck consumer name (the service's)
END_STATES = (RakeState.STOPPED, RakeState.RETRACTING, RakeState.IDLE, RakeState.FAULT)
REASON_ALARM = STOP_REASON_ALARM
REASON_BEHIND = "detector_behind"


@dataclass(frozen=True)
class Settings:
    material: str = "sand"
    calibration_dir: str = "deploy/calibration"
    calibration: str | None = None    # a calibration file that overrides calibration_dir/<material>.json
    ack_every: int = 8                # FlowAck every N wrench samples
    hold_margin: int = 128            # hold acks while a refit is in flight and fewer horizon samples are left


@dataclass(frozen=True)
class Outputs:
    """One publish function per output key."""
    stop: Callable[[StopCommand], object]
    alarm: Callable[[JammingAlarm], object]
    status: Callable[[DetectorStatus], object]
    calibration: Callable[[CalibrationInfo], object]
    rake: Callable[[DetectorRake], object]
    refit: Callable[[DetectorRefit], object]
    ack: Callable[[FlowAck], object]


@dataclass
class RakeRun:
    """The detector's state for one rake."""
    rake_id: int | None
    detector: Detector
    config: DetectorConfig
    cr: float
    av: float
    mv: float
    material: str = ""
    calibration_created: str = ""
    note: str = ""
    t0_ns: int | None = None          # sample_ns of the first sample (detector time origin)
    start_ns: int = 0                 # stamp of the RAKING transition: earlier samples are not this rake's
    n_seen: int = 0                   # samples fed to the detector
    coverage_end: int | None = None   # n_seen up to which the current / in-flight prediction covers
    take_n: int = 0                   # n_seen when the in-flight window was taken
    take_ns: int = 0
    take_seq: int = 0                 # sensor_seq of the sample after which it was taken
    take_init_hyper: dict | None = None
    first_seq: int | None = None      # sensor_seq of the first sample fed
    last_seq: int | None = None       # ... and of the last one
    stop_seq: int | None = None
    stop_z: float | None = None
    max_stat: float | None = None     # largest score of the rake
    ended: bool = False               # the "ended" DetectorRake record is out
    in_flight: bool = False
    stopped: str = ""                 # reason of the stop sent in this rake ("" = none)
    last_z: float | None = None
    refit_lags: list = field(default_factory=list)


class DetectorServiceCore:
    def __init__(self, settings: Settings, clock: Clock, out: Outputs, counters: dict | None = None):
        self.settings, self.clock, self.out = settings, clock, out
        self.counters = counters if counters is not None else {}
        self._lock = threading.RLock()
        self._upload_lock = threading.Lock()   # one upload at a time: the file saved is the one in force
        self.upload = ""
        self.calibration: Calibration | None = None
        self.armed = False
        self.detail = self.reason = ""
        self._commands: dict[int, RakeCommand] = {}
        self.rake: RakeRun | None = None
        self.probe: ProbeState | None = None
        self._last_seq = 0
        self._acked_seq = 0
        self._acks_held = False
        self._landed: tuple[Detector, Prediction | None, float] | None = None
        self._jobs: queue.Queue = queue.Queue()
        self.counters.update(samples=0, rake_samples=0, scored=0, alarms=0, stops=0, behind_stops=0, refits=0,
                             refit_failures=0, refit_ms_last=0.0, refit_ms_max=0.0, refit_lag_samples_max=0,
                             refit_lag_ms_max=0.0, acks_held=0, rakes=0, uploads_accepted=0, uploads_rejected=0)
        self._load_calibration()

    def start(self) -> None:
        """Once the bus is wired: the calibration in force and a first status."""
        if self.calibration is not None:
            self.out.calibration(self._calibration_info())
        self._publish_status()

    def _calibration_path(self) -> Path:
        a = self.settings
        return Path(a.calibration) if a.calibration else Path(a.calibration_dir) / f"{a.material}.json"

    def _load_calibration(self) -> None:
        path = self._calibration_path()
        material = self.settings.material
        try:
            cal = Calibration.load(path)
        except FileNotFoundError:
            self._disarm(f"no calibration for material {material!r}: {path} not found "
                         f"(run `grains calibrate --material {material}`)")
            return
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self._disarm(f"calibration {path} unusable: {exc}")
            return
        if cal.material != material:
            self._disarm(f"calibration {path} is for {cal.material!r}, not {material!r}")
            return
        self._arm(cal)
        log.info("%s (%s)", self.detail, path)

    def _arm(self, cal: Calibration) -> None:
        self.calibration = cal
        self.armed = True
        self.detail = self.reason = (f"armed: {cal.material} MV* {cal.mv_star:g} T* {cal.t_star:.0f} "
                                     f"threshold {cal.threshold:.2f}")

    def _disarm(self, why: str) -> None:
        self.calibration = None
        self.armed = False
        self.detail = self.reason = f"not armed: {why}"
        log.warning("%s", self.detail)          # once: the calibration is loaded once, at start

    def _calibration_info(self) -> CalibrationInfo:
        return self.calibration.info()

    # --- calibration upload (bus thread) -----------------------------------------------------------------
    def on_calibration_upload(self, up: CalibrationUpload) -> None:
        # Validation and the fsynced save run outside self._lock: the wrench hot path never waits on a disk.
        with self._upload_lock:
            self._install_upload(up)

    def _install_upload(self, up: CalibrationUpload) -> None:
        who = f"calibration upload {up.upload_id}" + (f" from {up.requester}" if up.requester else "")
        try:
            if up.material != self.settings.material:
                raise CalibrationRejected(f"upload is for material {up.material!r}, this detector senses "
                                          f"{self.settings.material!r}")
            cal = validate_calibration(up.calibration, self.settings.material)
            path = save_atomically(cal, self.settings.calibration_dir)
        except (CalibrationRejected, OSError) as exc:
            why = f"cannot save: {exc}" if isinstance(exc, OSError) else str(exc)
            with self._lock:
                self.upload = f"{who} rejected: {why}"
                self.counters["uploads_rejected"] += 1
                log.warning("%s (the calibration in force is unchanged)", self.upload)
                self._publish_status()
            return
        with self._lock:
            self._arm(cal)
            self.upload = f"{who} accepted: saved {path}"
            self.counters["uploads_accepted"] += 1
            log.info("%s; %s", self.upload, self.detail)
            if self.settings.calibration:
                log.warning("--calibration %s overrides %s at the next start", self.settings.calibration, path)
            self.out.calibration(self._calibration_info())
            self._publish_status()

    # --- rake bookkeeping (bus threads) -----------------------------------------------------------------
    def on_rake_cmd(self, cmd: RakeCommand) -> None:
        with self._lock:
            self._commands[cmd.rake_id] = cmd
            while len(self._commands) > 16:               # only the latest few are ever needed
                self._commands.pop(next(iter(self._commands)))
        if self.calibration is not None:
            self.out.calibration(self._calibration_info())

    def on_probe_state(self, st: ProbeState) -> None:
        with self._lock:
            self.probe = st
            rake = self.rake
            if st.state == RakeState.RAKING and (rake is None or rake.rake_id != st.rake_id):
                self._start_rake(st)
            elif rake is not None and st.state in END_STATES and st.rake_id in (None, rake.rake_id):
                self.rake = None
                self._release_held_acks()   # the sim may be held for a fit nobody needs now
                self._publish_rake_end(rake)
                self._publish_status(rake)

    def _start_rake(self, st: ProbeState) -> None:
        cal = self.calibration
        if cal is None:
            return                      # not armed: the arm should not be raking; nothing to score with
        cmd = self._commands.get(st.rake_id) if st.rake_id is not None else None
        if cmd is not None:
            cr, av, mv = cmd.cr, cmd.av, cmd.mv
            note = ""
        else:
            cr, av, mv = cal.cr, cal.av, cal.mv_star
            note = f"no rake command seen for rake {st.rake_id}: assuming CR {cr:g} AV {av:g} MV* {mv:g}"
        if abs(mv - cal.mv_star) > 1e-9:
            note = (f"rake MV {mv:g} differs from the calibrated MV* {cal.mv_star:g}: prior T for MV {mv:g}, "
                    f"threshold of the {mv:g} row for the rake's length if calibrated, else of MV*")
        # the threshold keeps the calibrated per-rake false-alarm rate over this rake's length
        config = (cal.rake_config(cmd.kind, math.dist(cmd.start, cmd.goal), cr, av, mv) if cmd is not None
                  else cal.detector_config(cr, av, mv))
        if self.rake is not None:
            self._publish_rake_end(self.rake)     # a new rake without an end state for the previous one
        self.rake = RakeRun(st.rake_id, Detector(config), config, cr, av, mv, cal.material, cal.created, note,
                            start_ns=st.header.stamp_ns)
        self.counters["rakes"] += 1
        if note:
            log.info("rake %s: %s", st.rake_id, note)
        self._publish_status()

    # --- hot path (wrench callback thread) ---------------------------------------------------------------
    def on_wrench(self, w: WrenchSample) -> None:
        with self._lock:
            self.counters["samples"] += 1
            self._last_seq = w.sensor_seq
            rake = self.rake
            if rake is not None and not rake.stopped and w.sample_ns >= rake.start_ns:
                self._process(rake, w)
            if not self._hold_acks(rake) and self._last_seq - self._acked_seq >= self.settings.ack_every:
                self._ack()

    def _process(self, rake: RakeRun, w: WrenchSample) -> None:
        det = rake.detector
        self._install_landed(rake, w)
        if rake.t0_ns is None:
            rake.t0_ns, rake.first_seq = w.sample_ns, w.sensor_seq
            self.out.rake(self._rake_record(rake, "started"))
        t = (w.sample_ns - rake.t0_ns) / 1e9
        unscored = det.n_unscored
        d = det.observe(w.f_xy if w.header.valid else math.nan, t)
        rake.n_seen += 1
        rake.last_seq = w.sensor_seq
        self.counters["rake_samples"] += 1
        if d.trained:
            self.counters["scored"] += 1
            rake.last_z = d.z
            stat = decision_score(d, rake.config)
            rake.max_stat = stat if rake.max_stat is None else max(rake.max_stat, stat)
        exhausted = det.n_unscored > unscored or (
            det.prediction is None and rake.coverage_end is not None and rake.n_seen > rake.coverage_end)
        if exhausted:
            self._send_stop(rake, w, REASON_BEHIND, None)
            self.counters["behind_stops"] += 1
            log.error("rake %s: no prediction covers sample %d (refit in flight for %d samples): fail-safe stop",
                      rake.rake_id, w.sensor_seq, rake.n_seen - rake.take_n)
            self._publish_rake_end(rake)
            self._publish_status(rake)
            return
        if d.alarm:
            self._send_stop(rake, w, REASON_ALARM, d.z)
            self.counters["alarms"] += 1
            p = self.probe
            self.out.alarm(JammingAlarm(rake_id=rake.rake_id, x=p.x if p else math.nan, y=p.y if p else math.nan,
                                            z_score=d.z, score=d.score, threshold=d.threshold, f_xy=d.x, mu=d.mu,
                                            sigma=d.sigma, trigger_seq=w.sensor_seq, sample_ns=w.sample_ns))
            self._publish_rake_end(rake)
            self._publish_status(rake)
            return
        if det.needs_refit():
            window = det.take_window()
            rake.in_flight, rake.take_n, rake.take_ns = True, rake.n_seen, self.clock.now_ns()
            rake.take_seq = w.sensor_seq
            rake.take_init_hyper = window.init_hyper.as_dict() if window.init_hyper is not None else None
            if rake.coverage_end is None:
                rake.coverage_end = rake.n_seen + rake.config.horizon
            self._jobs.put((det, window))

    def _send_stop(self, rake: RakeRun, w: WrenchSample, reason: str, z: float | None) -> None:
        """The stop key goes out before anything else is published about it."""
        self.out.stop(StopCommand(reason=reason, rake_id=rake.rake_id, trigger_seq=w.sensor_seq, z=z))
        rake.stopped = reason
        rake.stop_seq, rake.stop_z = w.sensor_seq, z
        self.counters["stops"] += 1

    def _rake_record(self, rake: RakeRun, state: str) -> DetectorRake:
        return DetectorRake(
            rake_id=rake.rake_id, state=state, first_seq=rake.first_seq, t0_ns=rake.t0_ns, start_ns=rake.start_ns,
            cr=rake.cr, av=rake.av, mv=rake.mv, material=rake.material, calibration_created=rake.calibration_created,
            config=config_to_dict(rake.config), last_seq=rake.last_seq, n_samples=rake.n_seen,
            stop_reason=rake.stopped, stop_seq=rake.stop_seq, stop_z=rake.stop_z, max_z=rake.max_stat)

    def _publish_rake_end(self, rake: RakeRun) -> None:
        """Once per rake that was fed samples: where feeding ended and why (replay needs the end)."""
        if rake.first_seq is None or rake.ended:
            return
        rake.ended = True
        self.out.rake(self._rake_record(rake, "ended"))

    def _install_landed(self, rake: RakeRun, w: WrenchSample) -> None:
        landed, self._landed = self._landed, None
        if landed is None:
            return
        det, pred, fit_ms = landed
        if det is not rake.detector:
            return                          # a refit of an earlier rake
        det.install(pred)
        rake.in_flight = False
        lag_n = rake.n_seen - rake.take_n
        self.out.refit(DetectorRefit(
            rake_id=rake.rake_id, refit=len(rake.refit_lags) + 1, window_end_seq=rake.take_seq,
            window_end_index=rake.take_n - 1, installed_seq=w.sensor_seq, installed_index=rake.n_seen,
            ok=pred is not None, engine=rake.config.engine, hyper=pred.hyper.as_dict() if pred else None,
            init_hyper=rake.take_init_hyper, optimized=bool(pred and pred.optimized), fit_ms=fit_ms,
            lag_samples=lag_n))
        lag_ms = (self.clock.now_ns() - rake.take_ns) / 1e6
        c = self.counters
        if pred is None:
            c["refit_failures"] += 1
        else:
            rake.coverage_end = rake.take_n + rake.config.horizon
            c["refits"] += 1
            c["refit_ms_last"] = fit_ms
            c["refit_ms_max"] = max(c["refit_ms_max"], fit_ms)
        c["refit_lag_samples_max"] = max(c["refit_lag_samples_max"], lag_n)
        c["refit_lag_ms_max"] = max(c["refit_lag_ms_max"], lag_ms)
        rake.refit_lags.append(lag_n)
        self._publish_status(rake)

    # --- flow control ---------------------------------------------------------------------------------------
    def _hold_acks(self, rake: RakeRun | None) -> bool:
        # Hold the sim while a fit we need is in flight: the first one (until it lands nothing is
        # scored: the probe would rake blind) and any whose horizon is running out.
        held = (rake is not None and rake.in_flight and not rake.stopped
                and (rake.detector.prediction is None or rake.coverage_end - rake.n_seen < self.settings.hold_margin))
        if held and not self._acks_held:
            self.counters["acks_held"] += 1
        self._acks_held = held
        return held

    def _ack(self) -> None:
        self._acked_seq = self._last_seq
        self.out.ack(FlowAck(consumer=CONSUMER, stream="wrench", last_seq=self._last_seq))

    def _release_held_acks(self) -> None:
        if self._acks_held:
            self._acks_held = False
            self._ack()

    def keepalive(self) -> None:
        """While acks are held for a fit in flight, say so (FlowAck.busy, at the acked seq): a held
        sim sends no samples, and a gate that hears nothing for seconds takes us for hung."""
        with self._lock:
            if not self._acks_held:
                return
            if self._hold_acks(self.rake):
                self.out.ack(FlowAck(consumer=CONSUMER, stream="wrench", last_seq=self._acked_seq, busy=True))
            else:
                self._ack()         # the rake ended or stopped meanwhile: nothing to hold the sim for

    # --- refit worker ------------------------------------------------------------------------------------------
    def run_refits(self, stop: threading.Event) -> None:
        preload_fit_libraries()         # here, before any rake, not inside its first fit
        while not stop.is_set():
            try:
                det, window = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            with self._lock:
                current = self.rake is not None and self.rake.detector is det
            if not current:
                continue                    # the rake ended: nobody needs this fit
            t0 = time.perf_counter()
            pred = deterministic_refit(det, window)     # one BLAS thread: replayable bit for bit
            fit_ms = (time.perf_counter() - t0) * 1e3
            with self._lock:
                self._landed = (det, pred, fit_ms)
                # The sim may be waiting for us: ack now that the next prediction is here
                # (it is installed with the next sample, before that sample is scored).
                self._release_held_acks()

    # --- status ------------------------------------------------------------------------------------------------
    def _publish_status(self, rake: RakeRun | None = None) -> None:
        rake = rake or self.rake
        reason = self.reason
        if rake is not None:
            parts = [p for p in (rake.note, f"stopped: {rake.stopped}" if rake.stopped else "") if p]
            lag = rake.refit_lags[-1] if rake.refit_lags else 0
            if lag > rake.config.refit_every:
                parts.append(f"refits lag {lag} samples (> cadence {rake.config.refit_every})")
            reason = "; ".join([reason] + parts)
        det = rake.detector if rake else None
        self.out.status(DetectorStatus(
            armed=self.calibration is not None, reason=reason, rake_id=rake.rake_id if rake else None,
            trained=bool(det and det.prediction is not None), last_z=rake.last_z if rake else None,
            period_samples=rake.config.period_prior_s * rake.config.fs if rake else None,
            refits=det.n_refits if det else 0, refit_ms=self.counters["refit_ms_last"] or None,
            processed_seq=self._last_seq, upload=self.upload))
