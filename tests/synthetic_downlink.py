"""A synthetic downlink for the ground page's tests and screenshots.

`RoverStory` feeds stamped rover messages to the real summariser core (services/summariser/core.py)
on a virtual rover clock and closes windows into DownlinkSummaries stamped and sequenced as the space
link delivers them (link_epoch, summary_seq); `publish` puts one on the ground router the way the
link does. Nothing here sleeps: the caller decides when a window is sent.
"""
from __future__ import annotations

import math
import time

from shared.messages import (CalibrationInfo, DetectorStatus, DownlinkSummary, ExploreCommand, ExploreStatus, Header,
                             Heartbeat, JammingAlarm, MapSummary, RakeCommand, RakeOutcome, RakeResult, StopCommand,
                             WrenchSample)
from services.summariser.core import Summariser

NS = 1_000_000_000
SERVICES = ("ft_reader", "arm_driver", "jamming_detector", "explorer", "logger", "summariser")


class RoverStory:
    def __init__(self, window_s: float = 0.2, t0_s: float = 100.0, budget_bytes: int = 4096, epoch: str = "synthetic0001"):
        self.window_ns = int(window_s * NS)
        self.now_ns = int(t0_s * NS)
        self.core = Summariser(budget_bytes, start_ns=self.now_ns)
        self.epoch = epoch
        self.seq = 0
        self.hseq = 0

    def _h(self, cls, stamp_ns=None) -> Header:
        self.hseq += 1
        return Header(schema_name=cls.SCHEMA, schema_version=cls.VERSION, stamp_ns=stamp_ns or self.now_ns,
                      wall_ns=time.time_ns(), seq=self.hseq, source="synthetic")

    def feed(self, topic: str, msg) -> None:
        msg.header = self._h(type(msg), msg.header.stamp_ns or None)
        self.core.on_message(topic, msg)

    # --- what happens on the rover ------------------------------------------------------------------
    def heartbeats(self, ready=None, skip=()) -> None:
        ready = ready or {}
        for i, svc in enumerate(SERVICES):
            if svc not in skip:
                self.feed("heartbeat", Heartbeat(service=svc, pid=1000 + i, uptime_s=self.now_ns / NS,
                                                 ready=ready.get(svc, True), detail="" if ready.get(svc, True) else "no calibration"))

    def force(self, rake_id=None, n=12, base=2.0, spike=0.0) -> None:
        """n samples over the coming window (the last one `spike` N higher)."""
        step = self.window_ns // (n + 1)
        for i in range(n):
            t = self.now_ns + (i + 1) * step
            f = base + 0.3 * math.sin(i) + (spike if i == n - 1 else 0.0)
            w = WrenchSample(fx=f, fy=0.0, fz=-5.0, tx=0, ty=0, tz=0, f_xy=f, sample_ns=t, sensor_seq=self.hseq + i,
                             rake_id=rake_id, tared=True)
            w.header.stamp_ns = t
            self.feed("wrench", w)

    def rake_command(self, rake_id, start=(0.1, 0.1), goal=(0.4, 0.1)) -> None:
        self.feed("rake_cmd", RakeCommand(rake_id=rake_id, start=start, goal=goal, mv=0.5))

    def detector(self, rake_id, z, armed=True) -> None:
        self.feed("detector_status", DetectorStatus(armed=armed, rake_id=rake_id, trained=True, last_z=z, refits=3))

    def jamming_stop(self, rake_id, z=6.1, threshold=4.5, xy=(0.3, 0.1)) -> None:
        self.feed("stop", StopCommand(reason="jamming", rake_id=rake_id, trigger_seq=self.hseq, z=z))
        self.feed("alarm", JammingAlarm(rake_id=rake_id, x=xy[0], y=xy[1], z_score=z, score=z, threshold=threshold,
                                        f_xy=4.2, mu=2.0, sigma=0.35, trigger_seq=self.hseq, sample_ns=self.now_ns))
        self.feed("rake_result", RakeResult(rake_id=rake_id, outcome=RakeOutcome.STOPPED_BY_DETECTOR, reason="jamming",
                                            stop_xy=xy, path_s_m=0.2, duration_s=8.0))

    def arm_fault(self, rake_id) -> None:
        self.feed("rake_result", RakeResult(rake_id=rake_id, outcome=RakeOutcome.FORCE_LIMIT,
                                            reason="|F_xy| 31 N over the 30 N cap", stop_xy=(0.2, 0.3)))

    def calibration(self) -> None:
        self.feed("calibration", CalibrationInfo(material="sand", mv_star=0.5, t_star=40, threshold=4.5, cr=0.02,
                                                 av=0.01, fs=62.5, train_window=300, horizon=120))

    def map(self, slides=3, outline=True) -> None:
        nx = ny = 16
        mean = [7.0 * math.exp(-((i % nx - 10) ** 2 + (i // nx - 6) ** 2) / 8.0) for i in range(nx * ny)]
        o = [[(0.30 + 0.05 * math.cos(a / 8 * 2 * math.pi), 0.20 + 0.05 * math.sin(a / 8 * 2 * math.pi)) for a in range(8)]]
        self.feed("map", MapSummary(x0=0.0, y0=0.0, dx=0.03, nx=nx, ny=ny, mean=mean, var=[0.5] * (nx * ny),
                                    slides_done=slides, slides_budget=20, observations=40 * slides,
                                    outlines=o if outline else []))

    def explore(self, explore_id=7) -> None:
        self.feed("explore_cmd", ExploreCommand(explore_id=explore_id, slides=20, bounds=(0.0, 0.48, 0.0, 0.48),
                                                x_init=(0.01, 0.01)))

    def explore_status(self, explore_id=7, state="running", slides=3) -> None:
        self.feed("explore_status", ExploreStatus(explore_id=explore_id, state=state, slides_done=slides,
                                                  slides_budget=20, alarms=1))

    # --- the downlink -------------------------------------------------------------------------------
    def advance(self) -> None:
        """Rover time moves one window on without closing it."""
        self.now_ns += self.window_ns

    def close(self) -> DownlinkSummary:
        """The window ends (rover time moves on by one) and is delivered as the space link delivers it:
        stamped by the summariser, sequenced by the link."""
        self.now_ns += self.window_ns
        s = self.core.close_window(self.now_ns)
        self.seq += 1
        s.header = self._h(DownlinkSummary, self.now_ns)
        s.summary_seq, s.link_epoch = self.seq, self.epoch
        return s


def publish(bus, summary: DownlinkSummary) -> None:
    """Put a summary on ground/downlink/summary as the space link does (already encoded)."""
    bus.publisher("ground_summary").put_raw(summary.model_dump_json().encode())
