"""`grains bench faults`: inject faults into the running sim profile, each during a rake, and measure.

One graph (every process of deploy/processes.toml, the sandbox scene, sim --speed 1, the detector
armed with the deployed calibration) takes one fault per round, each 1.5 s into the RAKING phase of
a fresh rake on an object-free lane (3 s for the detector case of issue 14):
  kill:NAME        SIGKILL of a service; the supervisor restarts it
  kill:router_X    SIGKILL of the rover or the ground router
  sigstop          SIGSTOP of jamming_detector for 3 s, then SIGCONT (a hung process)
  can              corrupted frames (unknown ids, short payloads) and replayed old frames (out of
                   order) on the sensor's CAN hub, from a raw injector client
  frozen           the sim's sensor repeats one reading for 3 s (sim/control/fault)
  clock            rogue ClockTicks on rover/clock: sim time +100 s, then -100 s
  disk_full        the logger's file-size limit (RLIMIT_FSIZE via prlimit) set just above its file
  none             no fault (the tests' check that a rake works after one)
Figures per round (wall time from the injection): the arm halted (the sim's controller reports
`halted`: rover/hw/arm/state header wall stamp), the rake's outcome, any probe contact afterwards
(sim/truth/probe), the service back and ready (a heartbeat from the new pid with ready=True), the
clients publishing again (routers), the counters the fault should move. After the rounds: the
largest gap in rover/ft/wrench sample times in the bag around each round (MCAP files the logger
wrote), and summaries lost (what summariser published vs the ground station's ledger).
The link case runs on its own rig (services/tools/harness/link_rig.py): a 60 s outage (`--quick`:
8 s) with 10 % loss both ways, kill -9 of space_link and of ground_station during the outage.
It prints figures and never asserts.
"""
from __future__ import annotations

import os
import resource
import signal
import sqlite3
import statistics
import tempfile
import threading
import time
from pathlib import Path

SERVICES = ("sim", "ft_reader", "arm_driver", "jamming_detector", "explorer", "logger", "summariser",
            "space_link", "ground_station")
GROUND = ("ground_station",)
LANE_Y = (0.08, 0.13, 0.18, 0.30, 0.35)          # object-free rows of sandbox_square, clear of the walls
                                                  # and of the brick (y 0.21-0.29) with the spiral's 2 CR swing
LANE_X = (0.06, 0.16)
FAULT_AFTER_S = 1.5                               # wall seconds into RAKING
DETECTOR_KILL_AFTER_S = 3.0                       # issue 14's case
HALT_WAIT_S = 10.0
BACK_WAIT_S = 30.0
HALTED_MODES = ("halted", "idle", "fault")
TARGETS = {"halt_ms_p99": 50.0, "contacts": 0, "back_s_max": 3.0, "bag_gap_s_max": 1.0, "summaries_lost": 0}


def bench_faults_arguments(p) -> None:
    p.add_argument("--quick", action="store_true", help="fewer rounds, an 8 s link outage")
    p.add_argument("--faults", default="", help="comma list of rounds (default: all); e.g. kill:sim,sigstop")
    p.add_argument("--outage-s", type=float, default=60.0, help="link outage of the link case")
    p.add_argument("--no-link", action="store_true", help="skip the link case")


def all_rounds(quick: bool) -> list[str]:
    if quick:
        return ["kill:jamming_detector", "kill:ft_reader", "kill:logger", "sigstop", "kill:router_rover",
                "frozen", "can", "clock", "disk_full"]
    return ([f"kill:{s}" for s in SERVICES] + ["kill:router_rover", "kill:router_ground", "sigstop", "can",
                                                 "frozen", "clock", "disk_full"])


