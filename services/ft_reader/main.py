"""ft_reader: the F/T sensor's CAN frames in, tared force samples out.

Reads:      a python-can bus (`--can-interface/--can-channel`: grains_loopback from the simulator
            in the sim profile, socketcan on the rover), frames of shared/ft300.dbc
Subscribes: rover/arm/state (ProbeState): the transition into RAKING tares the bias (mean of the
            `--tare-samples` samples taken before that instant, while the probe was held still)
Publishes:  rover/ft/wrench (WrenchSample) per sensor sample, in the sensor's rate;
            rover/flow/ft_reader (FlowAck, with `--flow-ack`) every `--ack-every` samples and at
            least every 0.1 s, so a faster-than-real-time simulator waits for it;
            heartbeat counters: samples, lost (counter gaps), gaps, bad_frames, incomplete,
            stale_events, tares, time_resyncs, frozen_samples, frozen_events; ready=False while no
            sample came for `--stale-after-s` on the service clock or while the sensor is frozen
            (`--frozen-after` identical samples in a row: those samples go out with valid=False).
The receive loop is a plain `recv(timeout)` loop in the service thread (no Notifier: nothing to
stop before the bus shuts down, and exactly one reader of the bus).
"""
from __future__ import annotations

import logging
import math
import sys

import can

from services.ft_reader.core import FrameDecoder, FrozenMonitor, SensorTimeMap, StaleMonitor, Tare
from shared.lifecycle import Service, run_service
from shared.flow import FlowAcker
from shared.messages import RakeState, WrenchSample

log = logging.getLogger("grains.ft_reader")
ACK_IDLE_S = 0.1    # FlowAck at least this often (wall), even without new samples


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

    def setup(self):
        a = self.args
        self.decoder = FrameDecoder()
        self.timemap = SensorTimeMap()
        self.stale = StaleMonitor(a.stale_after_s)
        self.tare = Tare(a.tare_samples)
        self.frozen = FrozenMonitor(a.frozen_after)
        self._is_frozen = False
        self.rake_id: int | None = None
        self._raking = False
        self.last_seq = 0
        self.pub_wrench = self.bus.publisher("wrench")
        self.acker = FlowAcker(self.bus, self.name, every=a.ack_every, idle_s=ACK_IDLE_S) if a.flow_ack else None
        self.bus.subscribe("probe_state", self._on_probe_state)
        self.canbus = can.Bus(interface=a.can_interface, channel=a.can_channel)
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

    def _publish(self, raw) -> None:
        now = self.clock.now_ns()
        sample_ns = self.timemap.to_bus_ns(raw.sensor_ns, now)
        self.stale.sample(now)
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
        self.detail = ("no sample for > %.2f s" % self.args.stale_after_s if stale
                       else "frozen: the same value %d times in a row" % (self.frozen.repeats + 1) if self._is_frozen
                       else "streaming")
        s = self.decoder.stats
        self.counters.update(samples=s.samples, lost=s.lost, gaps=s.gaps, bad_frames=s.bad_frames,
                             incomplete=s.incomplete, out_of_order=s.out_of_order, resets=s.resets,
                             stale_events=self.stale.stale_events, tares=self.tare.tares,
                             short_tares=self.tare.short_tares, time_resyncs=self.timemap.resyncs,
                             frozen_samples=self.frozen.frozen_samples, frozen_events=self.frozen.frozen_events)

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
                self._update_health()
            if self.acker is not None:
                self.acker.tick()   # also when idle: the sim learns we are here (and where we are)

    def close(self) -> None:
        self.canbus.shutdown()


def main(argv: list[str] | None = None) -> int:
    return run_service(FtReader, argv)


if __name__ == "__main__":
    sys.exit(main())
