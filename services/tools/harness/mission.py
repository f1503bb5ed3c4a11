"""`grains demo`: the whole mission in the sim, from one command, ending in a run folder.

  1. start the sim profile (every process of deploy/processes.toml's `sim` profile) on a free
     block of loopback ports, the sim clock at `--speed`, the logger writing into the run folder;
  2. calibrate in the object-free sample container through the graph: the harness switches the sim's
     world to `sample_container` (filled with the material), commands calibration rakes at
     MV 0.2 .. 0.7 (the arm accepts them without an armed detector inside its calibration area),
     collects the force samples each rake produced (the explorer's MV on EXPLORER_MV_FILLS fills,
     the others on one) and runs the offline calibration (paper Fig. 3A,
     the same code as `grains calibrate`); the result is uploaded to the detector, which arms
     (`--quick`: the deployed calibration, deploy/calibration/<material>.json, is uploaded instead);
  3. one online proximity-sensing rake toward the four buried cylinders (paper Fig. 4) at MV*: the
     detector must stop the arm before contact (checked against the sim's ground truth);
  4. explore the sandbox with the BPES explorer (paper Fig. 5) and outline the buried brick
     (`--quick`: done at the first outline, within the slide budget);
  5. stop every process, then write the report: the MCAP bag, the calibration table, the detection
     plot (the recorded rake replayed through the detector offline: the same decisions as live),
     the exploration map, the ground station's digest, and report.html with all of them.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.tools.harness.harness import GraphSession, MissionError, rover_services
from shared.procs import free_port, free_port_block, port_free
from shared.messages import RakeOutcome

log = logging.getLogger("grains.demo")

SENSING_MARGIN_M = 0.06     # > the longest precursor reach of the materials (cat litter ~4.7 cm)
WALL_CLEARANCE_M = 0.05    # the failure wedge feels the container walls too
# quick (CI): the deployed calibration (deploy/calibration/<material>.json, `grains calibrate`: six
# MVs, ~12 000 scored samples each), uploaded to the detector through the graph; the exploration is
# done at its first outline (one confirmed pair of alarms), within the full slide budget. Quick used
# to calibrate three MVs (0.3, 0.5, 0.7) itself on one ~4 500-sample pass each: 8-9 scored segments per
# MV cannot fix an extreme quantile (issue 16: in one run MV* came out 0.7 with threshold 2.93, where
# the deployed MV 0.7 row's is 6.04; the Fig. 4 rake at MV 0.7 reached the cylinder and all 4
# exploration alarms fired 11-14 cm from the brick, at per-rake thresholds 3.03-3.18, giving 2
# outlines on sand only). Calibrating enough through the graph would take ~4 min of sim time per MV.
# quick: the "find it" mission surveys a 20 x 20 cm patch of the sandbox's search area (as an operator
# would send the rover to a spot flagged by an earlier survey) instead of the whole 31 x 29 cm: the
# full area took 3-13 slides (100-340 s wall), the critical path of the test suite. The whole area
# stays the default mission and `grains bench explore` judges the planner on it.
QUICK_PATCH = (0.17, 0.37, 0.15, 0.35)
PLANET_DELAY = {"earth": "0.05", "moon": "moon", "mars": "mars-min"}   # one-way light delay of the link
EXPLORER_MV_FILLS = 4       # fills (of 4 000 scored samples each) the full demo calibrates the explorer's MV on


@dataclass(frozen=True)
class CalibrationPass:
    mv: float
    mv_index: int
    fill: int           # the container fill (world switch) it rakes
    fills: int          # fills at this MV
    lane: int           # lane within the fill (0: the world is switched first)
    pass_no: int        # 1-based, at this MV
    passes: int         # passes at this MV
    length_m: float


def calibration_sizes() -> tuple[int, int]:
    """(scored samples per fill, unscored samples at the start of a pass) of the full demo's calibration."""
    from services.jamming_detector.core import DEFAULT_HORIZON, DEFAULT_TRAIN_WINDOW, DetectorConfig

    skip = DetectorConfig(threshold=1.0, period_prior_s=1.0, train_window=DEFAULT_TRAIN_WINDOW,
                          horizon=DEFAULT_HORIZON).skip
    return 4 * DEFAULT_HORIZON, skip + DEFAULT_TRAIN_WINDOW