class FaultRig:
    """A supervised sim graph plus the observers the rounds need (arm state, summaries, ground heartbeats)."""

    def __init__(self, run_dir: str | None = None):
        from services.supervisor.main import SupervisedGraph
        from shared.procs import free_port_block

        self.port = free_port_block()
        self.run_dir = run_dir or tempfile.mkdtemp(prefix="grains-bench-faults-")
        self.bag_dir = Path(self.run_dir) / "bag"
        self.graph = SupervisedGraph("sim", rover_port=self.port, ground_port=self.port + 1, log_dir=self.run_dir,
                                     extra_args={"logger": ["--out", str(self.bag_dir)]})
        self._stop = threading.Event()
        self.session = None
        self.ground = None
        self.lock = threading.Lock()
        self.arm_states: list[tuple[int, str, int]] = []     # (wall_ns of the sim, mode, receipt mono ns)
        self.summaries: list[tuple[int, int]] = []           # (header.wall_ns, header.seq) as published
        self.ground_hb: dict[str, object] = {}
        self.hb_seen: dict[str, int] = {}                    # service -> receipt monotonic ns of its last heartbeat
        self.lane = 0
        self.last_back_phases: dict = {}

    # --- start / stop ---------------------------------------------------------------------------------
    def start(self, wall_s: float = 240.0) -> float:
        from services.tools.harness.harness import GraphSession
        from shared.bus import ZenohBus
        from shared.zenoh_config import client_config

        t0 = time.monotonic()
        self.graph.start()
        self.graph.supervise_in_background(self._stop)
        s = self.session = GraphSession(connect=self.graph.sup.endpoint_for("rover"),
                                        credentials=self.graph.credentials_for("rover"), name="bench_faults")
        s.bus.subscribe("arm_hw_state", self._on_arm)
        s.bus.subscribe("downlink", lambda m, _k: self.summaries.append((m.header.wall_ns, m.header.seq)))
        s.bus.subscribe("heartbeat", lambda hb, _k: self.hb_seen.__setitem__(hb.service, time.monotonic_ns()))
        self.ground = ZenohBus("bench_faults", client_config(self.graph.sup.endpoint_for("ground"),
                                                            credentials=self.graph.credentials_for("ground")))
        self.ground.subscribe("ground_heartbeat", self._on_ground_hb)
        self.pub_stop = s.bus.publisher("stop")
        self.pub_fault = s.bus.publisher("sim_fault")
        self.pub_clock = s.bus.publisher("clock")
        s.wait_graph_armed(self.graph, wall_s=wall_s, armed_wall_s=wall_s)
        s.wait(lambda: "ground_station" in self.ground_hb, None, "the ground station", wall_s=wall_s)
        return time.monotonic() - t0

    def close(self) -> float:
        for bus in (self.session, self.ground):
            if bus is not None:
                bus.close()
        self._stop.set()
        return self.graph.stop()

    def _on_arm(self, st, _key) -> None:
        with self.lock:
            self.arm_states.append((st.header.wall_ns, st.mode, time.monotonic_ns()))
            if len(self.arm_states) > 20000:
                del self.arm_states[:10000]

    def _on_ground_hb(self, hb, _key) -> None:
        self.ground_hb[hb.service] = hb
        self.hb_seen[hb.service] = time.monotonic_ns()

    # --- helpers --------------------------------------------------------------------------------------
    def heartbeat(self, name: str):
        return self.ground_hb.get(name) if name in GROUND else self.session.heartbeats.get(name)

    def pid(self, name: str) -> int | None:
        return next((r["pid"] for r in self.graph.sup.table() if r["name"] == name), None)

    def first_halt_after(self, t_wall_ns: int):
        """Wall ns (sim's stamp) of the first controller state `halted`/idle after t, or None."""
        with self.lock:
            return next((w for w, mode, _r in self.arm_states if w >= t_wall_ns and mode in HALTED_MODES), None)

    def start_rake(self):
        from services.tools.harness.harness import RakeRecord
        from shared.messages import RakeCommand

        s = self.session
        y = LANE_Y[self.lane % len(LANE_Y)]
        self.lane += 1
        s._rake_seq += 1
        cmd = RakeCommand(rake_id=s._rake_seq, start=(LANE_X[0], y), goal=(LANE_X[1], y), kind="spiral", cr=0.02,
                          av=0.01, mv=0.4, depth=0.04, purpose="survey", requester=s.bus.source)
        rec = RakeRecord(cmd)
        s.rakes[cmd.rake_id] = rec
        s._current = rec
        s.pub_rake.put(cmd)
        return rec

    def wait_raking(self, rec, wall_s: float = 60.0) -> None:
        self.session.wait(lambda: (rec.raking_since_ns not in (None,)) or rec.done.is_set(), None,
                          f"rake {rec.cmd.rake_id} raking", wall_s=wall_s)

    def wait_idle_and_ready(self, wall_s: float = 90.0) -> None:
        """Before a round: every service heartbeating and ready, the detector armed, the arm at rest."""
        s = self.session
        names = [p.name for p in self.graph.registry.for_profile("sim")]

        def ok():
            hbs = {n: self.heartbeat(n) for n in names}
            return (all(h is not None and h.ready for h in hbs.values())
                    and all(r["state"] == "running" for r in self.graph.sup.table())
                    and (s.last_probe is None or s.last_probe.state.value == "idle"))
        s.wait(ok, None, "an idle, ready graph", wall_s=wall_s)

    def operator_stop(self, rec) -> None:
        """End a rake the fault left running (only while it rakes: a stop would halt its retract too)."""
        from shared.messages import StopCommand
        st = self.session.last_probe
        if not rec.done.is_set() and st is not None and st.rake_id == rec.cmd.rake_id and st.state.value == "raking":
            self.pub_stop.put(StopCommand(reason="bench_faults: round over"))


