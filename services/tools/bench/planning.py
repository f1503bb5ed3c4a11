"""Explorer planning, recorded and replayed: the decision log of an exploration and its planning time.

`record(scene, seed)` runs one BPES exploration against the SimWorld (as `grains bench explore`
does: services/tools/bench/explore.py build_job) and keeps every world call in order (penetrate(xy) ->
ok, rake(start, goal, kind) -> RakeOutcome) and every planner decision (each Rake: start, goal,
kind, penetrate_at, reason; the final Done's reason). `replay(record)` runs the planner again
against the recorded world answers, without the simulator: the planner must ask the world for
exactly the recorded calls (floats within TOL), so a replay checks that the planner's decisions
are unchanged (tests/unit/test_explorer_golden.py on the files in tests/data/explorer_golden/) and
times the planning alone. `grains bench explore --planning-only` prints the per-slide planning wall
figures of replays of the golden files.
"""
from __future__ import annotations

import json
import os
import time

# One BLAS thread, as the grains CLI and every service run: the GP's sums round differently with two,
# and a recording made so (`python -m` here) replayed 1.6e-9 m apart under the CLI and the suite.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402 (after the BLAS setting)

TOL = 1e-9
GOLDEN_DIR = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "..", "tests", "data", "explorer_golden"))


class DecisionMismatch(AssertionError):
    """The replayed planner asked the world for something the recorded one did not."""


def _pt(p) -> list[float] | None:
    return None if p is None else [float(p[0]), float(p[1])]


def _outcome_dict(o) -> dict:
    return {"penetrated": o.penetrated, "alarm": o.alarm, "stop_xy": _pt(o.stop_xy),
            "path_xy_samples": [_pt(p) for p in o.path_xy_samples], "collided": o.collided,
            "heading": _pt(o.heading), "alarm_margin": o.alarm_margin}


def _outcome(d: dict):
    from services.explorer.workflow import RakeOutcome

    return RakeOutcome(penetrated=d["penetrated"], alarm=d["alarm"], stop_xy=tuple(d["stop_xy"]),
                       path_xy_samples=[tuple(p) for p in d["path_xy_samples"]], collided=d["collided"],
                       heading=None if d["heading"] is None else tuple(d["heading"]),
                       alarm_margin=d.get("alarm_margin"))


def _action_dict(a) -> dict:
    if not hasattr(a, "goal"):       # Done (duck-typed: a copy of the planner may have its own class)
        return {"done": a.reason}
    return {"start": _pt(a.start), "goal": _pt(a.goal), "kind": a.kind, "penetrate_at": _pt(a.penetrate_at),
            "reason": a.reason}


class _LoggingPlanner:
    """The planner, with every action next_action() returns appended to `log` (a new one only:
    next_action() repeats its pending action until report())."""

    def __init__(self, planner, log: list):
        self._p, self._log, self._last = planner, log, None

    def next_action(self):
        a = self._p.next_action()
        if a is not self._last:
            self._log.append(_action_dict(a))
            self._last = a
        return a

    def __getattr__(self, name):
        return getattr(self._p, name)


class RecordingWorld:
    def __init__(self, world):
        self.world, self.calls = world, []

    def penetrate(self, xy) -> bool:
        ok = bool(self.world.penetrate(xy))
        self.calls.append({"call": "penetrate", "xy": _pt(xy), "ok": ok})
        return ok

    def rake(self, start, goal, kind):
        o = self.world.rake(start, goal, kind)
        self.calls.append({"call": "rake", "start": _pt(start), "goal": _pt(goal), "kind": kind,
                           "outcome": _outcome_dict(o)})
        return o


class ReplayWorld:
    """Answers the recorded calls in order; any other call raises DecisionMismatch."""

    def __init__(self, calls: list[dict]):
        self.calls, self.k = calls, 0

    def _next(self, call: str, **got) -> dict:
        if self.k >= len(self.calls):
            raise DecisionMismatch(f"call {self.k}: {call} {got} after the recorded {len(self.calls)} calls")
        rec = self.calls[self.k]
        want = {key: rec[key] for key in got}
        if rec["call"] != call or not _same(want, got):
            raise DecisionMismatch(f"call {self.k}: planner asked {call} {got}, recorded {rec}")
        self.k += 1
        return rec

    def penetrate(self, xy) -> bool:
        return self._next("penetrate", xy=_pt(xy))["ok"]

    def rake(self, start, goal, kind):
        return _outcome(self._next("rake", start=_pt(start), goal=_pt(goal), kind=kind)["outcome"])


