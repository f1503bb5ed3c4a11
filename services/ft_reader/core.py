"""The F/T reader's pure core: decode CAN frames into samples, count gaps, watch staleness, tare.

No bus, no zenoh, no CAN I/O: services/ft_reader/main.py feeds it python-can messages and the
service clock. Pieces:
  FrameDecoder   cantools decoding of shared/ft300.dbc; assembles FT_FORCE + FT_TORQUE + FT_STAMP
                 with the same 16-bit counter into one RawSample; unwraps the counter and the
                 sensor's 32-bit microsecond clock; counts lost samples (counter gaps), orphan and
                 undecodable frames.
  SensorTimeMap  sensor clock -> bus clock: the offset is the smallest (bus now - sensor time) seen,
                 i.e. the least delayed sample; re-taken when a sample is off by more than
                 `resync_s` (sensor reset, sim restart).
  StaleMonitor   no sample for longer than `stale_after_s` on the service clock -> stale.
  Tare           the bias is the mean of the last N samples taken before the rake's motion began
                 (the arm driver holds the probe still at depth before raking for that purpose).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cantools
import numpy as np

DBC_PATH = Path(__file__).resolve().parents[2] / "shared" / "ft300.dbc"
SEQ_MODULO = 1 << 16
TIME_MODULO_US = 1 << 32


@dataclass(frozen=True)
class RawSample:
    seq: int                    # unwrapped sensor counter
    sensor_ns: int              # unwrapped sensor clock
    wrench: np.ndarray          # fx fy fz tx ty tz as measured (untared)
    overload: bool


def unwrap(prev_unwrapped: int | None, raw: int, modulo: int) -> int:
    """The unwrapped value nearest to the previous one (counters only go forward)."""
    if prev_unwrapped is None:
        return raw
    base = prev_unwrapped - prev_unwrapped % modulo
    candidate = base + raw
    if candidate < prev_unwrapped - modulo // 2:
        candidate += modulo
    elif candidate > prev_unwrapped + modulo // 2:
        candidate -= modulo
    return candidate


@dataclass
class DecoderStats:
    samples: int = 0
    lost: int = 0               # samples missing from the counter sequence
    gaps: int = 0               # gap events
    out_of_order: int = 0
    bad_frames: int = 0         # undecodable or unknown frames
    incomplete: int = 0         # samples dropped because a frame of them went missing


class FrameDecoder:
    def __init__(self, dbc_path: Path = DBC_PATH):
        db = cantools.database.load_file(str(dbc_path))
        self._force = db.get_message_by_name("FT_FORCE")
        self._torque = db.get_message_by_name("FT_TORQUE")
        self._stamp = db.get_message_by_name("FT_STAMP")
        self._by_id = {m.frame_id: m for m in (self._force, self._torque, self._stamp)}
        self.stats = DecoderStats()
        self._parts: dict[int, dict] = {}         # raw seq -> decoded signals so far
        self._last_seq: int | None = None
        self._last_time_us: int | None = None

    def feed(self, arbitration_id: int, data: bytes) -> RawSample | None:
        """One CAN frame in; a complete sample out when its FT_STAMP frame arrives."""
        msg = self._by_id.get(arbitration_id)
        if msg is None:
            self.stats.bad_frames += 1
            return None
        try:
            sig = msg.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types on a malformed payload
            self.stats.bad_frames += 1
            return None
        if msg is self._force:
            self._parts.setdefault(int(sig["SeqF"]), {}).update(f=(sig["Fx"], sig["Fy"], sig["Fz"]))
            return None
        if msg is self._torque:
            self._parts.setdefault(int(sig["SeqT"]), {}).update(t=(sig["Tx"], sig["Ty"], sig["Tz"]))
            return None
        raw_seq = int(sig["SeqS"])
        parts = self._parts.pop(raw_seq, {})
        # Anything older than this sample can never complete now.
        if self._parts:
            self.stats.incomplete += len(self._parts)
            self._parts.clear()
        if "f" not in parts or "t" not in parts:
            self.stats.incomplete += 1
            return None
        seq = unwrap(self._last_seq, raw_seq, SEQ_MODULO)
        if self._last_seq is not None:
            if seq <= self._last_seq:
                self.stats.out_of_order += 1
                return None
            if seq > self._last_seq + 1:
                self.stats.gaps += 1
                self.stats.lost += seq - self._last_seq - 1
        self._last_seq = seq
        t_us = unwrap(self._last_time_us, int(sig["SensorTimeUs"]), TIME_MODULO_US)
        self._last_time_us = t_us
        self.stats.samples += 1
        return RawSample(seq=seq, sensor_ns=t_us * 1000, wrench=np.array(parts["f"] + parts["t"], dtype=float),
                         overload=bool(sig["Overload"]))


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