def _back_ready(rig: FaultRig, name: str, old_pid: int | None, t0: float, wall_s: float = BACK_WAIT_S):
    """Seconds from t0 until a heartbeat with ready=True from a new pid of `name` (None: not within wall_s)."""
    deadline = t0 + wall_s
    phases = rig.last_back_phases = {}
    while time.monotonic() < deadline:
        hb, pid = rig.heartbeat(name), rig.pid(name)
        if pid is not None and pid != old_pid:
            phases.setdefault("spawned_s", round(time.monotonic() - t0, 3))
            if hb is not None and hb.pid == pid:
                phases.setdefault("first_heartbeat_s", round(time.monotonic() - t0, 3))
                if hb.ready:
                    return time.monotonic() - t0
        time.sleep(0.01)    # polling the heartbeat table against a deadline
    return None


def _clients_back(rig: FaultRig, segment: str, t_kill_mono_ns: int, t0: float, wall_s: float = BACK_WAIT_S):
    """Seconds from t0 until every client of the segment's router has been heard from after the kill."""
    names = [p.name for p in rig.graph.registry.for_profile("sim") if p.segment == segment]
    deadline = t0 + wall_s
    while time.monotonic() < deadline:
        if all(rig.hb_seen.get(n, 0) > t_kill_mono_ns for n in names):
            return time.monotonic() - t0
        time.sleep(0.01)    # polling against a deadline
    return None


def _counters(rig: FaultRig, name: str) -> dict:
    hb = rig.heartbeat(name)
    return dict(hb.counters) if hb is not None else {}


def _delta(after: dict, before: dict, keys) -> dict:
    return {k: after.get(k, 0) - before.get(k, 0) for k in keys if k in after}


