"""The DEM validation set of issue 16 (tests/fixtures/dem/): plan, generate, manifest.

Groups: grain diameter 5.5 / 7 mm x CR 0.01 / 0.02 m (the paper's online and calibration spirals;
AV 0.01 m, probe 1 cm, 3 cm deep in a 4 cm bed; MV 0.05 on CR 0.01 and 0.1 on CR 0.02).
Per group, object-free rakes (3 calibrate, 12 are held out for false alarms) and object rakes
with a 2.5 cm vertical cylinder (top 5 mm under the surface) at lateral offsets from the spiral's
centre line. The MVs are those of the CSV's probe time (deck.py: the DEM itself runs at 0.5 m/s):
881 / 877 samples per revolution, so the detector's default blind stretch (start skip 500 + window
2000 samples, `grains calibrate --csv` without window options) is 2.8 / 2.9 revolutions; an
object rake is placed so that the probe first touches the object ~1.5-2.7 revolutions after it
(place_object): every object rake is scorable. Object-free rakes run 5 revolutions.
The CPU budget chose these sizes (2 cores shared by ~20 processes, LIGGGHTS at nice 10 got 5-10 %
of a core): 5-25 s CPU per rake.
Grain stiffness scales with d^2 / dt^2 (1.25 MPa at 7 mm, 0.77 MPa at 5.5 mm for dt 2e-4 s) so the
step is the same fraction (~26 %) of the Rayleigh time at both sizes (Hertz overlaps ~10 % of a radius
at 0.3 N contacts). The DEM writes the probe force every step (0.1 mm of path at 0.5 m/s): coarser
than a CSV sample on CR 0.01 (0.072 mm of path at MV 0.05), whose samples are then interpolated.

    python -m services.tools.dem.dataset --out tests/fixtures/dem [--only NAME ...] [--list]

writes NAME.csv.gz per rake and manifest.json (updated after every rake, so an interrupted run
keeps what it finished; rakes already in the manifest are skipped).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.tools.dem.deck import DECK_VERSION, OWN_PRIMES_FROM_SEED, DemObject, DemScene, deck_hash

GRAIN_D_M = (0.0055, 0.007)
CRS = (0.01, 0.02)
# MV per CR: the same ~880 samples per revolution (eq. S2) on both spirals, so the default window
# (2000 samples) spans ~2.2 revolutions on both and the blind stretch costs the DEM the least path.
MV_BY_CR = {0.01: 0.05, 0.02: 0.1}
AV, DEPTH_M, BED_HEIGHT_M = 0.01, 0.03, 0.04
FREE_PER_GROUP = 15            # the first CALIBRATION_FREE calibrate, the rest are held out
# Three calibrate, as `grains calibrate --csv` would on a few rakes of a new material; the first two
# batches held out 3 per group (12 in all: 0 of 12 cannot tell 5 % from 20 %), the third 9 more.
CALIBRATION_FREE = 3
FIRST_BATCHES_FREE = 6          # free rakes of the first two batches (the deck's legacy seed table)
OBJECT_OFFSETS_M = (0.0, 0.01, 0.02, -0.01)
# A second batch (its own random draws, so the first batch's scenes stay as they were generated).
EXTRA_OBJECT_OFFSETS_M = (0.005, 0.015)
FREE_REVOLUTIONS = {0.01: 5.0, 0.02: 5.0}
SCORED_BEFORE_CONTACT_REV = (2.4, 2.8)   # the step; contact comes up to a turn before it
BLIND_SAMPLES = 2500            # calibrate()'s default start skip 500 + train window 2000
DEM_SPEED_M_S = 0.5
DT_S = 2e-4


def group_name(d: float, cr: float) -> str:
    return f"d{d * 1000:g}_cr{round(cr * 100)}"


def base_scene(d: float, cr: float, seed: int) -> DemScene:
    return DemScene(grain_d_m=d, cr=cr, av=AV, mv=MV_BY_CR[cr], depth_m=DEPTH_M, bed_height_m=BED_HEIGHT_M,
                    revolutions=FREE_REVOLUTIONS[cr], settle_s=0.25, output_every=1,
                    seed=seed, dem_speed_m_s=DEM_SPEED_M_S, dt_s=DT_S,
                    youngs_pa=5e6 * (d / 0.007) ** 2 * (1e-4 / DT_S) ** 2)


def blind_revolutions(cr: float) -> float:
    from shared.trajectory import period_prior_samples

    return BLIND_SAMPLES / period_prior_samples(cr, AV, MV_BY_CR[cr])


def place_object(scene: DemScene, offset_m: float, contact_rev: float, back: float = 0.5) -> DemScene:
    """The scene with an object at `offset_m` first touched within a revolution before `contact_rev`.
    Contact comes once per revolution, where the circle's front meets the object, so the contact
    angle is a staircase in the object's distance along the axis: bisection finds the step at
    contact_rev (a grazing pass one turn before contact), and the object is moved back by `back` AV
    from it (a clear miss, then a hit)."""
    lo, hi = 0.0, scene.advance_m + 3 * scene.cr + 0.05
    target = 2 * math.pi * contact_rev
    long = replace(scene, revolutions=contact_rev + 0.5)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        th = replace(long, obj=DemObject(along_m=mid, offset_m=offset_m)).contact_theta(n=20_000)
        if th is None or th > target:
            hi = mid
        else:
            lo = mid
    return replace(long, obj=DemObject(along_m=round(0.5 * (lo + hi) - back * scene.av, 5), offset_m=offset_m))


def plan() -> list[tuple[str, str, DemScene]]:
    """(name, group, scene) in run order: round robin over groups, so a cut-short run is balanced."""
    rng = np.random.default_rng(16)
    per_group = []
    for gi, d in enumerate(GRAIN_D_M):
        for ci, cr in enumerate(CRS):
            g = group_name(d, cr)
            jobs = []
            seed0 = 100 * (2 * gi + ci) + 1
            # the first two batches' free rakes keep their seeds (deck.OWN_PRIMES_FROM_SEED: seeds s and
            # s + 6 poured the same bed there); the third batch's own primes pour beds of their own
            free = [(f"{g}_free{i}", g, base_scene(d, cr, seed0 + i if i < FIRST_BATCHES_FREE
                                                   else OWN_PRIMES_FROM_SEED + seed0 + i))
                    for i in range(FREE_PER_GROUP)]
            objs = []
            for j, off in enumerate(OBJECT_OFFSETS_M + EXTRA_OBJECT_OFFSETS_M):
                r = rng if j < len(OBJECT_OFFSETS_M) else np.random.default_rng([16, gi, ci, j])
                rev = blind_revolutions(cr) + r.uniform(*SCORED_BEFORE_CONTACT_REV)
                sc = place_object(base_scene(d, cr, seed0 + 50 + j), off, rev, back=r.uniform(0.2, 0.8))
                objs.append((f"{g}_obj{j}_off{round(off * 1000):+d}mm", g, sc))
            # first batch: free0, free1, then held-out and object rakes alternating; then the second batch
            n1 = len(OBJECT_OFFSETS_M)
            order = free[:2] + [x for pair in zip(objs[:n1], free[2:4] + [None] * n1) for x in pair if x]
            order += free[4:FIRST_BATCHES_FREE] + objs[n1:]     # held-out rakes first: a cut-short run keeps them
            order += free[FIRST_BATCHES_FREE:]                  # the third batch: held-out rakes only
            jobs.extend(order)
            per_group.append(jobs)
    out = []
    for k in range(max(len(j) for j in per_group)):
        out.extend(j[k] for j in per_group if k < len(j))
    return out


CALIBRATION_SPLIT = (f"free0..free{CALIBRATION_FREE - 1} of each group calibrate; "
                     f"free{CALIBRATION_FREE}..free{FREE_PER_GROUP - 1} are held out")


def role_of(name: str) -> str:
    """calibration / heldout / object, from the rake's name (the first CALIBRATION_FREE free rakes calibrate)."""
    tail = name.rsplit("_", 1)[-1]
    if not tail.startswith("free"):
        return "object"
    return "calibration" if int(tail[4:]) < CALIBRATION_FREE else "heldout"


