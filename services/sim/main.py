"""The simulator process: the world clock, the arm controller, the F/T sensor, and ground truth.

It stands in for hardware and speaks as the hardware does:
  arm controller  subscribes rover/hw/arm/cmd (ArmHwCommand), publishes rover/hw/arm/state
                  (ArmHwState) every 10 ms (5 control ticks) while the arm moves (capped at 1 kHz
                  wall when faster than real time), every 100 ms at rest; always at once after a halt
                  or a mode change; halts by itself when the arm driver's liveliness token goes
                  (rover/alive/arm_driver: a dead driver, or the router between them gone)
  F/T sensor      three CAN frames per sample (shared/ft300.dbc) on a python-can bus, by default
                  the grains_loopback TCP hub; the sensor model and the physics run at the sensor
                  rate (at most one sample per control tick, so <= 500 Hz); a reader thread takes
                  FT_CONFIG from that bus (ft_reader's output-rate divisor: at rest it asks for one
                  sample in 10) and hands it to the core, as a real sensor would take it
  clock           owns the sim clock and publishes rover/clock (ClockTick) every 50 ms of sim time,
                  at most every 2 ms of wall time
  ground truth    sim/truth/probe (TruthSample) per sensor sample while the probe is in the bed,
                  sim/truth/scene (SceneTruth) at start and every 5 s of wall time
  fault hook      sim/control/fault (SimFaultCommand, from the fault-injection bench): freeze_sensor
                  repeats the sensor's last reading for a while (a stuck sensor, counted frozen_sensor)
Flow control: subscribes rover/flow/* (FlowAck). With `--flow-consumers a,b` the sim never emits
sensor sample n while some listed consumer has acknowledged less than n - `--flow-lag` (a consumer
that joins or restarts counts as caught up at that moment; consumers ack new progress within 0.1 s,
and at least once a second); so
`--speed 0` (as fast as possible) runs exactly as fast as the slowest consumer while the arm moves,
and no sample is dropped for being too fast; while the arm is at rest it runs at 1x (REST_SPEED).
`--speed N` paces sim time at N x wall time (it never bursts to catch up after an overload: it
slips instead).
"""
from __future__ import annotations

import logging
import sys
import threading

import can

from shared.clock import ManualClock, SimClock
from shared.ft300 import FtConfigCodec
from shared.flow import FlowGate
from shared.lifecycle import Service, run_service
from shared.topics import LIVELINESS_PREFIX
from shared.zenoh_config import DEFAULT_ROVER_PORT, SIM_CAN_PORT_OFFSET, endpoint

log = logging.getLogger("grains.sim")

RESUME_WAIT_S = 1.5                 # services heartbeat at least once a wall second
RESUME_MARGIN_NS = 100_000_000      # start a little after the newest time any service saw
CAN_RECV_TIMEOUT_S = 1.0            # the config reader's recv: wakes once a second when nothing comes


