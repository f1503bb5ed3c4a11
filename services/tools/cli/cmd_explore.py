"""`grains explore`: run a BPES exploration on the sim graph, show progress, save the map (PNG + JSON).

Without --connect it starts the sim profile itself (services/supervisor SupervisedGraph on a free
block of loopback ports, the scene, seed and `--speed` passed to the sim, the detector's and the
explorer's material set to the scene's), waits for the rover services, sends one ExploreCommand
(the scene's search area, x_init 1 cm inside its lower-left corner), prints a line per slide and
on the final ExploreStatus writes DIR/map.png (mean | variance, the true outline dashed: read from
the scene file, which is CLI-side truth, never onboard code) and DIR/map.json; then it stops the
graph it started. With --connect it uses a running graph (whose sim must run the same scene for
the truth outline to mean anything).
"""
from __future__ import annotations

import json
import os
import threading
import time

from services.tools.cli.errors import CliError


def register(sub) -> None:
    p = sub.add_parser("explore", help="BPES exploration on the sim graph; writes the map PNG/JSON")
    p.add_argument("--scene", default="sandbox_square")
    p.add_argument("--slides", type=int, default=20)
    p.add_argument("--out", default="runs/explore", help="folder for map.png and map.json")
    p.add_argument("--speed", type=float, default=10.0, help="sim clock speed-up (sim time / wall time; 0 = max)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mv", type=float, default=None, help="rake MV (default: the explorer's)")
    p.add_argument("--until-outlines", type=int, default=0, metavar="N",
                   help="done once the map holds N outlines, before the slide budget is used (0: use it all)")
    p.add_argument("--connect", default=None, help="use a running graph at this rover router endpoint")
    p.add_argument("--credentials", default=None,
                   help="credentials directory (the operator's file is presented) or a user:password file")
    p.add_argument("--log-dir", default=None, help="process logs of the started graph (default OUT/graph)")
    p.set_defaults(func=run)


def run(args) -> int:
    from services.tools.harness.harness import GraphSession, MissionError
    from shared.procs import free_port_block
    from services.tools.bench.explore import truth_shapes
    from services.tools.plotting import plot_map
    from services.sim.scene import load_scene
    from services.supervisor.graph import GraphError, SupervisedGraph
    from shared import credentials

    try:
        scene = load_scene(args.scene)
    except FileNotFoundError as exc:
        raise CliError(str(exc)) from None
    if not scene.search_area:
        raise CliError(f"scene {scene.name!r} has no search_area")
    if args.slides < 1:
        raise CliError("--slides must be >= 1")
    if args.until_outlines < 0:
        raise CliError("--until-outlines must be >= 0")
    graph, stop = None, threading.Event()
    if args.connect:
        ep, creds = args.connect, credentials.for_client(args.credentials)
    else:
        port = free_port_block()
        material = scene.material.name
        extra = {"sim": ["--scene", args.scene, "--speed", f"{args.speed:g}", "--seed", str(args.seed)],
                 "jamming_detector": ["--material", material], "explorer": ["--material", material]}
        try:
            graph = SupervisedGraph("sim", rover_port=port, ground_port=port + 1,
                                    log_dir=args.log_dir or os.path.join(args.out, "graph"),
                                    extra_args=extra, credentials_file=args.credentials)
            print(f"[explore] starting the sim graph on tcp/127.0.0.1:{port} (scene {scene.name}, "
                  f"speed {args.speed:g})", flush=True)
            graph.start()
        except GraphError as exc:
            raise CliError(str(exc)) from None
        graph.supervise_in_background(stop)
        ep, creds = graph.sup.endpoint_for("rover"), graph.credentials_for("rover")
    try:
        with GraphSession(connect=ep, credentials=creds, name="grains_explore") as s:
            s.wait_ready(["jamming_detector", "explorer", "arm_driver", "ft_reader"])
            s.wait(lambda: s.detector_armed(), None, "an armed detector", wall_s=60.0)
            sa = scene.search_area
            bounds = (sa["x_min"], sa["x_max"], sa["y_min"], sa["y_max"])
            explore_id = int(time.time() * 1000) % 2_000_000_000
            print(f"[explore] exploration {explore_id}: {args.slides} slides in {scene.name}", flush=True)
            final = s.explore(explore_id=explore_id, slides=args.slides, bounds=bounds,
                              x_init=(bounds[0] + 0.01, bounds[2] + 0.01), seed=args.seed, mv=args.mv,
                              until_outlines=args.until_outlines,
                              container=(scene.bed.x_min, scene.bed.x_max, scene.bed.y_min, scene.bed.y_max),
                              progress=lambda st: print(f"[explore] slide {st.slides_done}/{st.slides_budget}: "
                                                        f"{st.alarms} alarm(s)", flush=True))
            print(f"[explore] {final.state}: {final.reason}", flush=True)
            state = s.map_state(s.map_of(final) if final.map_seq else None)   # the map the final status names
            paths = [s.paths[k] for k in sorted(s.paths)]
            truth = _truth(s, scene, state)
    except MissionError as exc:
        raise CliError(str(exc)) from None
    finally:
        if graph is not None:
            stop.set()
            print(f"[explore] stopped the graph in {graph.stop():.1f} s", flush=True)
    os.makedirs(args.out, exist_ok=True)
    if state is not None:
        with open(os.path.join(args.out, "map.png"), "wb") as fh:
            fh.write(plot_map(state, truth_shapes(scene), paths, title=scene.name))
        with open(os.path.join(args.out, "map.json"), "w", encoding="utf-8") as fh:
            json.dump({"scene": scene.name, "status": final.state, "reason": final.reason, **state, "truth": truth}, fh)
        print(f"[explore] wrote {args.out}/map.png and map.json", flush=True)
    at, ot = truth["alarms"], truth.get("outline")
    gaps = ", ".join("-" if r["gap_to_object_m"] is None else f"{100 * r['gap_to_object_m']:.1f}"
                     for r in truth["alarm_rows"]) or "-"
    line = (f"[explore] truth: {at['alarms']} alarm(s), {at['near_object']} within {100 * at['near_m']:.0f} cm of "
            f"an object, {at['far_from_objects']} far (gaps cm: {gaps})")
    if ot:
        where = "on an object" if ot["outline_overlaps_object"] else "on NO object" if ot["outlines"] else "none drawn"
        line += f"; outline IoU {ot['outline_iou']:.3f} (mask {ot['iou']:.3f}), {where}"
    print(line, flush=True)
    return 0 if final.state == "done" else 1


def _truth(session, scene, state) -> dict:
    """Every alarm's gap to the nearest object of the scene the sim ran, and the outline against it."""
    from services.tools.truth import alarm_summary, alarm_truth, outline_truth, scene_from_truth

    rows = []
    for alarm, scene_msg in session.alarm_log:
        truth_scene = scene_from_truth(scene_msg) if scene_msg is not None else scene
        rows.append({"rake_id": alarm.rake_id, **alarm_truth([(alarm.x, alarm.y)], truth_scene)[0],
                     "score": round(alarm.score, 2), "threshold": round(alarm.threshold, 2)})
    out = {"alarm_rows": rows, "alarms": alarm_summary(rows)}
    if state is not None:
        out["outline"] = outline_truth(state, scene)
    return out