def load_manifest(path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    from services.tools.dem.run import liggghts_version

    return {"description": "DEM (LIGGGHTS) probe rakes for issue 16: see services/tools/dem/dataset.py",
            "liggghts": liggghts_version(), "deck_version": DECK_VERSION, "fs_hz": 62.5,
            "calibration_split": CALIBRATION_SPLIT,
            "blind_samples": BLIND_SAMPLES, "traces": {}}


def main(argv=None) -> int:
    from services.tools.dem.run import DemError, run_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="tests/fixtures/dem")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--reformat", action="store_true",
                    help="rewrite the set's CSVs in the current column format (no LIGGGHTS run)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    jobs = plan()
    if args.list:
        for name, g, sc in jobs:
            print(name, g, sc.obj, f"{sc.theta_stop / 2 / math.pi:.2f} rev", sc.n_grains(), sc.spiral_steps)
        return 0
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    man = load_manifest(mpath)
    if args.reformat:
        from services.tools.dem.run import read_dem_csv

        for info in man["traces"].values():
            read_dem_csv(out / info["file"]).to_csv(out / info["file"])
        jobs = []
    for name, g, sc in jobs:
        if args.only and name not in args.only:
            continue
        if name in man["traces"]:
            continue
        t0 = time.monotonic()
        try:
            tr = run_scene(sc)
        except DemError as exc:
            print(f"[dem] {name}: FAILED {exc}", file=sys.stderr, flush=True)
            continue
        fname = f"{name}.csv.gz"
        tr.to_csv(out / fname)
        hit = np.flatnonzero(tr.contact)
        man["traces"][name] = {
            "file": fname, "group": g, "role": role_of(name),
            "scene": sc.to_dict(), "deck_sha256_16": deck_hash(sc), "samples": len(tr),
            "contact_index": int(hit[0]) if len(hit) else None, "surface_z_m": tr.surface_z_m,
            "mean_f_xy_N": float(np.mean(tr.f_xy_N)), "wall_s": round(tr.wall_s, 1), "cpu_s": round(tr.cpu_s, 1)}
        for n, info in man["traces"].items():
            info["role"] = role_of(n)
        man["calibration_split"] = CALIBRATION_SPLIT
        mpath.write_text(json.dumps(man, indent=1, sort_keys=True) + "\n")
        print(f"[dem] {name}: {len(tr)} samples, mean |F_xy| {np.mean(tr.f_xy_N):.2f} N, "
              f"wall {time.monotonic() - t0:.0f} s, cpu {tr.cpu_s:.0f} s", file=sys.stderr, flush=True)
    for n, info in man["traces"].items():
        info["role"] = role_of(n)
    man["calibration_split"] = CALIBRATION_SPLIT
    mpath.write_text(json.dumps(man, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
