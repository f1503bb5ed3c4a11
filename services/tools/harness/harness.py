"""A mission harness: drive a running sim graph from outside, the way an operator or a test would.

`GraphSession` starts the sim profile under a `SupervisedGraph` (or attaches to a running one),
opens a client bus with the profile's credentials, follows the sim clock, and offers the steps a
mission is made of: switch the simulated world, wait for the detector to arm, upload a calibration,
run one rake and collect what happened (force samples, probe states, alarms, stops, ground truth),
run an exploration. It is a harness, not onboard code: it may read the sim's ground truth.

Deadlines are in sim time (the harness follows the sim clock), with a wall-time stall guard: if the
sim clock stops moving for `stall_s` wall seconds, the step fails instead of waiting forever.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from shared import topics as T
from shared.bus import ZenohBus
from shared.clock import SimClock
from shared.messages import (CalibrationUpload, ExploreCommand, Heartbeat, RakeCommand, RakeOutcome, RakeResult,
                             RakeState, SimWorldCommand)
from shared.zenoh_config import client_config

log = logging.getLogger("grains.harness")


class MissionError(RuntimeError):
    """A mission step failed; the message says which and why."""


@dataclass
class RakeRecord:
    """Everything the harness saw of one rake."""
    cmd: RakeCommand
    result: RakeResult | None = None
    samples: list = field(default_factory=list)      # (sensor_seq, sample_ns, fx, fy, f_xy) while RAKING
    states: list = field(default_factory=list)       # (stamp_ns, x, y, state)
    truth: list = field(default_factory=list)        # (stamp_ns, x, y, gap_m, contact)
    alarms: list = field(default_factory=list)
    stops: list = field(default_factory=list)
    raking_since_ns: int | None = None
    done: threading.Event = field(default_factory=threading.Event)

    def trace(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_s from the start of raking, |F_xy|) of the samples taken while raking."""
        if not self.samples:
            return np.zeros(0), np.zeros(0)
        a = np.array([(s[1], s[4]) for s in self.samples], dtype=float)
        return (a[:, 0] - a[0, 0]) / 1e9, a[:, 1]

    @property
    def contact(self) -> bool:
        return any(t[4] for t in self.truth)

    @property
    def min_gap_m(self) -> float | None:
        return min((t[3] for t in self.truth), default=None)


def rover_services(graph, profile: str = "sim") -> list[str]:
    """The rover-segment services of a SupervisedGraph's profile: what a session waits for at start."""
    return [p.name for p in graph.registry.for_profile(profile) if p.segment == "rover"]


