"""The simulator (services/sim simulate_trace) against the DEM set at the same geometry (docs/sim_vs_dem.md).

For every rake of the DEM set the simulator rakes the same spiral (CR, AV, MV, depth, number of
revolutions) and, for object rakes, the same 2.5 cm cylinder (top 5 mm down) at the same place
relative to the start, in a bed whose walls are >= 15 cm away (the simulator's wedge feels walls as
obstacles; the DEM box is 2 cm from the path's sides and 4 cm beyond its end). Materials: the
simulator's four presets, soybean (6.5 mm) being the nearest to the DEM's 5.5 / 7 mm spheres.
Figures per group, from the rakes' |F_xy| = hypot(fx, fy) (the sim's measured wrench, sensor model
included; the DEM's force on the probe, box-filtered to 62.5 Hz of probe time):
  drag_N        mean |F_xy| of the object-free rakes after their first revolution (mean over rakes)
  cv            std / mean of |F_xy| over the same samples (pooled per rake, mean over rakes)
  onset_cm      precursor onset: object rakes after their first revolution, up to contact; per 0.5 cm
                bin of the gap to the object, the sum of |F_xy| over the sum of the object-free
                rakes' mean |F_xy| at the same phase of the revolution (60 phase bins: the drag of a
                spiral depends on where on its circle the probe is, into fresh grains or its wake);
                onset = the far edge of the farthest bin from which every nearer bin's ratio
                exceeds 1.2 (20 % above the object-free level)
  ratio_near    that ratio in the nearest bin (gap 0-0.5 cm)
  psd_*         Welch PSD (scipy.signal.welch, 1024-sample Hann segments, linear detrend) of |F_xy|
                of the object-free rakes after the first revolution, averaged over rakes:
                rev_frac = share of the variance within +-1 bin of the first 3 revolution harmonics
                (the periodic part the GP models), hf_frac = share above 5 Hz, slope = log-log slope
                of the PSD between 0.5 and 10 Hz (0: white; -2: random walk)
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from shared.trajectory import period_prior_samples

MATERIALS = ("soybean", "cassia_seed", "cat_litter", "sand")
SHIFT_M = 0.15
FS = 62.5


def dem_object_xy(info: dict) -> tuple[float, float]:
    """The axis of the DEM rake's cylinder, in the DEM's frame (its x_m / y_m columns)."""
    sc = info["scene"]
    x0, y0 = sc["start_xy_m"]
    return x0 + sc["obj"]["along_m"], y0 + sc["cr"] + sc["obj"]["offset_m"]


def _sim_scene(info: dict, material: str):
    from services.sim.scene import scene_from_dict

    sc = info["scene"]
    x0, y0 = sc["start_xy_m"]
    objs = []
    if sc.get("obj"):
        o = sc["obj"]
        ox, oy = dem_object_xy(info)
        objs.append({"type": "cylinder", "name": "dem_cylinder", "x": ox + SHIFT_M, "y": oy + SHIFT_M,
                     "radius": o["diameter_m"] / 2, "top_depth_m": o["top_below_surface_m"]})
    length = sc["revolutions"] * sc["av"]
    return scene_from_dict({"name": f"dem_{info['name']}", "material": material, "packing": None,
                            "bed": {"x_min": 0.0, "x_max": x0 + 2 * SHIFT_M + length + 0.1,
                                    "y_min": 0.0, "y_max": y0 + 2 * SHIFT_M + 2 * sc["cr"] + 0.1, "depth_m": 0.15},
                            "objects": objs, "rakes": []}), (x0 + SHIFT_M, y0 + SHIFT_M), length


def simulate_twin(info: dict, material: str, seed: int):
    """(the simulator's Trace, its scene) of the DEM rake's geometry."""
    from services.sim import simulate_trace

    scene, start, length = _sim_scene(info, material)
    sc = info["scene"]
    tr = simulate_trace(scene, "spiral", start, (start[0] + length, start[1]), sc["mv"], cr=sc["cr"], av=sc["av"],
                        depth_m=sc["depth_m"], seed=seed, fs=FS)
    return tr, scene


def simulate_like(info: dict, material: str, seed: int):
    """(t, f_xy, gap) of the simulator on the DEM rake's geometry."""
    tr, _ = simulate_twin(info, material, seed)
    return tr.t_s, tr.f_xy_N, tr.gap_m


def drag_and_noise(traces: list[tuple[np.ndarray, int, float]]) -> dict:
    """traces: (f_xy, first sample, period in samples)."""
    from scipy.signal import welch

    drags, cvs, rev_f, hf_f, slopes = [], [], [], [], []
    for f, first, period in traces:
        x = np.asarray(f[first:], dtype=float)
        x = x[np.isfinite(x)]
        if len(x) < 1100:
            continue
        drags.append(float(np.mean(x)))
        cvs.append(float(np.std(x) / np.mean(x)))
        fr, p = welch(x, fs=FS, nperseg=1024, detrend="linear")
        df = fr[1] - fr[0]
        tot = float(np.sum(p[1:]))
        f_rev = FS / period
        mask = np.zeros(len(fr), dtype=bool)
        for h in (1, 2, 3):
            mask |= np.abs(fr - h * f_rev) <= 1.01 * df
        rev_f.append(float(np.sum(p[mask]) / tot))
        hf_f.append(float(np.sum(p[fr > 5.0]) / tot))
        band = (fr >= 0.5) & (fr <= 10.0)
        slopes.append(float(np.polyfit(np.log10(fr[band]), np.log10(p[band]), 1)[0]))
    if not drags:
        return {}
    return {"n": len(drags), "drag_N": float(np.mean(drags)), "drag_sd_N": float(np.std(drags)),
            "cv": float(np.mean(cvs)), "psd_rev_frac": float(np.mean(rev_f)),
            "psd_hf_frac": float(np.mean(hf_f)), "psd_slope": float(np.mean(slopes))}


def phase_reference(free: list[np.ndarray], first: int, period: float, n_bins: int = 60) -> np.ndarray:
    """Mean |F_xy| of the object-free rakes per phase of the revolution (n_bins bins), after `first`."""
    sums, counts = np.zeros(n_bins), np.zeros(n_bins)
    for f in free:
        i = np.arange(first, len(f))
        b = (np.mod(i, period) / period * n_bins).astype(int) % n_bins
        ok = np.isfinite(f[first:])
        np.add.at(sums, b[ok], f[first:][ok])
        np.add.at(counts, b[ok], 1)
    return sums / np.maximum(counts, 1)


def onset(traces: list[tuple[np.ndarray, np.ndarray]], ref: np.ndarray, first: int, period: float,
          bin_m: float = 0.005, far_m: float = 0.05, rise: float = 1.2) -> dict:
    """traces: (f_xy, gap_m) of object rakes; ref: phase_reference of the same geometry's object-free
    rakes. Per 0.5 cm gap bin: sum of |F_xy| over the sum of the reference at the same phases
    (samples after `first`, before contact). onset = far edge of the farthest bin from which every
    nearer bin's ratio exceeds `rise`."""
    n_bins = len(ref)
    edges = np.arange(0.0, far_m + 1e-9, bin_m)
    num, den, counts = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1), np.zeros(len(edges) - 1)
    for f, gap in traces:
        f, gap = np.asarray(f, float), np.asarray(gap, float)
        hit = np.flatnonzero(gap <= 0)
        end = hit[0] if len(hit) else len(gap)
        i = np.arange(first, end)
        if len(i) < 10:
            continue
        r = ref[(np.mod(i, period) / period * n_bins).astype(int) % n_bins]
        idx = np.digitize(gap[i], edges) - 1
        ok = (idx >= 0) & (idx < len(num)) & np.isfinite(f[i])
        np.add.at(num, idx[ok], f[i][ok])
        np.add.at(den, idx[ok], r[ok])
        np.add.at(counts, idx[ok], 1)
    ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    k = 0
    while k < len(ratio) and np.isfinite(ratio[k]) and ratio[k] > rise:
        k += 1
    return {"onset_cm": round(float(edges[k]) * 100, 2), "ratio_near": float(ratio[0]) if np.isfinite(ratio[0]) else None,
            "ratio_by_bin": [None if not np.isfinite(m) else round(float(m), 3) for m in ratio],
            "bin_cm": bin_m * 100, "samples": int(counts.sum())}