class Sim(Service):
    name = "sim"
    reads_ground_truth = True       # it is the ground truth

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--scene", default="sandbox_square", help="scene name or JSON path")
        p.add_argument("--material", default=None, help="refill the scene's bed with this material")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--planet", default="earth")
        p.add_argument("--packing", type=float, default=None)
        p.add_argument("--speed", type=float, default=1.0, help="sim time / wall time; 0 = as fast as consumers allow")
        p.add_argument("--flow-consumers", default="", help="comma list of consumers whose FlowAck holds the sim")
        p.add_argument("--flow-lag", type=int, default=12,
                       help="samples the sim may run ahead of a consumer (12 at 62.5 Hz = 0.19 s, under the driver's 0.25 s force deadline)")
        p.add_argument("--flow-release-s", type=float, default=3.0,
                       help="wall seconds without an ack after which a consumer no longer holds the sim")
        p.add_argument("--can-interface", default="grains_loopback")
        p.add_argument("--can-channel", default=endpoint(DEFAULT_ROVER_PORT + SIM_CAN_PORT_OFFSET))
        p.add_argument("--sensor-rate", type=float, default=62.5, help="F/T sample rate, Hz (<= 500)")
        p.add_argument("--penetrate-speed", type=float, default=0.02, help="m/s")
        p.add_argument("--retract-speed", type=float, default=0.05, help="m/s")

    def setup(self):
        from services.sim.core import Outputs, Settings, SimCore     # numpy/scipy only when the sim runs
        a, bus = self.args, self.bus
        if not isinstance(self.clock, SimClock):
            # Run standalone on a wall-clock bus: the sim still owns sim time and stamps with it.
            self.clock = ManualClock(0)
            self.bus.clock = self.clock
        consumers = [c for c in a.flow_consumers.split(",") if c]
        # the other consumers read ft_reader's wrench samples: without it their acks cannot move on
        gate = FlowGate(consumers, a.flow_lag, a.flow_release_s,
                        upstream="ft_reader" if "ft_reader" in consumers else None)
        settings = Settings(scene=a.scene, material=a.material, seed=a.seed, planet=a.planet, packing=a.packing,
                            speed=a.speed, sensor_rate=a.sensor_rate, penetrate_speed=a.penetrate_speed,
                            retract_speed=a.retract_speed)
        out = Outputs(state=bus.publisher("arm_hw_state").put, clock=bus.publisher("clock").put,
                      truth=bus.publisher("truth").put, scene=bus.publisher("scene").put,
                      send_frames=self._send_frames)
        self.core = core = SimCore(settings, self.clock, out, gate, self.counters)   # validates the settings
        self.canbus = can.Bus(interface=a.can_interface, channel=a.can_channel)
        self._config_codec = FtConfigCodec()
        self._can_reader = threading.Thread(target=self._read_config, name="can-config", daemon=True)
        bus.subscribe("arm_hw_cmd", lambda cmd, _k: core.on_cmd(cmd))
        bus.subscribe("sim_world", lambda cmd, _k: core.on_world(cmd))
        bus.subscribe("sim_fault", lambda cmd, _k: core.on_fault(cmd))
        bus.subscribe("flow_ack", lambda ack, _k: gate.on_ack(ack.consumer, ack.last_seq, ack.busy))
        # The controller's own watchdog (a UR stops when its RTDE control client goes away): the arm
        # driver's liveliness token gone (a dead driver, or our router gone) halts any motion.
        bus.liveliness_subscribe(f"{LIVELINESS_PREFIX}/arm_driver", lambda _key, alive: core.on_driver_liveliness(alive))
        for c in consumers:     # a dead consumer releases the gate at once
            bus.liveliness_subscribe(f"{LIVELINESS_PREFIX}/{c}", lambda _key, alive, c=c: gate.on_liveliness(c, alive))

    def _read_config(self) -> None:
        """The sensor's receive side: FT_CONFIG frames in (anything else on the bus is not for the
        sensor). Blocks on recv, so it costs nothing between frames; close() unblocks it."""
        while not self.stop.is_set():
            try:
                frame = self.canbus.recv(timeout=CAN_RECV_TIMEOUT_S)
            except Exception as exc:     # python-can raises CanError; a bus shut down under us, OSError
                if self.stop.is_set():
                    return
                log.error("CAN receive failed: %s", exc)
                self.stop.wait(0.1)     # pacing a retry on a broken bus
                continue
            if frame is None or frame.is_error_frame:
                continue
            divisor = self._config_codec.decode(frame.arbitration_id, frame.data)
            if divisor is not None:
                self.core.on_rate_divisor(divisor)

    def _send_frames(self, frames) -> None:
        send_batch = getattr(self.canbus, "send_batch", None)     # grains_loopback: one write a sample
        if send_batch is not None:
            send_batch(frames)
        else:
            for frame in frames:
                self.canbus.send(frame)

    def _resume_graph_time(self, wait_s: float = RESUME_WAIT_S) -> None:
        """A restarted sim must not take the graph back to t=0: every service keeps the newest sim time
        it saw (SimClock never goes back) and would ignore our clock until it caught up. If other
        services are alive, start from the newest stamp on their heartbeats (one a wall second at least)."""
        own = f"{LIVELINESS_PREFIX}/{self.name}"
        if not [k for k in self.bus.liveliness_get(f"{LIVELINESS_PREFIX}/*") if k != own]:
            return
        newest = [0]
        heard = threading.Event()

        def on_heartbeat(hb, _key):
            if hb.service != self.name and hb.header.stamp_ns > 0:
                newest[0] = max(newest[0], hb.header.stamp_ns)
                heard.set()
        sub = self.bus.subscribe("heartbeat", on_heartbeat)
        heard.wait(wait_s)
        try:
            sub.undeclare()
        except Exception:       # a fake bus hands back a plain entry
            pass
        if newest[0] > self.clock.now_ns():
            log.warning("resuming the graph's sim time at %.3f s", newest[0] / 1e9)
            self.clock.advance_to(newest[0] + RESUME_MARGIN_NS)
            self.counters["resumed_at_s"] = round(newest[0] / 1e9, 3)

    def run(self) -> None:
        self._can_reader.start()
        self._resume_graph_time()
        self.core.run(self.stop)

    def close(self) -> None:
        self.stop.set()
        gate = self.core.gate
        if gate.waits:
            log.info("flow control waited %d times, behind each time: %s", gate.waits,
                     ", ".join(f"{c} {n}" for c, n in gate.waited_on.items()))
        self.canbus.shutdown()          # wakes the reader's recv
        if self._can_reader.is_alive():
            self._can_reader.join(timeout=CAN_RECV_TIMEOUT_S + 1.0)


def main(argv: list[str] | None = None) -> int:
    return run_service(Sim, argv)


if __name__ == "__main__":
    sys.exit(main())