def run_round(rig: FaultRig, fault: str) -> dict:
    s = rig.session
    rig.wait_idle_and_ready()
    rec = rig.start_rake()
    rig.wait_raking(rec)
    out: dict = {"fault": fault, "rake_id": rec.cmd.rake_id}
    if rec.done.is_set():
        out["error"] = f"rake ended before the fault: {rec.result.outcome.value if rec.result else '?'}"
        return out
    wait = DETECTOR_KILL_AFTER_S if fault == "kill:jamming_detector" else FAULT_AFTER_S
    t_end = time.monotonic() + wait
    while time.monotonic() < t_end and not rec.done.is_set():
        time.sleep(0.01)    # the fault goes in `wait` seconds into the rake
    ft0, det0, log0, sim0, arm0 = (_counters(rig, n) for n in ("ft_reader", "jamming_detector", "logger", "sim",
                                                                "arm_driver"))
    kind, _, name = fault.partition(":")
    t_wall_ns, t0 = time.time_ns(), time.monotonic()
    t_mono_ns = time.monotonic_ns()
    out["sim_t_s"] = s.clock.now_ns() / 1e9
    arm_affected = True
    if kind == "kill":
        old = rig.pid(name)
        os.kill(old, signal.SIGKILL)
        # the sim is the arm controller: its motion ends with the process (no halt to measure)
        arm_affected = name in ("ft_reader", "arm_driver", "jamming_detector", "router_rover")
    elif kind == "sigstop":
        pid = rig.pid("jamming_detector")
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)     # the fault itself: a process hung for 3 s
        os.kill(pid, signal.SIGCONT)
    elif kind == "can":
        out["injected"] = _inject_can(rig)
        arm_affected = False
    elif kind == "frozen":
        from shared.messages import SimFaultCommand
        rig.pub_fault.put(SimFaultCommand(kind="freeze_sensor", duration_s=3.0))
    elif kind == "clock":
        from shared.messages import ClockTick
        now = s.clock.now_ns()
        rig.pub_clock.put(ClockTick(sim_time_ns=now + 100_000_000_000))
        time.sleep(0.2)     # the second half of the fault: a jump back
        rig.pub_clock.put(ClockTick(sim_time_ns=max(0, now - 100_000_000_000)))
        arm_affected = False    # the ticks are rejected (counted): force and time stay trustworthy
    elif kind == "disk_full":
        out.update(_fill_disk(rig))
        arm_affected = False
    elif kind == "none":        # a plain rake (after a fault: does the graph still rake?)
        arm_affected = False
    # --- recovery, watched from the kill on (in parallel with the arm) ---
    back: dict = {}
    watcher = None
    if kind == "kill":
        seg = name.split("_", 1)[1] if name.startswith("router_") else None
        watcher = threading.Thread(target=lambda: back.update(
            clients_back_s=_round(_clients_back(rig, seg, t_mono_ns, t0))) if seg else back.update(
            back_s=_round(_back_ready(rig, name, old, t0)), back_phases=dict(rig.last_back_phases)), daemon=True)
        watcher.start()
    # --- the arm ---
    halt_deadline = t0 + HALT_WAIT_S
    halt_ns = None
    while time.monotonic() < halt_deadline:
        halt_ns = rig.first_halt_after(t_wall_ns)
        if halt_ns is not None or (not arm_affected and time.monotonic() - t0 > (0.0 if kind == "none" else 4.0)):
            break
        time.sleep(0.005)   # polling the observed controller states against a deadline
    out["arm_affected"] = arm_affected
    out["halt_ms"] = round((halt_ns - t_wall_ns) / 1e6, 1) if halt_ns is not None else None
    if watcher is not None:
        watcher.join(BACK_WAIT_S + 5.0)
        out.update(back)
    if kind == "disk_full":
        out.update(_disk_full_after(rig, out))
    rig.operator_stop(rec)
    # A killed arm driver takes its rake's result with it: once its successor is back and idle,
    # no result will come (waiting the 20 s out was a third of the round).
    orphaned = kind == "kill" and name == "arm_driver"

    def ended() -> bool:
        st = s.last_probe
        return rec.done.is_set() or (orphaned and out.get("back_s") is not None and st is not None
                                     and st.state.value == "idle")
    try:
        s.wait(ended, None, f"rake {rec.cmd.rake_id}'s result", wall_s=20.0)
    except Exception:       # the driver that ran the rake died with it: no result ever comes
        pass
    if not rec.done.is_set():
        out["no_result"] = True
    out["outcome"] = rec.result.outcome.value if rec.result else None
    out["reason"] = rec.result.reason[:90] if rec.result else None
    out["contact_after"] = any(c for stamp, *_r, c in rec.truth if stamp >= out["sim_t_s"] * 1e9)
    time.sleep(1.2)     # one more heartbeat of each, so the counters include the fault
    ft1, det1, log1, sim1, arm1 = (_counters(rig, n) for n in ("ft_reader", "jamming_detector", "logger", "sim",
                                                                "arm_driver"))
    if kind in ("can", "frozen", "clock"):
        out["ft_reader"] = _delta(ft1, ft0, ("bad_frames", "out_of_order", "incomplete", "lost", "gaps",
                                             "frozen_events", "frozen_samples", "time_resyncs", "stale_events"))
        out["arm_driver"] = _delta(arm1, arm0, ("invalid_force", "aborts", "clock_jumps_rejected",
                                                "clock_backward_ticks"))
        out["jamming_detector"] = _delta(det1, det0, ("clock_jumps_rejected", "clock_backward_ticks"))
        out["sim"] = _delta(sim1, sim0, ("frozen_sensor", "halts"))
    out["t_end_sim_s"] = s.clock.now_ns() / 1e9
    return out