class GraphSession:
    """A client of a sim graph. Use as a context manager; `close()` never stops a graph it did not start."""

    def __init__(self, *, connect: str, credentials=None, name: str = "harness", stall_s: float = 60.0):
        self.clock = SimClock()
        self.bus = ZenohBus(name, client_config(connect, credentials=credentials), clock=self.clock, retry_s=20.0)
        self.bus.liveliness_token(T.session_liveliness_key("operator"))   # the harness acts as the operator
        self.stall_s = stall_s
        self.on_wait_tick = None
        self.last_probe = None
        self._lock = threading.Lock()
        self.rakes: dict[int, RakeRecord] = {}
        self.heartbeats: dict[str, Heartbeat] = {}
        self.scene = None
        self.calibration = None
        self.explore_status = None
        self.maps: list = []
        self.presence: list[tuple[float, float]] = []          # 7-observations (alarm points)
        self.paths: dict[int, list[tuple[float, float]]] = {}   # slide -> 0-observations along its path
        self.detector_status = None
        # every JammingAlarm of the session, whoever commanded the rake, with the SceneTruth then in force
        self.alarm_log: list = []
        self._rake_seq = int(time.time()) % 100_000 * 1000
        self._current: RakeRecord | None = None
        b = self.bus
        b.subscribe("clock", lambda tick, _k: self.clock.on_tick(tick))
        b.subscribe("heartbeat", self._on_heartbeat)
        b.subscribe("rake_result", self._on_result)
        b.subscribe("probe_state", self._on_state)
        b.subscribe("wrench", self._on_wrench)
        b.subscribe("alarm", self._on_alarm)
        b.subscribe("stop", lambda s, _k: self._to_current("stops", s))
        b.subscribe("truth", self._on_truth)
        b.subscribe("scene", lambda s, _k: setattr(self, "scene", s))
        b.subscribe("calibration", lambda c, _k: setattr(self, "calibration", c))
        b.subscribe("detector_status", lambda s, _k: setattr(self, "detector_status", s))
        b.subscribe("explore_status", lambda s, _k: setattr(self, "explore_status", s))
        b.subscribe("map", lambda m, _k: self.maps.append(m))
        b.subscribe("observation", self._on_observation)
        self.pub_rake = b.publisher("rake_cmd")
        self.pub_world = b.publisher("sim_world")
        self.pub_upload = b.publisher("calibration_cmd")
        self.pub_explore = b.publisher("explore_cmd")

    # --- bus callbacks --------------------------------------------------------------------------------
    def _on_heartbeat(self, hb, _key) -> None:
        self.heartbeats[hb.service] = hb

    def _on_result(self, res, _key) -> None:
        rec = self.rakes.get(res.rake_id)
        if rec is not None:
            rec.result = res
            rec.done.set()

    def _on_state(self, st, _key) -> None:
        self.last_probe = st
        rec = self.rakes.get(st.rake_id) if st.rake_id is not None else None
        if rec is None:
            return
        rec.states.append((st.header.stamp_ns, st.x, st.y, st.state.value))
        if st.state == RakeState.RAKING and rec.raking_since_ns is None:
            rec.raking_since_ns = st.header.stamp_ns
        elif st.state != RakeState.RAKING and rec.raking_since_ns is not None:
            rec.raking_since_ns = -1     # raking is over: later samples are not part of the rake

    def _on_wrench(self, w, _key) -> None:
        rec = self.rakes.get(w.rake_id) if w.rake_id is not None else None
        if rec is not None and rec.raking_since_ns not in (None, -1) and w.sample_ns >= rec.raking_since_ns:
            rec.samples.append((w.sensor_seq, w.sample_ns, w.fx, w.fy, w.f_xy))

    def _on_alarm(self, a, _key) -> None:
        self.alarm_log.append((a, self.scene))
        rec = self.rakes.get(a.rake_id) if a.rake_id is not None else None
        if rec is not None:
            rec.alarms.append(a)

    def _on_truth(self, t, _key) -> None:
        rec = self._current
        if rec is not None and not rec.done.is_set():
            rec.truth.append((t.header.stamp_ns, t.x, t.y, t.gap_m, t.contact))

    def _on_observation(self, o, _key) -> None:
        if o.value > 0:
            self.presence.append((o.x, o.y))
        else:
            self.paths.setdefault(o.slide, []).append((o.x, o.y))

    def map_state(self, msg=None) -> dict | None:
        """A MapSummary (default: the newest) as the explorer core's map-update dict (what plot_map draws)."""
        if msg is None and not self.maps:
            return None
        msg = msg or self.maps[-1]
        return {"grid": {"x0": msg.x0, "y0": msg.y0, "dx": msg.dx, "nx": msg.nx, "ny": msg.ny}, "encoding": "list",
                "mean": np.asarray(msg.mean).reshape(msg.ny, msg.nx).tolist(),
                "var": np.asarray(msg.var).reshape(msg.ny, msg.nx).tolist(), "slides_done": msg.slides_done,
                "max_slides": msg.slides_budget, "outlines": [list(map(list, o)) for o in msg.outlines],
                "observations": msg.observations, "presence_points": [list(p) for p in self.presence]}

    def _to_current(self, what: str, msg) -> None:
        rec = self._current
        if rec is not None:
            getattr(rec, what).append(msg)

    # --- waiting ----------------------------------------------------------------------------------------
    def wait(self, cond, sim_s: float | None, what: str, wall_s: float | None = None):
        """Wait until cond() is truthy: at most `sim_s` of sim time (None: no sim deadline) and
        `wall_s` of wall time; fail if the sim clock stalls for `stall_s` wall seconds.
        `self.on_wait_tick()`, if set, is called about every 2 wall seconds (progress display)."""
        t0_sim = self.clock.now_ns()
        t0_wall = time.monotonic()
        last_sim, last_move, last_tick = t0_sim, t0_wall, t0_wall
        while True:
            value = cond()
            if value:
                return value
            now_wall = time.monotonic()
            if self.on_wait_tick is not None and now_wall - last_tick >= 2.0:
                last_tick = now_wall
                self.on_wait_tick()
            now_sim = self.clock.now_ns()
            if now_sim != last_sim:
                last_sim, last_move = now_sim, now_wall
            if sim_s is not None and now_sim - t0_sim > sim_s * 1e9:
                raise MissionError(f"timed out after {sim_s:.0f} s of sim time waiting for {what}")
            if wall_s is not None and now_wall - t0_wall > wall_s:
                raise MissionError(f"timed out after {wall_s:.0f} s waiting for {what}")
            if now_wall - last_move > self.stall_s:
                raise MissionError(f"the sim clock stopped for {self.stall_s:.0f} s while waiting for {what}")
            time.sleep(0.02)   # polling a condition against deadlines

    def wait_ready(self, services: list[str], wall_s: float = 120.0) -> None:
        """Every named service heartbeating (the sim clock must be running too)."""
        def ready():
            return all(s in self.heartbeats for s in services) and self.clock.now_ns() > 0
        self.wait(ready, None, f"services {services}", wall_s=wall_s)

    def wait_graph_armed(self, graph, wall_s: float = 180.0, armed_wall_s: float = 60.0) -> None:
        """Every rover service of `graph` (a SupervisedGraph) heartbeating, then the detector armed."""
        self.wait_ready(rover_services(graph), wall_s=wall_s)
        self.wait(self.detector_armed, None, "the detector to arm", wall_s=armed_wall_s)

    def detector_armed(self) -> bool:
        hb = self.heartbeats.get("jamming_detector")
        return bool(hb and hb.ready)

    # --- steps ---------------------------------------------------------------------------------------------
    def switch_world(self, scene: str, *, material: str | None = None, planet: str | None = None,
                     seed: int | None = None) -> None:
        before = self.scene.header.seq if self.scene is not None else -1
        self.pub_world.put(SimWorldCommand(scene=scene, material=material, planet=planet, seed=seed))
        self.wait(lambda: self.scene is not None and self.scene.header.seq != before
                  and self.scene.scene.split("[")[0] == scene, 60.0, f"the sim to load {scene}", wall_s=120.0)

    def upload_calibration(self, calibration_dict: dict, material: str) -> None:
        self.pub_upload.put(CalibrationUpload(upload_id=int(time.time()), material=material,
                                              calibration=calibration_dict, requester=self.bus.source))
        want = calibration_dict["threshold"]
        self.wait(lambda: self.detector_armed() and self.calibration is not None
                  and self.calibration.material == material and abs(self.calibration.threshold - want) < 1e-9,
                  30.0, "the detector to arm with the uploaded calibration", wall_s=120.0)

    def rake(self, *, start, goal, mv: float, kind: str = "spiral", cr: float = 0.02, av: float = 0.01,
             depth: float = 0.04, purpose: str = "survey", sim_timeout_s: float | None = None) -> RakeRecord:
        from shared.trajectory import TrajectorySpec, waypoints

        duration = waypoints(TrajectorySpec(kind, tuple(start), tuple(goal), mv, cr, av), rate_hz=50).duration_s
        self._rake_seq += 1
        cmd = RakeCommand(rake_id=self._rake_seq, start=tuple(start), goal=tuple(goal), kind=kind, cr=cr, av=av,
                          mv=mv, depth=depth, purpose=purpose, requester=self.bus.source)
        rec = RakeRecord(cmd)
        with self._lock:
            self.rakes[cmd.rake_id] = rec
            self._current = rec
        self.pub_rake.put(cmd)
        self.wait(rec.done.is_set, sim_timeout_s or (duration * 1.5 + 60.0), f"the result of rake {cmd.rake_id}")
        return rec

    def explore(self, *, explore_id: int, slides: int, bounds, x_init, seed: int = 0, mv: float | None = None,
                progress=None, sim_timeout_s: float | None = None, container=None, until_outlines: int = 0):
        self.explore_status = None
        first_map = len(self.maps)
        self.pub_explore.put(ExploreCommand(explore_id=explore_id, slides=slides, bounds=tuple(bounds),
                                            x_init=tuple(x_init), seed=seed, mv=mv, requester=self.bus.source,
                                            container=tuple(container) if container is not None else None,
                                            until_outlines=until_outlines))
        seen = [0]

        def finished():
            st = self.explore_status
            if progress is not None and st is not None and st.explore_id == explore_id and st.slides_done != seen[0]:
                seen[0] = st.slides_done
                progress(st)
            if st is None or st.explore_id != explore_id or st.state not in ("done", "failed", "refused"):
                return None
            # the final status names the map it speaks of: wait for that one (the two keys race)
            return st if st.map_seq == 0 or self.map_of(st, since=first_map) is not None else None
        return self.wait(finished, sim_timeout_s or slides * 900.0, "the exploration to finish")

    def map_of(self, status, since: int = 0):
        """The MapSummary an ExploreStatus speaks of (its map_seq), if it has arrived."""
        return next((m for m in reversed(self.maps[since:]) if m.header.seq == status.map_seq), None)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


OK_OUTCOMES = (RakeOutcome.REACHED_GOAL, RakeOutcome.STOPPED_BY_DETECTOR)
