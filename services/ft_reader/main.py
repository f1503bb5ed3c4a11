"""ft_reader: the F/T sensor's CAN frames in, tared force samples out.

Reads:      a python-can bus (`--can-interface/--can-channel`: grains_loopback from the simulator
            in the sim profile, socketcan on the rover), frames of shared/ft300.dbc
Subscribes: rover/arm/state (ProbeState): the transition into RAKING tares the bias (mean of the
            `--tare-samples` samples taken before that instant, while the probe was held still);
            the probe's rest sets the sensor's output rate (RatePolicy in core.py)
Writes:     FT_CONFIG to the sensor (shared/ft300.dbc) on each rate change and every 2 s: full rate
            whenever the probe is not at rest, one sample in `--rest-divisor` (10: 6.25 Hz) after it
            has rested `--rest-hold-s`; a sensor that ignores the frame streams on at full rate
Publishes:  rover/ft/wrench (WrenchSample) per sensor sample, in the sensor's rate;
            rover/flow/ft_reader (FlowAck, with `--flow-ack`) every `--ack-every` samples, newer
            progress within 0.1 s and at least once a second, so a faster-than-real-time simulator
            waits for it;
            heartbeat counters: samples, lost (counter gaps), gaps, bad_frames, incomplete,
            stale_events, tares, time_resyncs, frozen_samples, frozen_events; ready=False while no
            sample came for `--stale-after-s` on the service clock or while the sensor is frozen
            (`--frozen-after` identical samples in a row: those samples go out with valid=False).
The receive loop is a plain `recv(timeout)` loop in the service thread (no Notifier: nothing to
stop before the bus shuts down, and exactly one reader of the bus). FT_CONFIG goes out from the
thread that decided it (the probe-state callback for a speed-up, the loop otherwise).
"""
from __future__ import annotations

import logging
import math
import sys

import threading

import can

from services.ft_reader.core import FrameDecoder, FrozenMonitor, RatePolicy, SensorTimeMap, StaleMonitor, Tare
from shared.ft300 import MAX_RATE_DIVISOR, FtConfigCodec
from shared.lifecycle import Service, run_service
from shared.flow import FlowAcker
from shared.messages import RakeState, WrenchSample

log = logging.getLogger("grains.ft_reader")


