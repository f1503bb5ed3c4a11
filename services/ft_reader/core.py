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
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from shared.ft300 import (DBC_PATH, SEQ_MODULO, TIME_MODULO_US, DecoderStats, FrameDecoder,  # noqa: F401 (re-exported)
                          RawSample, unwrap)


@dataclass
class SensorTimeMap:
    resync_s: float = 0.5
    offset_ns: int | None = None
    resyncs: int = 0

    def to_bus_ns(self, sensor_ns: int, bus_now_ns: int) -> int:
        observed = bus_now_ns - sensor_ns           # true offset + this sample's transport latency
        if self.offset_ns is None or abs(observed - self.offset_ns) > self.resync_s * 1e9:
            if self.offset_ns is not None:
                self.resyncs += 1
            self.offset_ns = observed
        else:
            self.offset_ns = min(self.offset_ns, observed)   # the least delayed sample is the best estimate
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
