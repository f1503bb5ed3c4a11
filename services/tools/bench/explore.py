"""`grains bench explore`: BPES vs the lawnmower raster in the simulator, closed loop, in-process.

Per scene (sandbox_square, cassia_two_objects, `--random` random sand beds with 1-2 boxes or
cylinders, built in code, and the sandbox emptied of its brick, BPES only: an outline there is
invented) the explorer rakes a `SimWorld` (services/tools/worlds/sim_world.py: the
granular simulator with the calibrated GP detector in the loop) for up to max(--slides) slides;
the IoU of its outline mask with the true footprints is taken after each of --slides (10,15,20).
The raster baseline runs once per slide count (its line spacing depends on the budget). Figures
per run: IoU at each checkpoint, collisions (ground truth: must be 0), slides to the first alarm,
alarms, every alarm's gap to the nearest object at its stop (alarm_gaps_m; None: no object) and how
many fired more than NEAR_OBJECT_M from any, whether the outline overlaps an object, the outline's
area at the end (on the empty bed: invented), wall time. Jobs run in a spawn
pool (one per core); `--quick` = sandbox only, 10 slides. Planning wall per slide (the planner's
time before each rake, BPES runs): planning_wall_s_per_slide_p50/p95/max; `--planning-only` replays
the recorded explorations of tests/data/explorer_golden without the simulator (planning_bench.py).
Rake settings: MV 0.2 (`--mv`), CR 2 cm, AV 1 cm, 4 cm deep (see services/explorer/main.py for why
not MV*); each rake's threshold keeps the calibrated per-rake false-alarm rate over its planned length
(Calibration.detector_config(scored_span=...), as the detector service sets it).
`--plots DIR` writes one Fig. 5-like PNG per run (final map, true outline dashed, paths dotted).
`--seeds 0-7` (issue 16): sandbox_square and cassia_two_objects per seed (no random or empty beds),
table scene -> seed -> {bpes, raster}, and `over_seeds`: per scene and checkpoint the median IoU of
BPES and of the raster, BPES's worst seed, whether BPES is ahead, the collisions (docs/explorer.md).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time

from services.tools.truth import NEAR_OBJECT_M

SCENES = ("sandbox_square", "cassia_two_objects")
EMPTY = "empty_sandbox"      # sandbox_square without its brick: false outlines (BPES only)
MV, CR, AV = 0.2, 0.02, 0.01


DEFAULT_SLIDES = "10,15,20"


def bench_explore_arguments(parser) -> None:
    parser.add_argument("--slides", default=DEFAULT_SLIDES, help="comma-separated checkpoints (slide budgets)")
    parser.add_argument("--random", type=int, default=2, help="random scenes")
    parser.add_argument("--quick", action="store_true", help="sandbox_square only, 10 slides")
    parser.add_argument("--planning-only", action="store_true",
                        help="no simulator: replay the recorded explorations (tests/data/explorer_golden), "
                             "planning wall per slide and whether the decisions match the recording")
    parser.add_argument("--no-empty", action="store_true", help=f"skip {EMPTY} (the brick-free sandbox)")
    parser.add_argument("--plots", default=None, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", default=None, metavar="A-B|A,B,..",
                        help="many seeds: sandbox_square and cassia_two_objects only (BPES and the raster at "
                             "every checkpoint) per seed, with the per-checkpoint medians over the seeds")
    parser.add_argument("--scenes", default=None, help="with --seeds: comma-separated scenes instead of both")
    parser.add_argument("--no-raster", action="store_true", help="BPES runs only (development)")
    parser.add_argument("--trace", action="store_true", help="per-rake ground-truth rows in each run (development)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--calibration-dir", default="deploy/calibration")
    parser.add_argument("--max-rake-m", type=float, default=None,
                        help="the explorer's longest rake (default: ExplorerConfig.max_rake_m)")
    parser.add_argument("--mv", type=float, default=MV,
                        help=f"rake motion velocity (default {MV}; a calibrated row of the material's file)")
    parser.add_argument("--rows", default=None, metavar="FILE.jsonl",
                        help="append every finished run here and skip runs already in it (a long many-seed run "
                             "survives an interruption; the figures come from all rows)")


def parse_seeds(text: str) -> list[int]:
    """"0-7" or "0,2,5" (or a mix, "0-3,6") -> sorted distinct seeds."""
    out: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        a, sep, b = part.partition("-")
        lo, hi = int(a), int(b) if sep else int(a)
        if hi < lo:
            raise ValueError(f"empty seed range {part!r}")
        out.update(range(lo, hi + 1))
    if not out:
        raise ValueError(f"no seeds in {text!r}")
    return sorted(out)


def random_scene(seed: int):
    """A 49 x 47 cm sand bed with 1-2 random boxes / cylinders inside the sandbox's search area."""
    import numpy as np

    from services.sim.materials import get_material
    from services.sim.scene import Bed, Box, Cylinder, Scene

    rng = np.random.default_rng(seed)
    objects, centres = [], []
    for k in range(int(rng.integers(1, 3))):
        for _ in range(100):
            c = rng.uniform([0.16, 0.16], [0.33, 0.31])
            if all(np.hypot(*(c - o)) > 0.12 for o in centres):
                break
        centres.append(c)
        if rng.random() < 0.5:
            objects.append(Cylinder(f"cyl{k}", float(c[0]), float(c[1]), float(rng.uniform(0.02, 0.035)), 0.01))
        else:
            objects.append(Box(f"box{k}", float(c[0]), float(c[1]), float(rng.uniform(0.04, 0.08)),
                               float(rng.uniform(0.04, 0.08)), float(rng.uniform(0, 90)), 0.01))
    return Scene(name=f"random{seed}", material=get_material("sand"), bed=Bed(0.0, 0.49, 0.0, 0.47, 0.15),
                 objects=objects, packing=0.59,
                 search_area={"x_min": 0.09, "x_max": 0.40, "y_min": 0.09, "y_max": 0.38})