def _same(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and abs(a - b) <= TOL
    return a == b


def first_difference(a: list[dict], b: list[dict]) -> str | None:
    """Where two decision logs differ (None: equal within TOL)."""
    for k, (x, y) in enumerate(zip(a, b)):
        if not _same(x, y):
            return f"decision {k}: {x} != {y}"
    return None if len(a) == len(b) else f"{len(a)} decisions != {len(b)}"


def _job(scene: str, seed: int, slides: int, calibration_dir: str, mv: float | None = None) -> dict:
    from services.tools.bench.explore import MV

    return {"scene": scene, "planner": "bpes", "seed": seed, "checkpoints": [slides],
            "calibration_dir": calibration_dir, "mv": MV if mv is None else mv}


def _drive(planner, world) -> tuple[list[dict], dict]:
    from services.explorer.workflow import run_exploration

    log: list[dict] = []
    c = planner.config
    summary = run_exploration(_LoggingPlanner(planner, log), world, c.max_slides * c.max_actions_per_slide + 1)
    return log, summary


def _summary_figures(planner) -> dict:
    return {"slides": planner.slides_done, "alarms": len(planner.map.presence_points),
            "outline_cells": int(planner.object_mask().sum())}


def record(scene: str, seed: int, slides: int = 20, calibration_dir: str = "deploy/calibration",
           mv: float | None = None) -> dict:
    """One exploration against the SimWorld: its job, world calls, decisions and planning wall."""
    from services.tools.bench.explore import build_job

    job = _job(scene, seed, slides, calibration_dir, mv)
    _, world, _, planner = build_job(job)
    rec_world = RecordingWorld(world)
    t0 = time.perf_counter()
    decisions, summary = _drive(planner, rec_world)
    return {"job": {k: job[k] for k in ("scene", "seed", "mv", "checkpoints")}, "calls": rec_world.calls,
            "decisions": decisions, "collisions": world.collisions, **_summary_figures(planner),
            "plan_wall_s": summary["plan_wall_s"], "wall_s": time.perf_counter() - t0}


def replay(rec: dict, calibration_dir: str = "deploy/calibration", max_slides: int | None = None) -> dict:
    """The planner of rec's job against its recorded world calls. Raises DecisionMismatch when the
    planner asks the world for a call that differs from the recording. `max_slides` < the recorded
    budget replays a prefix (same decisions up to there: the budget only ends the loop)."""
    import dataclasses

    from services.tools.bench.explore import build_job

    j = rec["job"]
    _, _, _, planner = build_job(_job(j["scene"], j["seed"], j["checkpoints"][-1], calibration_dir, j["mv"]))
    if max_slides is not None:
        planner.config = dataclasses.replace(planner.config, max_slides=max_slides)
    decisions, summary = _drive(planner, ReplayWorld(rec["calls"]))
    return {"decisions": decisions, **_summary_figures(planner), "plan_wall_s": summary["plan_wall_s"]}


def golden_files(directory: str = GOLDEN_DIR) -> list[str]:
    return sorted(os.path.join(directory, f) for f in os.listdir(directory) if f.endswith(".json"))


def load(path: str) -> dict:
    with open(path) as fh:
        return json.load(fh)


def percentiles(xs) -> dict:
    a = np.asarray(xs, dtype=float)
    if len(a) == 0:
        return {"p50": None, "p95": None, "max": None}
    return {"p50": round(float(np.percentile(a, 50)), 4), "p95": round(float(np.percentile(a, 95)), 4),
            "max": round(float(a.max()), 4)}


def bench_planning(calibration_dir: str = "deploy/calibration", directory: str = GOLDEN_DIR) -> dict:
    """Replays of the golden explorations: planning wall per slide and whether decisions match."""
    runs, all_s = [], []
    for path in golden_files(directory):
        rec = load(path)
        t0 = time.perf_counter()
        try:
            out = replay(rec, calibration_dir)
            diff = first_difference(rec["decisions"], out["decisions"])
        except DecisionMismatch as exc:
            out, diff = {"plan_wall_s": []}, str(exc)
        all_s += out["plan_wall_s"]
        runs.append({"file": os.path.basename(path), "decisions_match": diff is None, "difference": diff,
                     "plan_wall_s": percentiles(out["plan_wall_s"]), "wall_s": round(time.perf_counter() - t0, 2)})
    return {"planning_wall_s_per_slide": percentiles(all_s), "decisions_match": all(r["decisions_match"] for r in runs),
            "runs": runs}


def main(argv=None) -> int:
    """python -m services.tools.bench.planning record SCENE SEED [--slides N]: write a golden file."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m services.tools.bench.planning")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="record an exploration against the SimWorld to a JSON file")
    r.add_argument("scene")
    r.add_argument("seed", type=int)
    r.add_argument("--slides", type=int, default=20)
    r.add_argument("--out", default=GOLDEN_DIR)
    r.add_argument("--calibration-dir", default="deploy/calibration")
    b = sub.add_parser("bench", help="replay the golden files: planning wall per slide, decisions match")
    b.add_argument("--dir", default=GOLDEN_DIR)
    b.add_argument("--calibration-dir", default="deploy/calibration")
    args = ap.parse_args(argv)
    if args.cmd == "record":
        rec = record(args.scene, args.seed, args.slides, args.calibration_dir)
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, f"{args.scene}_seed{args.seed}.json")
        with open(path, "w") as fh:
            json.dump(rec, fh, indent=None, separators=(",", ":"))
        print(json.dumps({"file": path, "slides": rec["slides"], "alarms": rec["alarms"],
                          "collisions": rec["collisions"], "decisions": len(rec["decisions"]),
                          "plan_wall_s": percentiles(rec["plan_wall_s"]), "wall_s": round(rec["wall_s"], 1)}))
    else:
        print(json.dumps(bench_planning(args.calibration_dir, args.dir), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
