"""The F/T reader's pure core: decode CAN frames into samples, count gaps, watch staleness, tare.

No bus, no zenoh, no CAN I/O: services/ft_reader/main.py feeds it python-can messages and the
service clock. Pieces:
  FrameDecoder   (shared/ft300.py, re-exported: the sim encodes with the same codec) cantools
                 decoding of shared/ft300.dbc; assembles FT_FORCE + FT_TORQUE + FT_STAMP with the same
                 16-bit counter into one RawSample; unwraps the counter and the
                 sensor's 32-bit microsecond clock; counts lost samples (counter gaps), orphan and
                 undecodable frames.
  SensorTimeMap  sensor clock -> bus clock: the offset is the smallest (bus now - sensor time) seen,
                 i.e. the least delayed sample; re-taken when a sample is off by more than
                 `resync_s` (sensor reset, sim restart).
  StaleMonitor   no sample for longer than `stale_after_s` on the service clock -> stale.
  FrozenMonitor  `frozen_after` consecutive samples with all six channels identical -> frozen (a
                 stuck sensor or a stuck bus driver: a live FT300 always shows noise in some channel).
  Tare           the bias is the mean of the last N samples taken before the rake's motion began
                 (the arm driver holds the probe still at depth before raking for that purpose).
  RatePolicy     the sensor's output rate (FT_CONFIG's divisor): full rate at once whenever the
                 probe is not at rest, the rest divisor once it has rested for `hold_s`; and the
                 staleness threshold that goes with the rate in effect.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from shared.messages import RakeState
from shared.ft300 import (DBC_PATH, SEQ_MODULO, TIME_MODULO_US, DecoderStats, FrameDecoder,  # noqa: F401 (re-exported)
                          RawSample, unwrap)


@dataclass
class SensorTimeMap:
    resync_s: float = 0.5
    offset_ns: int | None = None
    resyncs: int = 0
    last_bus_ns: int | None = None

    def to_bus_ns(self, sensor_ns: int, bus_now_ns: int, bus_estimate_ns: int | None = None) -> int:
        """`bus_estimate_ns`: a better guess at the bus time now than `bus_now_ns` (a sim clock's
        Clock.estimate_ns: its last tick run on at its speed). `bus_now_ns` stays the judge of whether
        our clock stood still."""
        estimate = bus_now_ns if bus_estimate_ns is None else max(bus_now_ns, bus_estimate_ns)
        observed = estimate - sensor_ns             # true offset + this sample's transport latency
        # Our clock stood still while the sensor's ran: a sim clock whose ClockTicks are late (they can
        # come in a burst after the samples). Lowering the offset then would stamp every sample "now"
        # (a fresh-clone suite under a CPU hog: 26 samples with one stamp, 1.26 s behind, and the arm
        # driver halted on stale force); the sensor's own clock keeps them apart instead.
        stood_still = self.last_bus_ns is not None and bus_now_ns <= self.last_bus_ns
        self.last_bus_ns = bus_now_ns
        if self.offset_ns is None:
            self.offset_ns = observed
        elif observed > self.offset_ns + self.resync_s * 1e9:     # the sensor restarted (or we jumped ahead)
            self.resyncs += 1
            self.offset_ns = observed
        elif observed < self.offset_ns and not stood_still:
            if self.offset_ns - observed > self.resync_s * 1e9:
                self.resyncs += 1
            self.offset_ns = observed       # the least delayed sample is the best estimate
        return sensor_ns + self.offset_ns


@dataclass
class StaleMonitor:
    stale_after_s: float
    last_ns: int | None = None
    stale_events: int = 0
    _was_stale: bool = True

    def sample(self, now_ns: int) -> None:
        self.last_ns = now_ns
        self._was_stale = False

    def is_stale(self, now_ns: int) -> bool:
        stale = self.last_ns is None or now_ns - self.last_ns > self.stale_after_s * 1e9
        if stale and not self._was_stale:
            self.stale_events += 1
        self._was_stale = stale
        return stale


@dataclass
class FrozenMonitor:
    """A sensor that repeats one value: from the `frozen_after`-th identical sample on, `feed` says frozen."""
    frozen_after: int = 16
    repeats: int = 0              # identical samples in a row so far (after the first)
    frozen_samples: int = 0
    frozen_events: int = 0
    _last: tuple | None = None

    def feed(self, wrench) -> bool:
        values = tuple(float(v) for v in wrench)
        self.repeats = self.repeats + 1 if values == self._last else 0
        self._last = values
        frozen = self.frozen_after > 0 and self.repeats + 1 >= self.frozen_after
        if frozen:
            self.frozen_samples += 1
            if self.repeats + 1 == self.frozen_after:
                self.frozen_events += 1
        return frozen


@dataclass
class Tare:
    """Bias removal: `begin(before_ns)` takes the mean of the last N samples stamped before it."""
    n_samples: int = 16
    bias: np.ndarray | None = None
    tares: int = 0
    short_tares: int = 0        # tares that had fewer than N samples (probe not held still long enough)
    _history: deque = field(default_factory=lambda: deque(maxlen=256))

    def record(self, sample_ns: int, wrench: np.ndarray) -> None:
        self._history.append((sample_ns, wrench))

    def begin(self, before_ns: int) -> bool:
        """Tare on the samples taken before `before_ns`; False (bias unchanged) if there are none."""
        picked = [w for t, w in self._history if t < before_ns][-self.n_samples:]
        if not picked:
            return False
        if len(picked) < self.n_samples:
            self.short_tares += 1
        self.bias = np.mean(picked, axis=0)
        self.tares += 1
        return True

    def apply(self, wrench: np.ndarray) -> np.ndarray:
        return wrench - self.bias if self.bias is not None else wrench

    @property
    def tared(self) -> bool:
        return self.bias is not None


REST_STATES = (RakeState.IDLE, RakeState.STOPPED, RakeState.FAULT)


@dataclass
class RatePolicy:
    """Which output-rate divisor to ask of the sensor, when to send it, and the stale threshold.

    At rest = the last ProbeState is idle, stopped or fault with |v_xy| <= `speed_eps_m_s`, and it
    came no more than `probe_timeout_s` ago (no news of the probe: assume it moves). Not at rest ->
    divisor 1 at once; at rest for `hold_s` on the service clock -> `rest_divisor`, so a rake's
    penetration, the tare dwell before RAKING and the whole rake stream at full rate.
    `due(now)` says what to send: the divisor on each change (and at the first call: the sensor may
    still run a previous reader's divisor) and again every `repeat_s` (the sensor may have restarted).

    The stale threshold follows the rate in effect: `stale_after_s` x divisor as soon as a slower
    rate is asked for; after asking for full rate it stays loose until a sample actually comes
    within 1.5 full periods (sensor clock) of the previous one. A sensor that ignores FT_CONFIG
    streams at full rate throughout, so the threshold tightens at the first such pair."""
    rest_divisor: int = 10
    hold_s: float = 1.0
    repeat_s: float = 2.0
    speed_eps_m_s: float = 1e-4
    probe_timeout_s: float = 2.0
    full_period_s: float = 1 / 62.5
    stale_after_s: float = 0.1
    divisor: int = 1                 # what we ask of the sensor now
    sent_ns: int | None = None       # when we last sent it
    rest_since_ns: int | None = None
    probe_ns: int | None = None      # when the last ProbeState came
    loose: bool = True               # full rate asked for, not yet seen (or a slower rate asked)
    changes: int = 0
    _last_sensor_ns: int | None = None

    def __post_init__(self):
        if self.rest_divisor < 1:
            raise ValueError("rest divisor must be >= 1")

    def on_probe(self, state: RakeState, vx: float, vy: float, now_ns: int) -> None:
        self.probe_ns = now_ns
        still = state in REST_STATES and math.hypot(vx, vy) <= self.speed_eps_m_s
        if not still:
            self.rest_since_ns = None
        elif self.rest_since_ns is None:
            self.rest_since_ns = now_ns

    def wanted(self, now_ns: int) -> int:
        if self.rest_divisor == 1 or self.rest_since_ns is None or self.probe_ns is None:
            return 1
        if now_ns - self.probe_ns > self.probe_timeout_s * 1e9:
            return 1
        return self.rest_divisor if now_ns - self.rest_since_ns >= self.hold_s * 1e9 else 1

    def due(self, now_ns: int) -> int | None:
        """The divisor to send now, or None. Call it after every input and now and then."""
        want = self.wanted(now_ns)
        if want != self.divisor:
            self.loose = True            # slower: loose at once; faster: loose until it shows
            self.divisor = want
            self.changes += 1
        elif self.sent_ns is not None and now_ns - self.sent_ns < self.repeat_s * 1e9:
            return None
        self.sent_ns = now_ns
        return self.divisor

    def on_sample(self, sensor_ns: int) -> None:
        prev, self._last_sensor_ns = self._last_sensor_ns, sensor_ns
        if self.divisor == 1 and self.loose and prev is not None and \
                0 < sensor_ns - prev <= 1.5 * self.full_period_s * 1e9:
            self.loose = False

    @property
    def stale_s(self) -> float:
        """The stale threshold in effect: never stale only because the sensor runs slow."""
        return self.stale_after_s * max(self.divisor, self.rest_divisor if self.loose else 1)