def calibration_plan(explorer_mv: float | None, mvs=None) -> list[CalibrationPass]:
    """The full demo's calibration passes, fill by fill. The explorer's MV row sets every exploration
    threshold, so it gets EXPLORER_MV_FILLS fills of `needed` scored samples each (one fill of 4 000
    put sand's MV 0.2 row anywhere in 3.5-6.9 over six seeds in process; four: 4.8-5.5; the deployed
    48 000 over 8 fills: 5.15); the other MVs one fill of `needed`."""
    from services.tools.worlds import sim_calibration as sc

    needed, overhead = calibration_sizes()
    plan = []
    for i, mv in enumerate(sc.CALIBRATION_MVS if mvs is None else mvs):
        fills = EXPLORER_MV_FILLS if explorer_mv is not None and abs(mv - explorer_mv) < 1e-9 else 1
        passes, length = sc.plan_passes(mv, needed * fills, overhead, min_passes=fills)
        fills = min(sc.fill_count(passes, fills), passes)
        # pass k on lane k // fills of fill k % fills, as rake_container lays them; raked fill by fill
        lanes = sorted((k % fills, k // fills) for k in range(passes))
        plan += [CalibrationPass(mv, i, fill, fills, lane, k + 1, passes, length) for k, (fill, lane) in enumerate(lanes)]
    return plan


def registry_explorer_mv(profile: str = "sim") -> float | None:
    """The MV the explorer rakes at in `profile` (its --mv in deploy/processes.toml), None if unset."""
    from shared.process_registry import load_registry

    args = load_registry().process("explorer").args_for(profile)
    at = [i for i, a in enumerate(args[:-1]) if a == "--mv"]
    return float(args[at[-1] + 1]) if at else None      # the last one wins, as in argparse


def deployed_calibration(material: str) -> Path:
    from shared.process_registry import REPO_ROOT

    return Path(REPO_ROOT) / "deploy" / "calibration" / f"{material}.json"


@dataclass
class DemoOptions:
    material: str = "sand"
    planet: str = "earth"
    speed: float = 0.0                 # 0: as fast as the slowest consumer keeps up
    seed: int = 0
    slides: int = 20
    quick: bool = False                # the CI version: the deployed calibration, done at the first outline
    out: Path = Path("runs")
    calibration: Path | None = None    # use this calibration instead of calibrating
    warm_start: bool = False           # calibrate for warm-started rakes (blind 3 revolutions; docs/blind_stretch.md)
    port: int | None = None


@dataclass
class DemoResult:
    run_dir: Path
    figures: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    ok: bool = False
    interrupted: str | None = None     # the phase Ctrl-C or SIGTERM interrupted


def validate(opts: DemoOptions) -> None:
    """Clear errors before anything starts: unknown material/planet, occupied port, missing calibration."""
    from services.sim.materials import MATERIALS
    from services.sim.materials import PLANETS

    if opts.material not in MATERIALS:
        raise MissionError(f"unknown material {opts.material!r}; known: {', '.join(sorted(MATERIALS))}")
    if opts.planet not in PLANETS:
        raise MissionError(f"unknown planet {opts.planet!r}; known: {', '.join(sorted(PLANETS))}")
    if opts.speed < 0:
        raise MissionError("--speed must be >= 0 (0 = as fast as the graph keeps up)")
    if opts.port is not None:
        from shared.zenoh_config import SIM_CAN_PORT_OFFSET
        for p in (opts.port, opts.port + 1, opts.port + SIM_CAN_PORT_OFFSET):
            if not port_free(p):
                raise MissionError(f"port {p} is in use (rover router {opts.port}, ground {opts.port + 1}, "
                                   f"sim CAN hub {opts.port + SIM_CAN_PORT_OFFSET}): choose another --port")
    if opts.calibration is None and opts.quick:
        opts.calibration = deployed_calibration(opts.material)
    if opts.calibration is not None:
        if not opts.calibration.is_file():
            raise MissionError(f"calibration file {opts.calibration} does not exist")
        from services.jamming_detector.calibration import Calibration
        try:
            cal = Calibration.load(opts.calibration)
        except (ValueError, KeyError, json.JSONDecodeError) as exc:
            raise MissionError(f"calibration file {opts.calibration} is not usable: {exc}") from None
        if cal.material != opts.material:
            raise MissionError(f"calibration {opts.calibration} is for {cal.material}, not {opts.material}")


def _say(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


class Mission:
    def __init__(self, opts: DemoOptions, run_dir: Path):
        self.opts = opts
        self.run_dir = run_dir
        self.session: GraphSession | None = None
        self.result = DemoResult(run_dir)
        self.calibration = None
        self.proximity = None
        self.current_phase: str | None = None
        self.web_port = free_port()          # the ground station's live page

    # --- graph ---------------------------------------------------------------------------------------
    def extra_args(self) -> dict[str, list[str]]:
        o = self.opts
        delay = PLANET_DELAY[o.planet]
        return {
            "sim": ["--scene", "sample_container", "--material", o.material, "--planet", o.planet,
                    "--seed", str(o.seed), "--speed", f"{o.speed:g}"],
            "jamming_detector": ["--material", o.material, "--calibration-dir", str(self.run_dir / "calibration")],
            "explorer": ["--material", o.material],
            "logger": ["--out", str(self.run_dir / "bag")],
            "space_link": ["--delay", delay],
            "ground_station": ["--delay", delay, "--web-port", str(self.web_port)],
        }

    def progress_tick(self) -> None:
        s = self.session
        now = s.clock.now_ns()
        if now == getattr(self, "_last_tick_ns", None):
            return          # nothing moved: say nothing
        self._last_tick_ns = now
        st = s.last_probe
        where = f"probe {st.state.value} at ({st.x:.3f}, {st.y:.3f}) {100 * st.progress:4.0f} %" if st else "probe -"
        print(f"[demo]   sim t = {s.clock.now_ns() / 1e9:7.1f} s   {where}", flush=True)

    # --- phases --------------------------------------------------------------------------------------
    def calibrate(self):
        """Calibration rakes in the sample container, through the graph, then Table 2."""
        from services.tools.worlds import sim_calibration as sc
        from services.jamming_detector.calibration import CalibrationRun, calibrate

        s, o = self.session, self.opts
        runs = []
        for p in calibration_plan(registry_explorer_mv()):
            if p.lane == 0:         # a freshly filled container per MV (and per fill), as in process
                s.switch_world(sc.SCENE, material=o.material, seed=o.seed * 100 + p.mv_index + 1000 * p.fill)
            mv, length = p.mv, p.length_m
            y = sc.LANE_Y0_M + p.lane * sc.LANE_PITCH_M
            start, goal = (sc.LANE_X0_M, y), (sc.LANE_X0_M + length, y)
            _say(f"calibration MV {mv:g}: pass {p.pass_no}/{p.passes}"
                 f"{f' (fill {p.fill + 1}/{p.fills})' if p.fills > 1 else ''}, "
                 f"{length:g} m spiral (~{sc.rake_samples(length, mv)} samples)")
            rec = s.rake(start=start, goal=goal, mv=mv, cr=sc.CAL_CR_M, av=sc.CAL_AV_M, depth=sc.CAL_DEPTH_M,
                         purpose="calibration")
            if rec.result.outcome != RakeOutcome.REACHED_GOAL:
                raise MissionError(f"calibration rake at MV {mv:g} ended {rec.result.outcome.value}: "
                                   f"{rec.result.reason}")
            t, f = rec.trace()
            runs.append(CalibrationRun(mv=mv, t_s=t, f_xy=f, source=f"graph:{sc.SCENE}[{o.material}] "
                                                                    f"mv{mv:g} rake {rec.cmd.rake_id}"))
        _say(f"calibrating on {sum(len(r.t_s) for r in runs)} samples from {len(runs)} rakes ...")
        from services.jamming_detector.calibration import DEFAULT_WARM_START
        cal = calibrate(runs, sc.CAL_CR_M, sc.CAL_AV_M, material=o.material,
                        warm_start=DEFAULT_WARM_START if o.warm_start else None, progress=lambda m: _say(f"  {m}"))
        self.keep_calibration(cal)
        return cal

    def keep_calibration(self, cal) -> None:
        """The calibration in force into the run folder: the file and its Table 2."""
        from services.jamming_detector.calibration import format_table

        out = self.run_dir / "calibration"
        out.mkdir(parents=True, exist_ok=True)
        cal.save(out / f"{self.opts.material}.json")
        table = format_table(cal)
        (out / "table.txt").write_text(table + "\n", encoding="utf-8")
        print(table, flush=True)

    def arm_detector(self, cal) -> None:
        _say(f"uploading the calibration: MV* {cal.mv_star:g}, T* {cal.t_star:.0f}, threshold {cal.threshold:.2f}")
        self.session.upload_calibration(cal.to_dict(), self.opts.material)
        _say("the detector is armed")

    def proximity_rake(self) -> dict:
        """Paper Fig. 4: rake toward the four cylinders at MV*; it must stop before contact."""
        from services.sim.scene import load_scene

        from services.explorer.safety import blind_advance_m

        s, o, cal = self.session, self.opts, self.calibration
        scene_name = "four_cylinders_sand"
        s.switch_world(scene_name, material=o.material, seed=o.seed)
        scene = load_scene(scene_name)
        rake = scene.rake("fig4")
        # The spiral the detector was calibrated for (CR, AV at MV*), started far enough back that the
        # detector has trained (start skip + window: it scores nothing before) and a sensing range of
        # margin remains before the first cylinder, as an operator setting up Fig. 4 would.
        blind = blind_advance_m(cal.blind_samples(cal.cr, cal.av, cal.mv_star), "spiral", cal.cr, cal.av, cal.mv_star,
                                cal.fs)
        first_face = min(ob.x - getattr(ob, "radius", 0.0) for ob in scene.objects)
        start_x = min(rake.start[0], first_face - blind - SENSING_MARGIN_M)
        wall_x = scene.bed.x_min + WALL_CLEARANCE_M
        if start_x < wall_x:
            _say(f"warning: at MV* {cal.mv_star:g} the detector trains over {100 * blind:.1f} cm of advance; the "
                 f"bed leaves only {100 * (first_face - wall_x):.1f} cm before the cylinders: starting at the wall "
                 f"clearance, the last {100 * (wall_x - start_x):.1f} cm of training are inside the sensing margin")
            start_x = wall_x
        start = (start_x, rake.start[1])
        _say(f"proximity rake toward the buried cylinders: ({start[0]:.3f}, {start[1]:.3f}) -> {rake.goal}, "
             f"MV* {cal.mv_star:g}, CR {cal.cr:g}, AV {cal.av:g} (detector trained after {100 * blind:.1f} cm)")
        rec = s.rake(start=start, goal=rake.goal, mv=cal.mv_star, cr=cal.cr, av=cal.av, depth=rake.depth_m)
        res = rec.result
        # the ground truth at the stop: the gap between rod and nearest cylinder when it halted
        gap_at_stop = rec.truth[-1][3] if rec.truth else None
        fig = {
            "rake_id": rec.cmd.rake_id, "outcome": res.outcome.value, "reason": res.reason,
            "stop_xy": list(res.stop_xy) if res.stop_xy else None, "contact": rec.contact,
            "min_gap_m": rec.min_gap_m, "gap_at_stop_m": gap_at_stop,
            "stopped_before_contact": res.outcome == RakeOutcome.STOPPED_BY_DETECTOR and not rec.contact,
            "alarm_z": rec.stops[0].z if rec.stops else None, "threshold": cal.threshold,
            "halt_latency_ms": res.halt_latency_ns / 1e6 if res.halt_latency_ns else None,
            "samples": len(rec.samples),
        }
        verdict = "stopped before contact" if fig["stopped_before_contact"] else "DID NOT stop before contact"
        _say(f"proximity rake: {res.outcome.value}, {verdict}; gap at stop "
             f"{'-' if gap_at_stop is None else f'{100 * gap_at_stop:.1f} cm'}")
        self.proximity_record = rec
        return fig

    def explore(self) -> dict:
        from services.sim.scene import load_scene
        from services.tools.bench.planning import percentiles

        s, o = self.session, self.opts
        scene_name = "sandbox_square"
        s.switch_world(scene_name, material=o.material, seed=o.seed)
        scene = load_scene(scene_name)
        sa, bed = scene.search_area, scene.bed
        bounds = (sa["x_min"], sa["x_max"], sa["y_min"], sa["y_max"])
        if o.quick:
            bounds = QUICK_PATCH
        slides = o.slides
        until = 1 if o.quick else 0      # quick: done at the first outline (a "find it" mission)
        _say(f"exploring {scene_name}: {'up to ' if until else ''}{slides} slides in x {bounds[0]:g}..{bounds[1]:g}, "
             f"y {bounds[2]:g}..{bounds[3]:g}{', done at the first outline' if until else ''}")
        final = s.explore(explore_id=int(time.time()) % 1_000_000, slides=slides, bounds=bounds,
                          x_init=(bounds[0] + 0.01, bounds[2] + 0.01), seed=o.seed, until_outlines=until,
                          container=(bed.x_min, bed.x_max, bed.y_min, bed.y_max),
                          progress=lambda st: _say(f"exploration: slide {st.slides_done}/{st.slides_budget}, "
                                                   f"{st.alarms} alarm(s)"))
        last = s.map_of(final) if final.map_seq else None     # the map the final status speaks of
        self.final_map = last
        fig = {"state": final.state, "reason": final.reason, "slides_done": final.slides_done,
               "alarms": final.alarms, "outlines": len(last.outlines) if last else 0,
               "map_messages": len(s.maps), "slides_budget": slides, "until_outlines": until,
               # what the arm waited on the live explorer before each rake (issue 12: p95 <= 1 s)
               "plan_wall_s": {"n": len(final.plan_wall_s), **percentiles(final.plan_wall_s)}}
        _say(f"exploration {final.state}: {final.slides_done} slides, {final.alarms} alarm(s), "
             f"{fig['outlines']} outline(s) {final.reason}")
        return fig


def run_demo(opts: DemoOptions) -> DemoResult:
    from services.supervisor.graph import GraphError, SupervisedGraph

    validate(opts)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = (opts.out / f"demo-{stamp}-{opts.material}-{opts.planet}").resolve()
    run_dir.mkdir(parents=True, exist_ok=False)
    mission = Mission(opts, run_dir)
    port = opts.port or free_port_block()
    t_start = time.monotonic()
    _say(f"run folder {run_dir}")
    _say(f"ground station live page: http://127.0.0.1:{mission.web_port}/ (served while the demo runs)")
    _say(f"starting the sim profile on tcp/127.0.0.1:{port} (material {opts.material}, planet {opts.planet}, "
         f"speed {'max' if opts.speed == 0 else f'{opts.speed:g}x'})")
    try:
        graph = SupervisedGraph("sim", rover_port=port, ground_port=port + 1, log_dir=str(run_dir / "graph"),
                                extra_args=mission.extra_args())
        graph.start()
    except GraphError as exc:
        raise MissionError(str(exc)) from None
    import signal
    import threading
    stop = threading.Event()
    graph.supervise_in_background(stop)
    timings = mission.result.timings_s
    phases = mission.result.figures.setdefault("phases", {})
    timings["startup"] = 0.0
    # SIGTERM ends the mission the way Ctrl-C does: the graph stops, the report says "interrupted"
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt) if threading.current_thread() is threading.main_thread() else None
    try:
        with GraphSession(connect=graph.sup.endpoint_for("rover"), credentials=graph.credentials_for("rover"),
                          name="demo") as session:
            mission.session = session
            session.on_wait_tick = mission.progress_tick
            try:
                rover = rover_services(graph)
                with _phase(mission, "startup", t0=t_start):
                    session.wait_ready(rover)
                _say(f"all {len(rover)} rover services are up ({timings['startup']:.1f} s)")
                with _phase(mission, "calibration"):
                    if opts.calibration is not None:
                        from services.jamming_detector.calibration import Calibration
                        mission.calibration = Calibration.load(opts.calibration)
                        _say(f"using calibration {opts.calibration}"
                             + (" (quick: the deployed one, not calibrating)" if opts.quick else ""))
                        mission.keep_calibration(mission.calibration)
                    else:
                        mission.calibration = mission.calibrate()
                    mission.arm_detector(mission.calibration)
                    c = mission.calibration
                    mission.result.figures["calibration"] = {
                        "source": str(opts.calibration) if opts.calibration is not None else "calibrated through the graph",
                        "mv_star": c.mv_star, "threshold": round(c.threshold, 3),
                        "scored_samples_per_mv": {f"{r.mv:g}": getattr(r, "n_scored", None) for r in c.rows}}
                with _phase(mission, "proximity_rake"):
                    mission.result.figures["proximity"] = mission.proximity_rake()
                with _phase(mission, "exploration"):
                    mission.result.figures["exploration"] = mission.explore()
            except KeyboardInterrupt:
                mission.result.interrupted = mission.current_phase or "startup"
                _say(f"interrupted during {mission.result.interrupted}: stopping the graph, writing what was done")
            finally:
                mission.result.figures["sim_time_s"] = session.clock.now_ns() / 1e9
                # the map the final status names; interrupted: the newest map so far
                mission.map_state = session.map_state(getattr(mission, "final_map", None))
    except KeyboardInterrupt:            # a second Ctrl-C while leaving the session
        mission.result.interrupted = mission.result.interrupted or mission.current_phase or "startup"
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if not mission.result.interrupted:   # interrupted: stop at once, no picture
            from services.tools.harness.screenshot import screenshot
            try:        # a picture for the report; the graph is stopped whatever happens
                why = screenshot(f"http://127.0.0.1:{mission.web_port}/", run_dir / "ground_page.png", wait_ms=10_000)
            except Exception as exc:
                why = f"failed: {exc}"
            _say(f"ground page screenshot: {why or run_dir / 'ground_page.png'}")
        stop.set()
        took = graph.stop()
        timings["shutdown"] = took
        phases["shutdown"] = {"wall_s": round(took, 2)}
        _say(f"stopped every process in {took:.2f} s")
    timings["total"] = time.monotonic() - t_start
    from services.tools.harness.report import write_report
    write_report(mission)
    r = mission.result
    prox, expl = r.figures.get("proximity", {}), r.figures.get("exploration", {})
    # an outline is only an accomplishment if it lies on the object (the scene's truth, report.py)
    r.ok = (not r.interrupted and bool(prox.get("stopped_before_contact")) and expl.get("state") == "done"
            and expl.get("outlines", 0) > 0 and bool(expl.get("outline_overlaps_object")))
    verdict = f"INTERRUPTED during {r.interrupted}" if r.interrupted else \
        "mission accomplished" if r.ok else "mission INCOMPLETE"
    _say(f"report: {run_dir / 'report.html'}  ({verdict}, {timings['total']:.0f} s)")
    return r


def _raise_interrupt(_signum, _frame):
    raise KeyboardInterrupt


class _phase:
    """Times one phase of the mission: wall seconds, sim seconds and their ratio, into the figures."""

    def __init__(self, mission, name: str, t0: float | None = None):
        self.mission, self.name, self.t0 = mission, name, t0

    def __enter__(self):
        m = self.mission
        m.current_phase = self.name
        self.t0 = time.monotonic() if self.t0 is None else self.t0
        self.sim0 = m.session.clock.now_ns()
        return self

    def __exit__(self, exc_type, *_exc):
        m = self.mission
        wall = time.monotonic() - self.t0
        sim = (m.session.clock.now_ns() - self.sim0) / 1e9
        m.result.timings_s[self.name] = wall
        m.result.figures["phases"][self.name] = {
            "wall_s": round(wall, 2), "sim_s": round(sim, 2), "sim_per_wall": round(sim / wall, 2) if wall > 0 else None,
            "completed": exc_type is None}
        if exc_type is None:
            m.current_phase = None
        return False
