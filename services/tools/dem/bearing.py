"""The precursor by bearing: how much an object loads the probe by where it lies against the motion,
the DEM set against the simulator's twins of the same rakes (docs/sim_vs_dem.md, "by bearing").

Per sample of an object rake before contact: the bearing between the probe's motion (its x/y two
samples either side) and the direction to the cylinder's axis, and |F_xy| over the object-free
rakes' mean at the same phase of the revolution (sim_compare.phase_reference). Per gap bin and
bearing bin: the sum of the one over the sum of the other.
`python -m services.tools.dem.bearing [DIR] [--materials M ...]` prints JSON.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from services.tools.dem.sim_compare import FS, dem_object_xy, manifest_groups, phase_reference, simulate_twin
from shared.trajectory import period_prior_samples

BEARING_BINS_DEG = ((0, 30), (30, 60), (60, 90), (90, 181))
GAP_BINS_M = ((0.0, 0.005), (0.005, 0.01), (0.01, 0.02))


def bearing_table(traces, ref: np.ndarray, first: int, period: float) -> dict:
    """traces: (x, y, f_xy, gap, object_x, object_y) arrays of object rakes. Ratio and sample count per
    [gap bin][bearing bin] (ratio None where no sample)."""
    shape = (len(GAP_BINS_M), len(BEARING_BINS_DEG))
    num, den, cnt = np.zeros(shape), np.zeros(shape), np.zeros(shape, dtype=int)
    for x, y, f, gap, ox, oy in traces:
        x, y, f, gap = (np.asarray(a, dtype=float) for a in (x, y, f, gap))
        hit = np.flatnonzero(gap <= 0)
        i = np.arange(max(first, 2), min(hit[0] if len(hit) else len(gap), len(gap) - 2))
        if not len(i):
            continue
        vx, vy = x[i + 2] - x[i - 2], y[i + 2] - y[i - 2]
        dx, dy = ox - x[i], oy - y[i]
        bearing = np.degrees(np.abs(np.arctan2(vx * dy - vy * dx, vx * dx + vy * dy)))
        r = ref[(np.mod(i, period) / period * len(ref)).astype(int) % len(ref)]
        for gi, (g0, g1) in enumerate(GAP_BINS_M):
            for bi, (b0, b1) in enumerate(BEARING_BINS_DEG):
                m = (gap[i] > g0) & (gap[i] <= g1) & (bearing >= b0) & (bearing < b1) & np.isfinite(f[i])
                num[gi, bi] += f[i][m].sum()
                den[gi, bi] += r[m].sum()
                cnt[gi, bi] += int(m.sum())
    ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return {"gap_bins_m": [list(g) for g in GAP_BINS_M], "bearing_bins_deg": [list(b) for b in BEARING_BINS_DEG],
            "ratio": [[None if not np.isfinite(v) else round(float(v), 3) for v in row] for row in ratio],
            "samples": cnt.tolist()}


def compare_bearing(directory, materials=("soybean",), progress=None) -> dict:
    from services.tools.dem.run import read_dem_csv

    d = Path(directory)
    man, groups = manifest_groups(d)
    info = man["traces"]

    out = {}
    for g, names in sorted(groups.items()):
        free = [n for n in names if info[n]["role"] != "object"]
        objs = [n for n in names if info[n]["role"] == "object"]
        sc = info[names[0]]["scene"]
        period = period_prior_samples(sc["cr"], sc["av"], sc["mv"], FS)
        first = int(round(period))
        dem = {n: read_dem_csv(d / info[n]["file"]) for n in names}
        rows = [(dem[n].x_m, dem[n].y_m, dem[n].f_xy_N, dem[n].dist_m, *dem_object_xy(info[n])) for n in objs]
        out[g] = {"dem": bearing_table(rows, phase_reference([dem[n].f_xy_N for n in free], first, period), first, period)}
        for mat in materials:   # the seeds of sim_compare: the same twins
            ref = phase_reference([simulate_twin(info[n], mat, 500 + k)[0].f_xy_N for k, n in enumerate(free)],
                                  first, period)
            rows = []
            for k, n in enumerate(objs):
                tr, scene = simulate_twin(info[n], mat, 700 + k)
                rows.append((tr.x_m, tr.y_m, tr.f_xy_N, tr.gap_m, scene.objects[0].x, scene.objects[0].y))
            out[g][mat] = bearing_table(rows, ref, first, period)
            if progress:
                progress(f"{g} {mat}")
    return out


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="the precursor by bearing, DEM vs simulator (JSON)")
    ap.add_argument("dir", nargs="?", default="tests/fixtures/dem")
    ap.add_argument("--materials", nargs="+", default=["soybean"])
    args = ap.parse_args(argv)
    res = compare_bearing(args.dir, args.materials, progress=lambda m: print(f"[bearing] {m}", file=sys.stderr, flush=True))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