def truth_shapes(scene) -> list:
    import numpy as np

    from services.explorer.oracle import Circle

    return [Circle((o.x, o.y), o.radius) if hasattr(o, "radius") else np.asarray(o.vertices) for o in scene.objects]


def _scene(name: str):
    import dataclasses

    from services.sim.scene import load_scene

    if name == EMPTY:
        return dataclasses.replace(load_scene("sandbox_square"), name=EMPTY, objects=[])
    return random_scene(int(name[len("random"):])) if name.startswith("random") else load_scene(name)


def build_job(job: dict):
    """(scene, SimWorld, ExplorerConfig, planner) of one bench job (run_job; planning_bench)."""
    from services.explorer import Explorer, ExplorerConfig, MapConfig, RasterPlanner
    from services.explorer.safety import SafetyPolicy, blind_advance_m
    from services.tools.worlds.sim_world import SimWorld
    from services.explorer.workflow import PRESENCE_OFFSET_M
    from services.jamming_detector.calibration import Calibration

    scene = _scene(job["scene"])
    cal = Calibration.load(os.path.join(job["calibration_dir"], f"{scene.material.name}.json"))
    sa = scene.search_area
    bounds = ((sa["x_min"], sa["x_max"]), (sa["y_min"], sa["y_max"]))
    budget = max(job["checkpoints"])
    mv = job.get("mv", MV)
    world = SimWorld(scene, cal, mv=mv, cr=CR, av=AV, seed=job["seed"])
    dc = world.detector_config
    # the most the detector may leave unscored: with the data-driven start transient it skips up
    # to max_skip (not skip, the least) before its first fit (window, or a warm start's first window)
    safety = SafetyPolicy(blind_m=blind_advance_m(dc.blind_samples, "spiral", CR, AV, mv, dc.fs))
    config = ExplorerConfig(bounds=bounds, x_init=(bounds[0][0] + 0.01, bounds[1][0] + 0.01), max_slides=budget,
                            cr=CR, seed=job["seed"], presence_offset_m=PRESENCE_OFFSET_M.get(scene.material.name, 0.0),
                            map=MapConfig(max_zero_obs=300),
                            container=((scene.bed.x_min, scene.bed.x_max), (scene.bed.y_min, scene.bed.y_max)))
    if job.get("max_rake_m") is not None:
        config = dataclasses.replace(config, max_rake_m=job["max_rake_m"])
    planner = (Explorer if job["planner"] == "bpes" else RasterPlanner)(config, safety)
    return scene, world, config, planner


