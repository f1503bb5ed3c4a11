"""How much precursor the deployed detector needs, against what the simulator's presets give
(docs/sim_vs_dem.md, "How much precursor the detector needs").

Per material at the deployed file's MV*: on object-free simulated rakes (sample container, CR 2 cm,
AV 1 cm, 30 cm, beds 11-13) a step of e x the local mean drag is added three revolutions after the
blind stretch; the smallest e of GRID that alarms within one revolution. Next to it, the preset's
head-on precursor excess at the paper's median stop distance and the gap where it reaches that e.

    python -m services.tools.dem.step_sensitivity        (~1 min)
"""
from __future__ import annotations

import json
import math

import numpy as np

from services.tools.bench.proximity_sweep import PAPER_RANGE_CM as PAPER_MEDIAN_CM   # Fig. 4G medians

GRID = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.3, 1.6, 2.0, 3.0)
BEDS = (11, 12, 13)
LENGTH_M = 0.30


def head_on_excess(material: str, gap_m: float) -> float:
    """(jam_ratio - 1) P(g) + the chain term, on Earth at the calibration depth and default packing
    (services/sim/physics.py: the profiles the bed casts along its rays, lateral weight 1)."""
    from services.sim.materials import EARTH_G, MATERIALS
    from services.sim.physics import CHAIN_REACH_LENGTHS, decay_profile, jam_scales
    from services.tools.worlds.sim_calibration import CAL_DEPTH_M

    m = MATERIALS[material]
    lam, reach = jam_scales(m, EARTH_G, CAL_DEPTH_M, m.packing)
    chain = (m.chain_ratio * decay_profile(gap_m, m.chain_length_m, CHAIN_REACH_LENGTHS * m.chain_length_m)
             if m.chain_ratio else 0.0)
    return (m.jam_ratio - 1.0) * decay_profile(gap_m, lam, reach) + chain


def needed_step(material: str) -> dict:
    from services.jamming_detector.calibration import Calibration
    from services.jamming_detector.core import run_trace
    from services.sim.ft_model import FTSensorModel
    from services.sim.physics import simulate_trace
    from services.sim.scene import load_scene
    from services.tools.worlds import sim_calibration as sc
    from shared.process_registry import REPO_ROOT
    from shared.trajectory import FS_FT_HZ, revolution_length_m, speed_m_s

    cal = Calibration.load(REPO_ROOT / "deploy" / "calibration" / f"{material}.json")
    mv = cal.mv_star
    scene = load_scene(sc.SCENE).with_material(material)
    cfg = cal.detector_config(sc.CAL_CR_M, sc.CAL_AV_M, mv)
    rev = int(revolution_length_m(sc.CAL_CR_M, sc.CAL_AV_M) / speed_m_s(mv) * FS_FT_HZ)
    found: list[float | None] = []
    for seed in BEDS:
        sensor = FTSensorModel(rate_hz=FS_FT_HZ, seed=seed + 7919)
        tare = sensor.offset.copy()
        start = (sc.LANE_X0_M, sc.LANE_Y0_M)
        tr = simulate_trace(scene, "spiral", start, (start[0] + LENGTH_M, start[1]), mv, cr=sc.CAL_CR_M,
                            av=sc.CAL_AV_M, depth_m=sc.CAL_DEPTH_M, seed=seed, fs=FS_FT_HZ, sensor=sensor)
        f = np.hypot(tr.fx_N - tare[0], tr.fy_N - tare[1])
        k0 = cfg.blind_samples + 3 * rev
        base = run_trace(tr.t_s[:k0 + rev], f[:k0 + rev], cfg)
        if base.alarm_index is not None:
            found.append(None)          # alarms without the step: no answer from this bed
            continue
        level = float(np.mean(f[k0 - rev:k0]))
        hit = None
        for e in GRID:
            g = f[:k0 + rev].copy()
            g[k0:] += e * level
            r = run_trace(tr.t_s[:k0 + rev], g, cfg)
            if r.alarm_index is not None and r.alarm_index >= k0:
                hit = e
                break
        found.append(hit)
    known = [e for e in found if e is not None]
    need = float(np.median(known)) if known else math.nan
    reach_cm = next((g / 100.0 for g in range(2000, -1, -1) if head_on_excess(material, g / 10000) >= need), None)
    paper = PAPER_MEDIAN_CM[material]
    return {"material": material, "mv": mv, "threshold": round(cfg.threshold, 2), "min_step_excess": found,
            "excess_at_paper_median": round(head_on_excess(material, paper / 100), 2), "paper_median_cm": paper,
            "needed_reached_head_on_cm": reach_cm}


def main() -> int:
    for material in PAPER_MEDIAN_CM:
        print(json.dumps(needed_step(material)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
