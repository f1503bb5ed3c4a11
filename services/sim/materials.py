"""Granular material presets and planetary gravity for the force simulator.

Pure data (dataclasses only). Every number has a source or a stated reason:
- drag coefficient A of F = A g d H^2: sand 10 728 kg/m^3 is the GRAINS authors' own simulator
  value (1.7 N at 4 cm); the others scale with bulk density and friction, with an excess for
  grains that are large against the 1 cm rod (Albert et al. PRL 1999: drag grows as d_grain/d_rod -> 1).
- jamming length (precursor length scale at 4 cm depth on Earth): sized so that the GRAINS detector,
  closed loop at MV* (`grains bench proximity`, CR 1 cm), stops at the paper's median distances
  (sand ~4.2 cm, cat litter ~4.5, cassia seed ~2.7, soybean ~1.3; Fig. 4G): the paper's detector
  saw the precursor there in real grains (sand and cat litter: 10 cm, longer than the capped 9.2 cm
  reach, so a near-linear ramp). Soybean's spiky noise also needs a higher jam ratio (4.0): at 2.0,
  an excess of 1 x the drag at contact, no length reached the paper's distance.
  How it was sized, and the 20 %-of-the-drag guess it replaced: docs/sim_vs_dem.md.
- noise amplitudes: smooth in sand, spiky in soybean (paper text S4, fig. S3).
- near-field force-chain jam (chain_*): the steep last centimetre of the DEM precursor at 5.5-7 mm
  glass spheres (docs/sim_vs_dem.md), on soybean, the one preset of that grain size.
"""
from __future__ import annotations

from dataclasses import dataclass

PLANETS: dict[str, float] = {"earth": 9.81, "moon": 1.62, "mars": 3.71}

EARTH_G = PLANETS["earth"]
REFERENCE_DEPTH_M = 0.04


@dataclass(frozen=True)
class Material:
    name: str
    grain_d_m: float               # typical grain diameter
    roughness: float               # 0 (smooth) .. 1 (sand, the roughest in the paper)
    grain_density_kg_m3: float     # solid density of one grain
    packing: float                 # default packing fraction phi of a freshly prepared bed
    drag_coeff_kg_m3: float        # A in F = A g d H^2 at the default packing
    jam_length_m: float            # precursor length scale at 4 cm depth on Earth, default packing
    jam_ratio: float               # force at contact / mean drag (authors' simulator: 2.35-2.5)
    stick_slip_rel: float          # relative size of stick-slip load fluctuations
    collision_rel: float           # relative size of discrete grain-collision spikes
    heterogeneity_phi: float       # SD of local packing fraction in a hand-prepared bed
    # Near-field force-chain jam (abrupt, within ~1.5 cm): excess at contact over the mean drag and
    # its exponential length; 0 = none. Fitted to the LIGGGHTS set (docs/sim_vs_dem.md), whose
    # excess grows with grain size and, extrapolated linearly, vanishes near 3.4 mm: soybean only.
    chain_ratio: float = 0.0
    chain_length_m: float = 0.003

    @property
    def bulk_density_kg_m3(self) -> float:
        return self.grain_density_kg_m3 * self.packing


MATERIALS: dict[str, Material] = {
    "sand": Material(
        name="sand", grain_d_m=1.0e-3, roughness=1.0, grain_density_kg_m3=2650.0, packing=0.60,
        drag_coeff_kg_m3=10728.0, jam_length_m=0.100, jam_ratio=2.5,
        stick_slip_rel=0.08, collision_rel=0.03, heterogeneity_phi=0.008),
    "cat_litter": Material(
        name="cat_litter", grain_d_m=3.5e-3, roughness=0.75, grain_density_kg_m3=2100.0, packing=0.56,
        drag_coeff_kg_m3=8200.0, jam_length_m=0.100, jam_ratio=2.4,
        stick_slip_rel=0.09, collision_rel=0.10, heterogeneity_phi=0.008),
    "cassia_seed": Material(
        name="cassia_seed", grain_d_m=3.0e-3, roughness=0.45, grain_density_kg_m3=1300.0, packing=0.62,
        drag_coeff_kg_m3=6800.0, jam_length_m=0.030, jam_ratio=2.25,
        stick_slip_rel=0.09, collision_rel=0.12, heterogeneity_phi=0.008),
    "soybean": Material(
        name="soybean", grain_d_m=6.5e-3, roughness=0.2, grain_density_kg_m3=1200.0, packing=0.62,
        drag_coeff_kg_m3=6200.0, jam_length_m=0.025, jam_ratio=4.0,
        stick_slip_rel=0.14, collision_rel=0.40, heterogeneity_phi=0.008,
        chain_ratio=12.0, chain_length_m=0.0015),
}


def gravity(planet: str | float) -> float:
    """Gravity in m/s^2 from a preset name or a number."""
    if isinstance(planet, (int, float)):
        if planet <= 0:
            raise ValueError("gravity must be positive")
        return float(planet)
    try:
        return PLANETS[planet.lower()]
    except KeyError:
        raise ValueError(f"unknown planet {planet!r}; known: {', '.join(PLANETS)}") from None


def get_material(name: str) -> Material:
    try:
        return MATERIALS[name]
    except (KeyError, TypeError):        # TypeError: not even a string (a scene file's "material": [])
        raise ValueError(f"unknown material {name!r}; known: {', '.join(MATERIALS)}") from None