def _figures(free: list[np.ndarray], objs: list[tuple[np.ndarray, np.ndarray]], first: int, period: float) -> dict:
    ref = phase_reference(free, first, period)
    return {**drag_and_noise([(f, first, period) for f in free]), **onset(objs, ref, first, period)}


def manifest_groups(directory) -> tuple[dict, dict[str, list[str]]]:
    """(the set's manifest, each trace's info given its "name"; group -> trace names)."""
    man = json.loads((Path(directory) / "manifest.json").read_text())
    groups: dict[str, list[str]] = {}
    for name, info in man["traces"].items():
        info["name"] = name
        groups.setdefault(info["group"], []).append(name)
    return man, groups


def compare(directory, materials=MATERIALS, progress=None) -> dict:
    from services.tools.dem.run import read_dem_csv

    d = Path(directory)
    man, groups = manifest_groups(d)
    out = {}
    for g, names in sorted(groups.items()):
        free = [n for n in names if man["traces"][n]["role"] != "object"]
        objs = [n for n in names if man["traces"][n]["role"] == "object"]
        dem = {n: read_dem_csv(d / man["traces"][n]["file"]) for n in names}
        sc = man["traces"][names[0]]["scene"]
        period = period_prior_samples(sc["cr"], sc["av"], sc["mv"], FS)
        first = int(round(period))
        row = {"dem": _figures([dem[n].f_xy_N for n in free], [(dem[n].f_xy_N, dem[n].dist_m) for n in objs],
                               first, period)}
        for mat in materials:
            free_sim = [simulate_like(man["traces"][n], mat, seed=500 + k)[1] for k, n in enumerate(free)]
            obj_sim = [simulate_like(man["traces"][n], mat, seed=700 + k)[1:] for k, n in enumerate(objs)]
            row[mat] = _figures(free_sim, obj_sim, first, period)
            if progress:
                progress(f"{g} {mat}: drag {row[mat].get('drag_N')} onset {row[mat].get('onset_cm')}")
        out[g] = row
    return out


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="simulator vs DEM figures (JSON)")
    ap.add_argument("dir", nargs="?", default="tests/fixtures/dem")
    ap.add_argument("--materials", nargs="+", default=list(MATERIALS))
    args = ap.parse_args(argv)
    res = compare(args.dir, args.materials, progress=lambda m: print(f"[sim vs dem] {m}", file=sys.stderr, flush=True))
    print(json.dumps(res, indent=1, default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
