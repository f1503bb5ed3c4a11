"""Fuzz: CAN frames into the F/T reader's decoder (services/ft_reader/core.py), then the rest of its
sample path (sensor clock map, tare). Arbitrary ids, lengths and payloads, and well-formed frame
triples with arbitrary counters, clocks and values mixed with reordered, dropped and corrupt frames:
the reader never raises, every frame is accounted for (a sample, a part of one, or a counted bad
frame), and what comes out is finite, in the sensor's range, with strictly increasing counters."""
import struct

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.ft_reader.core import DecoderStats, FrameDecoder, SensorTimeMap, Tare
from tests.fuzzing import examples

FORCE, TORQUE, STAMP, CONFIG = 416, 417, 418, 419
DECODER = FrameDecoder()

ANY_FRAME = st.tuples(st.sampled_from([FORCE, TORQUE, STAMP]) | st.integers(0, 2**29 - 1), st.binary(max_size=64))


@st.composite
def sample_frames(draw):
    """The three frames of one sample, with arbitrary field values (int16 forces, 16-bit counter,
    32-bit clock, overload bit), then possibly reordered, one dropped, or one corrupted."""
    seq = draw(st.integers(0, 65535))
    i16 = st.integers(-32768, 32767)
    frames = [
        (FORCE, struct.pack("<hhhH", draw(i16), draw(i16), draw(i16), seq)),
        (TORQUE, struct.pack("<hhhH", draw(i16), draw(i16), draw(i16), seq)),
        (STAMP, struct.pack("<IHH", draw(st.integers(0, 2**32 - 1)), seq, draw(st.integers(0, 65535)))),
    ]
    fault = draw(st.sampled_from(["none", "none", "none", "shuffle", "drop", "truncate", "extend"]))
    if fault == "shuffle":
        frames = draw(st.permutations(frames))
    elif fault == "drop":
        frames.pop(draw(st.integers(0, 2)))
    elif fault in ("truncate", "extend"):
        i = draw(st.integers(0, 2))
        fid, data = frames[i]
        frames[i] = (fid, data[:draw(st.integers(0, 7))] if fault == "truncate" else data + draw(st.binary(min_size=1, max_size=56)))
    return frames


def _feed_all(frames):
    dec = _clone()
    timemap, tare = SensorTimeMap(), Tare(4)
    out, now = [], 0
    for i, (fid, data) in enumerate(frames):
        now += 16_000_000
        raw = dec.feed(fid, data)
        if raw is None:
            continue
        out.append(raw)
        t = timemap.to_bus_ns(raw.sensor_ns, now)
        tare.record(t, raw.wrench)
        if i % 7 == 0:
            tare.begin(t)
        assert np.all(np.isfinite(tare.apply(raw.wrench)))
    s = dec.stats
    assert s.samples == len(out)
    # the counter moves forward, except where the sensor restarted (a counted reset)
    assert sum(1 for a, b in zip(out, out[1:]) if b.seq <= a.seq) <= s.resets
    for raw in out:
        assert raw.wrench.shape == (6,) and np.all(np.isfinite(raw.wrench))
        assert np.all(np.abs(raw.wrench[:3]) <= 327.68) and np.all(np.abs(raw.wrench[3:]) <= 32.768)
        assert isinstance(raw.sensor_ns, int)
    assert s.bad_frames <= len(frames)
    return dec, out


def _clone() -> FrameDecoder:
    """A fresh decoder sharing the parsed DBC (parsing it per example would dominate the run)."""
    d = object.__new__(FrameDecoder)
    d._force, d._torque, d._stamp, d._by_id = DECODER._force, DECODER._torque, DECODER._stamp, DECODER._by_id
    d._config_id = DECODER._config_id
    d.stats, d._parts, d._last_seq, d._last_time_us = DecoderStats(), {}, None, None
    return d


@examples(200)
@given(frames=st.lists(ANY_FRAME, max_size=40))
def test_arbitrary_frames_never_raise_and_are_counted(frames):
    dec, out = _feed_all(frames)
    unknown = sum(1 for fid, _ in frames if fid not in (FORCE, TORQUE, STAMP, CONFIG))
    assert dec.stats.bad_frames >= unknown


@examples(200)
@given(samples=st.lists(sample_frames(), max_size=30), noise=st.lists(ANY_FRAME, max_size=5))
def test_well_formed_samples_with_faults_never_raise(samples, noise):
    frames = [f for s in samples for f in s]
    for k, frame in enumerate(noise):       # junk spliced in at deterministic places
        frames.insert((k * 7) % (len(frames) + 1), frame)
    _feed_all(frames)


@examples(100)
@given(samples=st.lists(sample_frames(), min_size=1, max_size=30))
def test_clean_in_order_samples_all_come_out(samples):
    clean = [s for s in samples if len(s) == 3 and [f[0] for f in s] == [FORCE, TORQUE, STAMP]
             and all(len(d) == 8 for _i, d in s)]
    dec, out = _feed_all([f for s in clean for f in s])
    # each complete sample comes out unless its counter does not move forward (repeats, wraps back)
    assert len(out) + dec.stats.out_of_order == len(clean)     # a reset sample comes out too


@given(st.lists(st.floats(-1000.0, 1000.0, allow_nan=False), min_size=6, max_size=6),
       st.integers(0, 2 ** 40), st.integers(0, 2 ** 40))
@examples(50)
def test_the_encoder_writes_what_a_range_checked_encode_of_the_clipped_values_writes(w, seq, t_us):
    """FtCanEncoder skips cantools' range checks (it clips and wraps every value itself): its frames
    must be the bytes of a strict encode of the clipped values, overloads and counter wraps included."""
    from shared.ft300 import FORCE_FULL_SCALE_N, TORQUE_FULL_SCALE_NM, FtCanEncoder

    enc = FtCanEncoder()
    full = [FORCE_FULL_SCALE_N] * 3 + [TORQUE_FULL_SCALE_NM] * 3
    c = [min(max(float(v), -f), f) for v, f in zip(w, full)]
    s = seq % (1 << 16)
    want = [enc.force.encode({"Fx": c[0], "Fy": c[1], "Fz": c[2], "SeqF": s}),
            enc.torque.encode({"Tx": c[3], "Ty": c[4], "Tz": c[5], "SeqT": s}),
            enc.stamp.encode({"SensorTimeUs": t_us % (1 << 32), "SeqS": s,
                              "Overload": int(any(abs(v) > f for v, f in zip(w, full))), "Reserved": 0})]
    assert [bytes(m.data) for m in enc.frames(seq, t_us, np.array(w))] == want