def _round(v):
    return None if v is None else round(v, 3)


def _inject_can(rig: FaultRig) -> dict:
    """Corrupted and replayed frames on the sensor's CAN hub, from a client that never hosts it."""
    import can

    from shared.zenoh_config import SIM_CAN_PORT_OFFSET, endpoint
    import shared.can_loopback  # noqa: F401  (registers the grains_loopback interface)

    bus = can.Bus(interface="grains_loopback", channel=endpoint(rig.port + SIM_CAN_PORT_OFFSET), hub=False)
    seen: list[can.Message] = []
    try:
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and len(seen) < 30:      # record some real frames to replay
            m = bus.recv(timeout=0.1)
            if m is not None:
                seen.append(m)
        n = {"unknown_id": 0, "short": 0, "replayed": 0}
        for k in range(20):
            bus.send(can.Message(arbitration_id=0x7F0 + (k % 8), data=bytes([0xFF] * 8), is_extended_id=False))
            n["unknown_id"] += 1
            if seen:
                bus.send(can.Message(arbitration_id=seen[k % len(seen)].arbitration_id, data=b"\x01",
                                     is_extended_id=False))
                n["short"] += 1
        for m in seen[:24]:                                      # old samples again: out of order
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
            n["replayed"] += 1
        return n
    finally:
        bus.shutdown()