def run_job(job: dict) -> dict:
    """One exploration (planner "bpes" or "raster") of one scene; IoU at each checkpoint."""
    from services.explorer import iou, rasterize
    from services.tools.plotting import plot_map
    from services.explorer.workflow import run_exploration

    t0 = time.perf_counter()
    scene, world, config, planner = build_job(job)
    budget = config.max_slides
    truth = rasterize(truth_shapes(scene), planner.map.grid)
    ious, first_alarm, trace = {}, None, []

    def on_rake(action, outcome, before):
        nonlocal first_alarm
        if job.get("trace"):
            trace.append(_trace_row(planner, action, outcome, world))
        if planner.slides_done > before:
            if outcome.alarm and first_alarm is None:
                first_alarm = planner.slides_done
            if planner.slides_done in job["checkpoints"]:
                ious[planner.slides_done] = round(iou(planner.object_mask(), truth), 3)
    summary = run_exploration(planner, world, config.max_slides * config.max_actions_per_slide + 1, on_rake)
    done = summary["done"]
    final_iou = round(iou(planner.object_mask(), truth), 3)
    for n in job["checkpoints"]:          # ended early (Done): the map stays as it was
        ious.setdefault(n, final_iou if n >= planner.slides_done else None)
    if job.get("plots"):
        os.makedirs(job["plots"], exist_ok=True)
        title = f"{job['planner']} {job['scene']}"
        png = plot_map(planner.map_update(), truth_shapes(scene), planner.paths, title=title)
        path = os.path.join(job["plots"], f"{job['scene']}_{job['planner']}_{planner.slides_done}.png")
        with open(path, "wb") as fh:
            fh.write(png)
    gaps = [r.gap_at_stop_m for r in world.records if r.alarm and r.gap_at_stop_m < 0.06]
    # every alarm against the truth: the rod-surface gap to the nearest object at the stop (None: no object)
    alarm_gaps = [round(r.gap_at_stop_m, 4) if math.isfinite(r.gap_at_stop_m) else None
                  for r in world.records if r.alarm]
    mask = planner.object_mask()
    return {"scene": job["scene"], "seed": job["seed"], "planner": job["planner"], "budget": budget, "slides": planner.slides_done,
            "max_rake_m": config.max_rake_m,
            "iou": {str(k): v for k, v in sorted(ious.items())}, "collisions": world.collisions,
            "first_alarm_slide": first_alarm, "alarms": len(planner.map.presence_points), "done": done,
            "outline_area_cm2": round(float(planner.object_mask().sum()) * (planner.map.grid.dx * 100) ** 2, 1),
            "alarm_gaps_m": alarm_gaps,
            "alarms_far_from_objects": sum(1 for g in alarm_gaps if g is None or g > NEAR_OBJECT_M),
            "outline_overlaps_object": bool((mask & truth).any()),
            "median_gap_at_alarm_near_object_m": round(float(sorted(gaps)[len(gaps) // 2]), 4) if gaps else None,
            "sim_time_s": round(world.sim_time_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
            "plan_wall_s": [round(x, 4) for x in summary["plan_wall_s"]],
            **({"trace": trace} if job.get("trace") else {})}


def _trace_row(planner, action, outcome, world) -> dict:
    """Ground-truth diagnostics of one rake (job["trace"]: development only, never fed back)."""
    rec = world.records[-1]
    stop = outcome.stop_xy
    return {"slide": planner.slides_done, "reason": action.reason, "start": _r(action.start), "goal": _r(action.goal),
            "alarm": outcome.alarm, "stop": _r(stop), "collided": outcome.collided,
            "wake": bool(outcome.alarm and getattr(planner, "wake_alarm", None) and planner.wake_alarm[-1]),
            "gap_at_stop_m": round(rec.gap_at_stop_m, 4), "wall_m": round(world.scene.bed.wall_distance(*stop), 4),
            "scored_from_m": rec.scored_from_m, "contact_at_m": rec.contact_at_m}


def _r(p) -> list:
    return [round(float(p[0]), 3), round(float(p[1]), 3)]


def bench_explore(args) -> dict:
    """IoU / collisions / first detection of BPES and the raster over simulated scenes."""
    import multiprocessing as mp

    if args.planning_only:
        from services.tools.bench.planning import bench_planning

        return bench_planning(args.calibration_dir)
    checkpoints = sorted({int(s) for s in str(args.slides).split(",") if s.strip()})
    seeds = [args.seed]
    scenes = list(SCENES) + [f"random{args.seed + k + 1}" for k in range(args.random)]
    if args.seeds is not None:       # many seeds: the two paper scenes only
        from services.tools.cli.errors import CliError

        try:
            seeds = parse_seeds(args.seeds)
        except ValueError as e:
            raise CliError(f"--seeds: {e}") from None
        scenes = list(SCENES) if not args.scenes else [x.strip() for x in args.scenes.split(",") if x.strip()]
    elif args.quick:          # sandbox only; 10 slides unless --slides says otherwise
        scenes = ["sandbox_square"]
        checkpoints = checkpoints if str(args.slides) != DEFAULT_SLIDES else [10]
    elif not args.no_empty:
        scenes.append(EMPTY)
    jobs = []
    for seed in seeds:
        base = {"seed": seed, "calibration_dir": args.calibration_dir, "plots": args.plots, "mv": args.mv,
                "trace": args.trace}
        if getattr(args, "max_rake_m", None) is not None:
            base["max_rake_m"] = args.max_rake_m
        for sc in scenes:
            jobs.append({**base, "scene": sc, "planner": "bpes", "checkpoints": checkpoints})
            for n in (checkpoints if sc != EMPTY and not args.no_raster else []):
                jobs.append({**base, "scene": sc, "planner": "raster", "checkpoints": [n]})
    t0 = time.perf_counter()
    rows_path = getattr(args, "rows", None)
    done = _read_runs(rows_path, jobs)
    runs = list(done.values())
    todo = [j for j in jobs if json.dumps(_job_key(j)) not in done]
    key_of = {(j["seed"], j["scene"], j["planner"], _job_key(j)[3]): _job_key(j) for j in todo}
    sink = open(rows_path, "a") if rows_path else None
    try:
        with mp.get_context("spawn").Pool(max(1, min(args.workers, len(todo) or 1))) as pool:
            for r in pool.imap_unordered(run_job, todo):
                print(f"[bench explore] seed {r['seed']} {r['scene']} {r['planner']} {r['slides']} slides: "
                      f"IoU {r['iou']} collisions {r['collisions']} ({r['wall_s']} s)", file=sys.stderr, flush=True)
                runs.append(r)
                if sink is not None:
                    key = key_of[(r["seed"], r["scene"], r["planner"], int(r["budget"]))]
                    sink.write(json.dumps({"job": key, "run": r}) + "\n")
                    sink.flush()
    finally:
        if sink is not None:
            sink.close()
    runs.sort(key=lambda r: (r["seed"], r["scene"], r["planner"], r["budget"]))
    table = {}
    for r in runs:
        row = table.setdefault(r["scene"], {}).setdefault(str(r["seed"]), {"bpes": {}, "raster": {}})
        if r["planner"] == "bpes":
            row["bpes"] = {"iou": r["iou"], "collisions": r["collisions"], "first_alarm_slide": r["first_alarm_slide"],
                           "alarms": r["alarms"], "alarms_far_from_objects": r["alarms_far_from_objects"],
                           "outline_overlaps_object": r["outline_overlaps_object"],
                           "outline_area_cm2": r["outline_area_cm2"]}
        else:
            row["raster"][str(r["budget"])] = {"iou": r["iou"][str(r["budget"])], "collisions": r["collisions"]}
    if args.seeds is None:       # one seed: the table as it always was, scene -> {bpes, raster}
        table = {sc: by_seed[str(args.seed)] for sc, by_seed in table.items()}
    from services.tools.bench.planning import percentiles

    # the planner's wall time before each rake (BPES runs; the first plan and the last report included)
    plan = percentiles([x for r in runs if r["planner"] == "bpes" for x in r["plan_wall_s"]])
    out = {"checkpoints": checkpoints, "mv": args.mv, "cr": CR, "av": AV, "seeds": seeds, "table": table,
            "planning_wall_s_per_slide_p50": plan["p50"], "planning_wall_s_per_slide_p95": plan["p95"],
            "planning_wall_s_per_slide_max": plan["max"],
            "collisions_total": sum(r["collisions"] for r in runs),
            "bpes_collisions": sum(r["collisions"] for r in runs if r["planner"] == "bpes"),
            "runs": runs, "wall_s": round(time.perf_counter() - t0, 1)}
    if args.seeds is not None:
        out["over_seeds"] = over_seeds(runs, checkpoints)
    return out


def _job_key(job: dict) -> list:
    """What makes a run the same run: seed, scene, planner, slide budget, calibration folder and MV."""
    budget = max(job["checkpoints"]) if "checkpoints" in job else job["budget"]
    key = [job["seed"], job["scene"], job["planner"], int(budget), str(job["calibration_dir"]), round(job["mv"], 6)]
    if job.get("max_rake_m") is not None:       # rows without it ran the default
        key.append(round(job["max_rake_m"], 4))
    return key


def _read_runs(path: str | None, jobs: list[dict]) -> dict[str, dict]:
    """The finished runs of `--rows` that belong to this invocation's jobs (keyed by _job_key)."""
    if not path or not os.path.isfile(path):
        return {}
    wanted = {json.dumps(_job_key(j)) for j in jobs}
    out = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                rec = json.loads(line)
                if json.dumps(rec["job"]) in wanted:
                    out[json.dumps(rec["job"])] = rec["run"]
    return out


def over_seeds(runs: list[dict], checkpoints: list[int]) -> dict:
    """Per scene and checkpoint: the median IoU over the seeds of BPES and of the raster, whether
    BPES is ahead, BPES's worst seed, and the collisions of all runs (issue 16's targets)."""
    import statistics

    out = {}
    for sc in sorted({r["scene"] for r in runs}):
        mine = [r for r in runs if r["scene"] == sc]
        row = {"collisions": sum(r["collisions"] for r in mine), "checkpoints": {}}
        for n in checkpoints:
            b = [r["iou"][str(n)] for r in mine if r["planner"] == "bpes" and r["iou"].get(str(n)) is not None]
            ra = [r["iou"][str(n)] for r in mine if r["planner"] == "raster" and r["budget"] == n]
            mb = round(statistics.median(b), 3) if b else None
            mr = round(statistics.median(ra), 3) if ra else None
            row["checkpoints"][str(n)] = {"bpes_median": mb, "raster_median": mr, "bpes_min": min(b) if b else None,
                                          "bpes_ahead": None if mb is None or mr is None else mb > mr}
        out[sc] = row
    return out