class FtReader(Service):
    name = "ft_reader"

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--can-interface", default="socketcan", help="python-can interface (socketcan on the rover)")
        p.add_argument("--can-channel", default="can0")
        p.add_argument("--stale-after-s", type=float, default=0.1, help="no sample for this long -> not ready")
        p.add_argument("--tare-samples", type=int, default=16)
        p.add_argument("--frozen-after", type=int, default=16,
                       help="this many identical samples in a row mark the sensor frozen (0: never)")
        p.add_argument("--flow-ack", action="store_true", help="publish FlowAck (sim profile back-pressure)")
        p.add_argument("--ack-every", type=int, default=4, help="must stay below the sim's --flow-lag")
        p.add_argument("--rest-divisor", type=int, default=10,
                       help="while the probe rests, ask the sensor for one sample in N (FT_CONFIG); 1: always full rate")
        p.add_argument("--rest-hold-s", type=float, default=1.0,
                       help="the probe must rest this long (service clock) before the rest rate")
        p.add_argument("--sensor-rate", type=float, default=62.5,
                       help="the sensor's full rate, Hz: a sample within 1.5 of its periods shows full rate is back")

    def setup(self):
        a = self.args
        self.decoder = FrameDecoder()
        self.timemap = SensorTimeMap()
        if not 1 <= a.rest_divisor <= MAX_RATE_DIVISOR:
            raise ValueError(f"--rest-divisor must be in [1, {MAX_RATE_DIVISOR}]")
        self.rate = RatePolicy(rest_divisor=a.rest_divisor, hold_s=a.rest_hold_s, full_period_s=1.0 / a.sensor_rate,
                               stale_after_s=a.stale_after_s)
        self._rate_lock = threading.Lock()
        self._config_codec = FtConfigCodec()
        self.config_sent = 0
        self.stale = StaleMonitor(self.rate.stale_s)
        self.tare = Tare(a.tare_samples)
        self.frozen = FrozenMonitor(a.frozen_after)
        self._is_frozen = False
        self.rake_id: int | None = None
        self._raking = False
        self.last_seq = 0
        self.pub_wrench = self.bus.publisher("wrench")
        self.acker = FlowAcker(self.bus, self.name, every=a.ack_every) if a.flow_ack else None
        self.canbus = can.Bus(interface=a.can_interface, channel=a.can_channel)
        self.bus.subscribe("probe_state", self._on_probe_state)     # after the bus: it may send FT_CONFIG
        self.ready = False
        self.detail = "waiting for the sensor"

    def _on_probe_state(self, st, _key) -> None:
        raking = st.state == RakeState.RAKING
        if raking and not self._raking:
            # Tare on the samples taken before the motion started (stamp of the transition).
            if not self.tare.begin(st.header.stamp_ns):
                log.warning("rake %s started with no sample to tare on", st.rake_id)
        self.rake_id = st.rake_id
        self._raking = raking
        with self._rate_lock:
            self.rate.on_probe(st.state, st.vx, st.vy, self.clock.now_ns())
        self._rate_tick()       # a speed-up goes out now, from this thread

    def _rate_tick(self) -> None:
        # Decide and send under one lock: a rest divisor decided by the loop must never go out
        # after the speed-up the probe-state callback decided a moment later.
        with self._rate_lock:
            divisor = self.rate.due(self.clock.now_ns())
            self.stale.stale_after_s = self.rate.stale_s
            if divisor is None:
                return
            try:
                self.canbus.send(self._config_codec.encode(divisor))
                self.config_sent += 1
            except can.CanError as exc:         # the next repeat tries again
                log.warning("cannot send FT_CONFIG (divisor %d): %s", divisor, exc)

    def _publish(self, raw) -> None:
        now = self.clock.now_ns()
        sample_ns = self.timemap.to_bus_ns(raw.sensor_ns, now, self.clock.estimate_ns())
        self.stale.sample(now)
        with self._rate_lock:       # the threshold follows in _rate_tick, right after this sample
            self.rate.on_sample(raw.sensor_ns)
        self._is_frozen = self.frozen.feed(raw.wrench)
        if not self._is_frozen:     # a stuck value must not become the bias either
            self.tare.record(sample_ns, raw.wrench)
        fx, fy, fz, tx, ty, tz = (float(v) for v in self.tare.apply(raw.wrench))
        self.pub_wrench.put(WrenchSample(fx=fx, fy=fy, fz=fz, tx=tx, ty=ty, tz=tz, f_xy=math.hypot(fx, fy),
                                         sample_ns=sample_ns, sensor_seq=raw.seq, tared=self.tare.tared,
                                         rake_id=self.rake_id), valid=not (raw.overload or self._is_frozen))
        self.last_seq = raw.seq
        if self.acker is not None:
            self.acker.processed(raw.seq)

    def _update_health(self) -> None:
        stale = self.stale.is_stale(self.clock.now_ns())
        self.ready = not stale and not self._is_frozen
        self.detail = ("no sample for > %.2f s" % self.stale.stale_after_s if stale
                       else "frozen: the same value %d times in a row" % (self.frozen.repeats + 1) if self._is_frozen
                       else "streaming")
        s = self.decoder.stats
        self.counters.update(samples=s.samples, lost=s.lost, gaps=s.gaps, bad_frames=s.bad_frames,
                             incomplete=s.incomplete, out_of_order=s.out_of_order, resets=s.resets,
                             stale_events=self.stale.stale_events, tares=self.tare.tares,
                             short_tares=self.tare.short_tares, time_resyncs=self.timemap.resyncs,
                             frozen_samples=self.frozen.frozen_samples, frozen_events=self.frozen.frozen_events,
                             rate_divisor=self.rate.divisor, rate_changes=self.rate.changes,
                             config_sent=self.config_sent, config_frames=s.config_frames)

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                frame = self.canbus.recv(timeout=0.02)
            except can.CanError as exc:
                log.error("CAN receive failed: %s", exc)
                self.stop.wait(0.1)   # pacing a retry on a broken bus
                frame = None
            raw = None
            if frame is not None and not frame.is_error_frame:
                raw = self.decoder.feed(frame.arbitration_id, frame.data)
                if raw is not None:
                    self._publish(raw)
            if frame is None or raw is not None:    # per sample or idle wait, not per CAN frame (3 a sample)
                self._rate_tick()
                self._update_health()
            if self.acker is not None:
                self.acker.tick()   # also when idle: the sim learns we are here (and where we are)

    def close(self) -> None:
        self.canbus.shutdown()


def main(argv: list[str] | None = None) -> int:
    return run_service(FtReader, argv)


if __name__ == "__main__":
    sys.exit(main())