def _fill_disk(rig: FaultRig) -> dict:
    """The logger's file-size limit just above the file it is writing: its next chunks cannot go out."""
    pid = rig.pid("logger")
    files = sorted(rig.bag_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    size = files[-1].stat().st_size if files else 0
    limit = size + 64 * 1024
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    return {"logger_pid": pid, "fsize_limit": limit, "file": files[-1].name if files else None,
            "restarts": {r["name"]: r["restarts"] for r in rig.graph.sup.table()}}


def _disk_full_after(rig: FaultRig, out: dict) -> dict:
    """Watch the logger for 8 s at the limit, then lift it."""
    res: dict = {}
    t_end = time.monotonic() + 8.0
    while time.monotonic() < t_end:
        time.sleep(0.1)     # the fault lasts 8 s
    pid = rig.pid("logger")
    res["logger_same_pid"] = pid == out["logger_pid"]
    hb = rig.heartbeat("logger")
    res["logger_detail"] = hb.detail[:100] if hb else None
    res["logger_ready"] = hb.ready if hb else None
    res["logger_counters"] = {k: v for k, v in (hb.counters if hb else {}).items()
                              if k in ("write_errors", "dropped", "disk_full", "dropped_disk_full", "files")}
    restarts = {r["name"]: r["restarts"] for r in rig.graph.sup.table()}
    res["others_restarted"] = [n for n, k in restarts.items() if n != "logger" and k != out["restarts"].get(n)]
    if pid is not None:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    if out.get("file"):
        from shared import bag
        path = rig.bag_dir / out["file"]
        try:
            res["file_readable"] = {"messages": bag.info(path).message_count}
        except Exception as exc:      # a cut file: recover is the answer, report what info said
            res["file_readable"] = f"info failed ({type(exc).__name__}); recover: " + _recover(path)
    return res


def _recover(path: Path) -> str:
    from shared import bag
    try:
        r = bag.recover(path, path.with_suffix(".recovered.mcap"))
        return f"{r.__dict__}"
    except Exception as exc:
        return f"recover failed: {exc}"


# --- after the rounds: the bag and the downlink ------------------------------------------------------
def bag_gaps(bag_dir: Path, rounds: list[dict]) -> None:
    """Largest hole in rover/ft/wrench sample times (sim s) from a round's fault to its end, per round."""
    import numpy as np

    from shared import bag
    stamps: list[int] = []
    for path in sorted(p for p in bag_dir.glob("*.mcap") if not p.name.endswith(".recovered.mcap")):
        try:
            found = [msg.sample_ns for _key, _t, msg in bag.iter_messages(path, topics=["wrench"])]
        except Exception:       # an unfinished file (killed logger, full disk): salvage it first
            rec = path.with_name(path.stem + ".recovered.mcap")
            try:
                if not rec.exists():
                    bag.recover(path, rec)
                found = [msg.sample_ns for _key, _t, msg in bag.iter_messages(rec, topics=["wrench"])]
            except Exception:
                found = []
        stamps += found
    if not stamps:
        return
    t = np.unique(np.asarray(stamps, dtype=np.int64))
    period = float(np.median(np.diff(t))) if len(t) > 2 else 0.016e9
    for r in rounds:
        if "sim_t_s" not in r:
            continue
        lo, hi = int((r["sim_t_s"] - 1.0) * 1e9), int(r["t_end_sim_s"] * 1e9)
        w = t[(t >= lo) & (t <= hi)]
        if len(w) < 2:
            r["bag_gap_s"] = None
            continue
        r["bag_gap_s"] = round(max(0.0, (float(np.diff(w).max()) - period) / 1e9), 3)
        r["bag_samples"] = int(len(w))


def summaries_lost(rig: FaultRig, wall_s: float) -> dict:
    """Every summary the summariser published (by wall stamp and seq) in the ground ledger?"""
    from shared.messages import DownlinkSummary

    ledger_path = Path(rig.run_dir) / "ground" / "ground_ledger.sqlite"

    def ledger():
        if not ledger_path.exists():
            return []
        db = sqlite3.connect(f"file:{ledger_path}?mode=ro", uri=True)
        try:
            rows = list(db.execute("SELECT payload FROM delivered ORDER BY rowid"))
        except sqlite3.OperationalError:
            rows = []
        finally:
            db.close()
        return [DownlinkSummary.model_validate_json(r[0]) for r in rows]
    produced = set(rig.summaries)
    deadline = time.monotonic() + wall_s
    got: list = []
    while time.monotonic() < deadline:
        got = ledger()
        if produced <= {(g.header.wall_ns, g.header.seq) for g in got}:
            break
        time.sleep(0.5)     # polling the ledger against a deadline
    keys = [(g.header.wall_ns, g.header.seq) for g in got]
    return {"produced": len(produced), "delivered": len(keys), "lost": len(produced - set(keys)),
            "duplicates": len(keys) - len(set(keys))}


def link_case(outage_s: float, quick: bool) -> dict:
    """Outage + 10 % loss both ways on the link rig; kill -9 of space_link and of ground_station meanwhile."""
    from services.tools.harness.link_rig import LinkRig
    from shared.procs import free_port_block

    tmp = Path(tempfile.mkdtemp(prefix="grains-bench-faults-link-"))
    out: dict = {"outage_s": outage_s, "loss": 0.1}
    t0 = time.monotonic()
    with LinkRig(tmp, free_port_block(), delay_s=1.3, loss=0.1, seed=3, outage=(4.0, outage_s)) as rig:
        published: list[int] = []
        rig.rover_bus.subscribe("downlink", lambda s, _k: published.append(s.header.seq))
        rig.start_summariser("--window-s", "1", "--reoffer-s", "1", "--budget-bytes", "1024")

        def wait(cond, limit):
            end = time.monotonic() + limit
            while time.monotonic() < end and not cond():
                time.sleep(0.1)     # polling against a deadline
            return cond()
        wait(lambda: time.monotonic() - t0 > 4.0 + outage_s / 3, outage_s + 30)
        rig.link.send_signal(signal.SIGKILL)
        rig.link.wait(5)
        # the restarted link keeps the outage's remaining part (its schedule counts from its own start)
        remaining = max(1.0, 4.0 + outage_s - (time.monotonic() - t0))
        rig.link_args = [a for a in rig.link_args]
        i = rig.link_args.index("--outage-at")
        rig.link_args[i + 1], rig.link_args[i + 3] = "0", f"{remaining:.1f}"
        rig.start_link()
        wait(lambda: time.monotonic() - t0 > 4.0 + outage_s * 2 / 3, outage_s + 30)
        rig.ground.send_signal(signal.SIGKILL)
        rig.ground.wait(5)
        rig.start_ground()
        wait(lambda: time.monotonic() - t0 > 4.0 + outage_s + 2, outage_s + 30)
        target = max(published) if published else 0
        out["produced_by_outage_end"] = target
        ok = wait(lambda: (lambda s: bool(s) and s[-1] >= target)([x.header.seq for x in rig.ledger()]),
                  120 if not quick else 60)
        seqs = [x.header.seq for x in rig.ledger()]
        out["delivered"] = len(seqs)
        out["in_order_once"] = seqs == list(range(1, len(seqs) + 1))
        out["lost"] = len(set(range(1, target + 1)) - set(seqs))     # of those produced by the outage's end
        out["duplicates"] = len(seqs) - len(set(seqs))
        out["drained_s_after_outage"] = round(time.monotonic() - t0 - 4.0 - outage_s, 1) if ok else None
    return out


def bench_faults(args) -> dict:
    rounds = [f.strip() for f in args.faults.split(",") if f.strip()] or all_rounds(args.quick)
    rig = FaultRig()
    res: dict = {"run_dir": rig.run_dir, "machine": "shared 2-core machine: timings are rough"}
    results: list[dict] = []
    try:
        res["startup_s"] = round(rig.start(), 1)
        for f in rounds:
            try:
                results.append(run_round(rig, f))
            except Exception as exc:      # one broken round must not hide the others' figures
                results.append({"fault": f, "error": f"{type(exc).__name__}: {exc}"})
        res["summaries"] = summaries_lost(rig, 60.0 if not args.quick else 30.0)
    finally:
        res["shutdown_s"] = round(rig.close(), 2)
    bag_gaps(rig.bag_dir, results)
    res["rounds"] = results
    if not args.no_link:
        res["link"] = link_case(8.0 if args.quick else args.outage_s, args.quick)
    res["figures_vs_targets"] = _figures(results, res)
    return res


def _figures(results: list[dict], res: dict) -> dict:
    halts = [r["halt_ms"] for r in results if r.get("arm_affected") and r.get("halt_ms") is not None]
    backs = [r["back_s"] for r in results if r.get("back_s") is not None]
    gaps = [r["bag_gap_s"] for r in results if r.get("bag_gap_s") is not None and r["fault"].startswith("kill")]
    lost = res.get("summaries", {}).get("lost")
    link_lost = res.get("link", {}).get("lost")
    return {
        "halt_ms_p99": [max(halts) if halts else None, TARGETS["halt_ms_p99"]],
        "halt_ms_median": statistics.median(halts) if halts else None,
        "not_halted": [r["fault"] for r in results if r.get("arm_affected") and r.get("halt_ms") is None],
        "contacts": [sum(bool(r.get("contact_after")) for r in results), TARGETS["contacts"]],
        "back_s_max": [max(backs) if backs else None, TARGETS["back_s_max"]],
        "not_back": [r["fault"] for r in results if r["fault"].startswith("kill:") and "router" not in r["fault"]
                     and r.get("back_s") is None],
        "bag_gap_s_max": [max(gaps) if gaps else None, TARGETS["bag_gap_s_max"]],
        "summaries_lost": [lost, TARGETS["summaries_lost"]],
        "link_summaries_lost": [link_lost, TARGETS["summaries_lost"]],
    }
