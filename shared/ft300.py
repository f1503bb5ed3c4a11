"""The Robotiq FT300's CAN frames (shared/ft300.dbc): the encoder the sim's sensor stand-in uses and
the decoder of ft_reader. One codec, so the two ends can never disagree about the frame layout.

  FtCanEncoder   one F/T reading -> FT_FORCE, FT_TORQUE, FT_STAMP frames
  FrameDecoder   frames -> one RawSample per complete triple; unwraps the 16-bit counter and the
                 32-bit sensor clock, counts gaps, reordering and bad frames
  FtConfigCodec  FT_CONFIG, the one frame the other way (ft_reader -> sensor): the output-rate
                 divisor (1 = full rate), encoded by ft_reader and decoded by the sensor (the sim)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import numpy as np

DBC_PATH = Path(__file__).resolve().parent / "ft300.dbc"
FORCE_FULL_SCALE_N = 327.67
TORQUE_FULL_SCALE_NM = 32.767
SEQ_MODULO = 1 << 16
SENSOR_TIME_MODULO_US = 1 << 32
TIME_MODULO_US = SENSOR_TIME_MODULO_US
MAX_RATE_DIVISOR = 255          # FT_CONFIG RateDivisor is 8 bits
_FULL_SCALE = np.array([FORCE_FULL_SCALE_N] * 3 + [TORQUE_FULL_SCALE_NM] * 3)
REORDER_WINDOW = 64             # a sample at most this far behind the newest is late (dropped), not a reset


class FtCanEncoder:
    """One F/T reading -> FT_FORCE, FT_TORQUE, FT_STAMP frames (shared/ft300.dbc)."""

    def __init__(self, dbc_path: Path = DBC_PATH):
        db = cantools.database.load_file(str(dbc_path))
        self.force = db.get_message_by_name("FT_FORCE")
        self.torque = db.get_message_by_name("FT_TORQUE")
        self.stamp = db.get_message_by_name("FT_STAMP")

    def frames(self, seq: int, sensor_time_us: int, wrench6) -> list[can.Message]:
        w = np.asarray(wrench6, dtype=float)
        overload = bool(np.any(np.abs(w) > _FULL_SCALE))
        # Python floats, and no range check: every value is clipped or wrapped into its DBC range
        # here, and cantools' checks on numpy scalars were 80 % of the sim's encoding time.
        fx, fy, fz, tx, ty, tz = np.clip(w, -_FULL_SCALE, _FULL_SCALE).tolist()
        s = int(seq) % SEQ_MODULO                 # Python ints too: cantools mistakes a numpy int
        f = self.force.encode({"Fx": fx, "Fy": fy, "Fz": fz, "SeqF": s}, strict=False)
        t = self.torque.encode({"Tx": tx, "Ty": ty, "Tz": tz, "SeqT": s}, strict=False)
        st = self.stamp.encode({"SensorTimeUs": int(sensor_time_us) % SENSOR_TIME_MODULO_US, "SeqS": s,
                                "Overload": int(overload), "Reserved": 0}, strict=False)
        return [can.Message(arbitration_id=m.frame_id, data=d, is_extended_id=False)
                for m, d in ((self.force, f), (self.torque, t), (self.stamp, st))]


class FtConfigCodec:
    """FT_CONFIG (shared/ft300.dbc): one sample every `divisor` sensor periods, 1 = full rate."""

    def __init__(self, dbc_path: Path = DBC_PATH):
        db = cantools.database.load_file(str(dbc_path))
        self.config = db.get_message_by_name("FT_CONFIG")
        self.frame_id = self.config.frame_id

    def encode(self, divisor: int) -> can.Message:
        d = int(divisor)
        if not 1 <= d <= MAX_RATE_DIVISOR:
            raise ValueError(f"rate divisor must be in [1, {MAX_RATE_DIVISOR}], got {divisor!r}")
        data = self.config.encode({"RateDivisor": d, "CfgReserved": 0})
        return can.Message(arbitration_id=self.frame_id, data=data, is_extended_id=False)

    def decode(self, arbitration_id: int, data: bytes) -> int | None:
        """The divisor of an FT_CONFIG frame; None for any other or a malformed frame (0 reads as 1)."""
        if arbitration_id != self.frame_id:
            return None
        try:
            sig = self.config.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:  # cantools raises several types on a malformed payload
            return None
        return max(1, int(sig["RateDivisor"]))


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
    resets: int = 0             # the counter jumped far back: a sensor restart, decoding starts over
    config_frames: int = 0      # FT_CONFIG frames (another reader's, to the sensor): not samples, not bad


class FrameDecoder:
    def __init__(self, dbc_path: Path = DBC_PATH):
        db = cantools.database.load_file(str(dbc_path))
        self._force = db.get_message_by_name("FT_FORCE")
        self._torque = db.get_message_by_name("FT_TORQUE")
        self._stamp = db.get_message_by_name("FT_STAMP")
        self._by_id = {m.frame_id: m for m in (self._force, self._torque, self._stamp)}
        self._config_id = db.get_message_by_name("FT_CONFIG").frame_id
        self.stats = DecoderStats()
        self._parts: dict[int, dict] = {}         # raw seq -> decoded signals so far
        self._last_seq: int | None = None
        self._last_time_us: int | None = None

    def feed(self, arbitration_id: int, data: bytes) -> RawSample | None:
        """One CAN frame in; a complete sample out when its FT_STAMP frame arrives."""
        msg = self._by_id.get(arbitration_id)
        if msg is None:
            if arbitration_id == self._config_id:
                self.stats.config_frames += 1
                return None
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
            if self._last_seq - seq > REORDER_WINDOW:
                # far behind: the sensor (or the sim standing in for it) restarted its counter.
                # Start over from here; dropping everything until the old count came back would
                # blind the reader for as long as the sensor had run.
                self.stats.resets += 1
                self._last_seq, self._last_time_us, seq = None, None, raw_seq
            elif seq <= self._last_seq:
                self.stats.out_of_order += 1
                return None
        if self._last_seq is not None:
            if seq > self._last_seq + 1:
                self.stats.gaps += 1
                self.stats.lost += seq - self._last_seq - 1
        self._last_seq = seq
        t_us = unwrap(self._last_time_us, int(sig["SensorTimeUs"]), TIME_MODULO_US)
        self._last_time_us = t_us
        self.stats.samples += 1
        return RawSample(seq=seq, sensor_ns=t_us * 1000, wrench=np.array(parts["f"] + parts["t"], dtype=float),
                         overload=bool(sig["Overload"]))
