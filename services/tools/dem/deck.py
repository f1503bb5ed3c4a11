"""A LIGGGHTS-PUBLIC 3.8 deck for one DEM rake: bed box, grains poured and settled, a 1 cm probe
pushed in vertically and driven along the spiral of shared/trajectory.py, an optional fixed object.

Frame: the bed is the box [0, Lx] x [0, Ly] x [0, Lz] (m, z up, floor at 0). The rake advances
along +x (u) and circles to the left (+y, n), as shared.trajectory does for start -> goal = +x:
    p(theta) = start + u (a theta + CR sin theta) + n CR (1 - cos theta),  a = AV / (2 pi).
The spiral's centre line is y = start_y + CR; an object's lateral offset is measured from it (+y).

Time scaling (the point is physics that is not our simulator's, not fidelity): in the DEM the
probe turns at a constant angular rate whose mean path speed is `dem_speed_m_s` (the DEM set: 0.5 m/s,
56x the real V0*MV at MV 0.1, 110x at MV 0.05), and run.py maps each DEM output back to probe time by arc length,
t = s / (V0 * MV), so a CSV sample at 62.5 Hz of probe time averages the DEM steps of that stretch
of path. Grains are soft (the DEM set: 0.8-1.25 MPa, `soft_particles yes`) for a 2e-4 s step;
the flow around the probe is then inertial (inertial number ~0.8 at 0.5 m/s, 3 cm deep), where the
real rake is quasi-static (~0.03): DEM drag levels include a rate-dependent part.

The deck is one file: pour (insert/pack in a region twice the bed height), settle, estimate the
surface as twice the grains' mean centre height (2 * xcm(all,z); robust to a grain on top, unlike
zmax), drop the probe (parked above the pour: LIGGGHTS takes one mesh wall, shared with the object)
to 5 mm above that surface, push it down to the depth, then one run of the spiral with the probe's force (fix mesh/surface/stress, its global
vector f_ID[1..3]) written every `output_every` steps by fix ave/time (averaged over them).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from shared.trajectory import revolution_length_m

DECK_VERSION = 1
PROBE_D_M = 0.01
FORCE_FILE = "probe_force.txt"
SURFACE_FILE = "surface.txt"
DROP_STEPS = 300               # the probe's fall from its park above the pour to just above the surface
PUSH_ABOVE_M = 0.005           # the probe is imported this far above the estimated surface


@dataclass(frozen=True)
class DemObject:
    """A fixed vertical cylinder standing on the floor, its top `top_below_surface_m` under the
    nominal surface (the bench's buried dowel: 2.5 cm, top 5 mm down)."""
    along_m: float                  # centre, along the rake axis from the start point
    offset_m: float = 0.0           # centre, lateral from the spiral's centre line (+y)
    diameter_m: float = 0.025
    top_below_surface_m: float = 0.005


@dataclass(frozen=True)
class DemScene:
    grain_d_m: float = 0.006        # mean diameter; three sizes 0.9 / 1.0 / 1.1 x (30/40/30 % by mass)
    cr: float = 0.02
    av: float = 0.01
    mv: float = 0.1                 # the probe time of the CSV: path speed V0 * MV
    revolutions: float = 4.0        # length of the rake (advance = revolutions * AV)
    depth_m: float = 0.035          # probe tip below the estimated surface
    bed_height_m: float = 0.045     # target settled height
    margin_m: float = 0.02          # probe surface to the side and start walls, at the path's extremes
    far_margin_m: float = 0.04      # ... and to the far wall: the last turns must not feel it as an object
    obj: DemObject | None = None
    seed: int = 1
    dem_speed_m_s: float = 0.35     # mean probe path speed inside the DEM
    dt_s: float = 1e-4
    youngs_pa: float = 5e6
    poisson: float = 0.3
    restitution: float = 0.5
    friction: float = 0.5
    rolling_friction: float = 0.05
    density: float = 2500.0         # glass beads
    packing: float = 0.6            # used only to size the pour
    settle_s: float = 0.3
    push_speed_m_s: float = 0.3
    output_every: int = 2
    extra: dict = field(default_factory=dict)   # free-form notes carried into the manifest

    # ---- geometry -----------------------------------------------------------------------------
    @property
    def a(self) -> float:
        return self.av / (2 * math.pi)

    @property
    def advance_m(self) -> float:
        return self.revolutions * self.av

    @property
    def start_xy(self) -> tuple[float, float]:
        r = PROBE_D_M / 2
        return (self.margin_m + r + self.cr, self.margin_m + r)

    @property
    def bed_xy(self) -> tuple[float, float]:
        """The path's extent plus margins, stretched to hold the object with a margin too."""
        r = PROBE_D_M / 2
        lx = self.advance_m + 2 * self.cr + 2 * r + self.margin_m + self.far_margin_m
        ly = 2 * self.cr + 2 * (r + self.margin_m)
        if self.obj is not None:
            x0, y0 = self.start_xy
            ro = self.obj.diameter_m / 2
            lx = max(lx, x0 + self.obj.along_m + ro + self.far_margin_m)
            ly = max(ly, y0 + self.cr + self.obj.offset_m + ro + self.margin_m)
        return lx, ly

    @property
    def theta_end(self) -> float:
        return 2 * math.pi * self.revolutions

    @property
    def omega(self) -> float:
        """Angular rate in the DEM: mean path speed dem_speed_m_s."""
        return self.dem_speed_m_s * 2 * math.pi / revolution_length_m(self.cr, self.av)

    def contact_theta(self, n: int = 200_000) -> float | None:
        """First spiral angle at which the probe touches the object (None: never, or no object)."""
        if self.obj is None:
            return None
        th = np.linspace(0.0, self.theta_end, n)
        hit = np.flatnonzero(self.gap_m(self.path_xy(th)) <= 0.0)
        return float(th[hit[0]]) if len(hit) else None

    @property
    def theta_stop(self) -> float:
        """The rake ends at contact (the probe's mesh would pass through the object's) or at its end."""
        c = self.contact_theta()
        return min(self.theta_end, c + 0.05) if c is not None else self.theta_end

    @property
    def settle_steps(self) -> int:
        return int(round(self.settle_s / self.dt_s))

    @property
    def push_steps(self) -> int:
        return int(math.ceil((self.depth_m + PUSH_ABOVE_M) / self.push_speed_m_s / self.dt_s))

    @property
    def spiral_first_step(self) -> int:
        """The step the spiral starts at (theta = 0)."""
        return self.settle_steps + DROP_STEPS + self.push_steps

    @property
    def spiral_steps(self) -> int:
        return int(math.ceil(self.theta_stop / self.omega / self.dt_s))

    def path_xy(self, theta: np.ndarray) -> np.ndarray:
        x0, y0 = self.start_xy
        th = np.asarray(theta, dtype=float)
        return np.column_stack([x0 + self.a * th + self.cr * np.sin(th), y0 + self.cr * (1 - np.cos(th))])

    def object_xy(self) -> tuple[float, float] | None:
        if self.obj is None:
            return None
        x0, y0 = self.start_xy
        return x0 + self.obj.along_m, y0 + self.cr + self.obj.offset_m

    def gap_m(self, xy: np.ndarray) -> np.ndarray:
        """Horizontal gap from the probe's surface to the object's (inf without one)."""
        c = self.object_xy()
        if c is None:
            return np.full(len(xy), math.inf)
        return np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) - self.obj.diameter_m / 2 - PROBE_D_M / 2

    # ---- grains -------------------------------------------------------------------------------
    def n_grains(self) -> int:
        lx, ly = self.bed_xy
        d = self.grain_d_m
        vmean = sum(w * math.pi / 6 * (k * d) ** 3 for k, w in ((0.9, 0.3), (1.0, 0.4), (1.1, 0.3)))
        vol = lx * ly * self.bed_height_m * self.packing
        if self.obj is not None:
            top = self.bed_height_m - self.obj.top_below_surface_m
            vol -= math.pi * (self.obj.diameter_m / 2) ** 2 * top * self.packing
        return int(vol / vmean)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["n_grains"] = self.n_grains()
        d["bed_xy_m"] = self.bed_xy
        d["start_xy_m"] = self.start_xy
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DemScene":
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if d.get("obj") is not None:
            d["obj"] = DemObject(**d["obj"])
        return cls(**d)

    def validate(self) -> None:
        if not 0.002 <= self.grain_d_m <= 0.02:
            raise ValueError(f"grain diameter {self.grain_d_m} m outside 2-20 mm")
        if self.cr <= 0 or self.av <= 0 or not 0 < self.mv <= 1:
            raise ValueError("CR, AV must be positive and MV in (0, 1]")
        if not 0 < self.depth_m < self.bed_height_m - self.grain_d_m:
            raise ValueError("the probe tip must stay above the floor by a grain at least")
        if self.revolutions <= 0 or self.dt_s <= 0 or self.dem_speed_m_s <= 0:
            raise ValueError("revolutions, dt and DEM speed must be positive")
        if self.obj is not None:
            c = self.object_xy()
            lx, ly = self.bed_xy
            r = self.obj.diameter_m / 2
            if not (r <= c[0] <= lx - r and r <= c[1] <= ly - r) or c[1] - r < 0:
                raise ValueError(f"object at {c} does not fit the bed {lx:.3f} x {ly:.3f} m")


# ---- STL ------------------------------------------------------------------------------------------
def _facet(a, b, c) -> str:
    a, b, c = (np.asarray(v, dtype=float) for v in (a, b, c))
    n = np.cross(b - a, c - a)
    n = n / (np.linalg.norm(n) or 1.0)
    vs = "".join(f"      vertex {v[0]:.7g} {v[1]:.7g} {v[2]:.7g}\n" for v in (a, b, c))
    return f"  facet normal {n[0]:.6g} {n[1]:.6g} {n[2]:.6g}\n    outer loop\n{vs}    endloop\n  endfacet\n"


def cylinder_stl(name: str, radius: float, z0: float, z1: float, cx: float = 0.0, cy: float = 0.0,
                 n_sides: int = 16, bottom: bool = True, top: bool = True) -> str:
    """A closed (or open-ended) faceted vertical cylinder, outward normals, ASCII STL."""
    out = [f"solid {name}\n"]
    ang = np.linspace(0, 2 * math.pi, n_sides + 1)
    ring = [(cx + radius * math.cos(t), cy + radius * math.sin(t)) for t in ang]
    for i in range(n_sides):
        (xa, ya), (xb, yb) = ring[i], ring[i + 1]
        out.append(_facet((xa, ya, z0), (xb, yb, z0), (xb, yb, z1)))
        out.append(_facet((xa, ya, z0), (xb, yb, z1), (xa, ya, z1)))
        if top:
            out.append(_facet((cx, cy, z1), (xa, ya, z1), (xb, yb, z1)))
        if bottom:
            out.append(_facet((cx, cy, z0), (xb, yb, z0), (xa, ya, z0)))
    out.append(f"endsolid {name}\n")
    return "".join(out)


# ---- deck -----------------------------------------------------------------------------------------
# Scene seeds below this one map onto a 16-prime table, which has only 6 distinct windows (seeds
# s and s + 6 pour the same bed); the decks of the set's first batches used it, so it stays theirs.
# From here on every seed has primes of its own.
OWN_PRIMES_FROM_SEED = 1000


def _is_prime(n: int) -> bool:
    """Trial division: the candidates are ~2e8, so ~7000 odd divisors each, a few ms per deck."""
    if n < 2 or n % 2 == 0:
        return n == 2
    return all(n % d for d in range(3, math.isqrt(n) + 1, 2))


def _seeds(seed: int) -> list[int]:
    """LIGGGHTS wants large primes as seeds: five per scene seed."""
    if seed >= OWN_PRIMES_FROM_SEED:
        out, n = [], 200_000_000 + 10_007 * (seed - OWN_PRIMES_FROM_SEED)   # 10 007 apart: >= 5 primes each
        while len(out) < 5:
            n += 1
            if _is_prime(n):
                out.append(n)
        return out
    primes = [15485863, 15485867, 32452843, 32452867, 49979687, 49979693, 67867967, 67867979,
              86028121, 86028157, 104395301, 104395303, 122949823, 122949829, 141650939, 141650963]
    k = (2 * seed) % (len(primes) - 4)
    return primes[k:k + 5]


def files(scene: DemScene) -> dict[str, str]:
    """{file name: text}: the deck (in.rake) and its STL meshes, to be written into one directory."""
    scene.validate()
    out = {"probe.stl": cylinder_stl("probe", PROBE_D_M / 2, 0.0, scene.bed_height_m + 0.03, top=True, bottom=True)}
    if scene.obj is not None:
        cx, cy = scene.object_xy()
        out["object.stl"] = cylinder_stl("object", scene.obj.diameter_m / 2, 0.0,
                                         scene.bed_height_m - scene.obj.top_below_surface_m, cx, cy,
                                         n_sides=24, bottom=False)
    out["in.rake"] = deck_text(scene)
    return out


def deck_text(scene: DemScene) -> str:
    s = scene
    lx, ly = s.bed_xy
    x0, y0 = s.start_xy
    pour_h = 3.0 * s.bed_height_m
    zbox = pour_h + s.bed_height_m + 0.05
    d = s.grain_d_m
    p = _seeds(s.seed)
    settle_steps, push_steps, above = s.settle_steps, s.push_steps, PUSH_ABOVE_M
    w, a, cr = s.omega, s.a, s.cr
    walls = "\n".join(
        f"fix wall_{n} all wall/gran model hertz tangential history rolling_friction cdt primitive type 1 {pl} {v:.6g}"
        for n, pl, v in (("x0", "xplane", 0.0), ("x1", "xplane", lx), ("y0", "yplane", 0.0), ("y1", "yplane", ly),
                         ("z0", "zplane", 0.0)))
    # LIGGGHTS allows one mesh wall/gran: the probe (parked above the pour) and the object share it.
    meshes = "probe obj" if s.obj is not None else "probe"
    obj = "fix obj all mesh/surface file object.stl type 1\n" if s.obj is not None else ""
    park = pour_h + 0.01
    # theta(step) = W * (step - S0) * DT; dp/dt = W * (u (a + CR cos theta) + n CR sin theta)
    th = f"({w:.10g}*(step-${{s0}})*{s.dt_s:.10g})"
    return f"""# GRAINS DEM rake (services/tools/dem/deck.py v{DECK_VERSION}); scene: {json.dumps(s.to_dict(), sort_keys=True)}
atom_style      granular
atom_modify     map array
boundary        f f f
newton          off
communicate     single vel yes
units           si

region          box block -0.01 {lx + 0.01:.6g} -0.01 {ly + 0.01:.6g} -0.01 {zbox:.6g} units box
create_box      1 box
neighbor        {0.25 * d:.6g} bin
neigh_modify    delay 0

soft_particles  yes
fix m1 all property/global youngsModulus peratomtype {s.youngs_pa:.6g}
fix m2 all property/global poissonsRatio peratomtype {s.poisson:.6g}
fix m3 all property/global coefficientRestitution peratomtypepair 1 {s.restitution:.6g}
fix m4 all property/global coefficientFriction peratomtypepair 1 {s.friction:.6g}
fix m5 all property/global coefficientRollingFriction peratomtypepair 1 {s.rolling_friction:.6g}

pair_style      gran model hertz tangential history rolling_friction cdt
pair_coeff      * *
timestep        {s.dt_s:.6g}
fix             grav all gravity 9.81 vector 0.0 0.0 -1.0

{walls}
fix probe all mesh/surface/stress file probe.stl type 1 move {x0:.7g} {y0:.7g} {park:.6g}
{obj}fix mesh_wall all wall/gran model hertz tangential history rolling_friction cdt mesh n_meshes {len(meshes.split())} meshes {meshes}

fix pts1 all particletemplate/sphere {p[0]} atom_type 1 density constant {s.density:.6g} radius constant {0.45 * d:.6g}
fix pts2 all particletemplate/sphere {p[1]} atom_type 1 density constant {s.density:.6g} radius constant {0.5 * d:.6g}
fix pts3 all particletemplate/sphere {p[2]} atom_type 1 density constant {s.density:.6g} radius constant {0.55 * d:.6g}
fix pdd all particledistribution/discrete {p[3]} 3 pts1 0.3 pts2 0.4 pts3 0.3
region          pour block {0.6 * d:.6g} {lx - 0.6 * d:.6g} {0.6 * d:.6g} {ly - 0.6 * d:.6g} {0.6 * d:.6g} {pour_h:.6g} units box
fix ins all insert/pack seed {p[4]} distributiontemplate pdd vel constant 0. 0. -0.3 insert_every once overlapcheck yes all_in yes particles_in_region {s.n_grains()} region pour ntry_mc 10000
fix integr all nve/sphere

thermo_style    custom step atoms ke
thermo          {max(1, settle_steps // 4)}
thermo_modify   lost ignore norm no
run             {settle_steps}
unfix ins

# surface: twice the mean centre height of the grains
variable zs equal 2.0*xcm(all,z)
print "surface ${{zs}}" file {SURFACE_FILE}
# through the air to {above} m above the surface in {DROP_STEPS} steps, then into the bed at the push speed
variable vdrop equal ({park:.6g}-(v_zs+{above}))/({DROP_STEPS}*{s.dt_s:.6g})
fix drop all move/mesh mesh probe linear 0. 0. -${{vdrop}}
run             {DROP_STEPS}
unfix drop
fix push all move/mesh mesh probe linear 0. 0. {-(s.depth_m + above) / (push_steps * s.dt_s):.8g}
run             {push_steps}
unfix push

variable s0 equal step
variable vx equal {w:.10g}*({a:.10g}+{cr:.10g}*cos({th}))
variable vy equal {w:.10g}*{cr:.10g}*sin({th})
variable vz equal 0.0
fix spiral all move/mesh mesh probe linear/variable v_vx v_vy v_vz
fix fout all ave/time 1 {s.output_every} {s.output_every} f_probe[1] f_probe[2] f_probe[3] file {FORCE_FILE}
thermo          {max(1, s.spiral_steps // 4)}
run             {s.spiral_steps}
"""


def deck_hash(scene: DemScene) -> str:
    """sha256 of the deck and meshes this scene writes (the manifest's deck hash)."""
    h = hashlib.sha256()
    for name, text in sorted(files(scene).items()):
        h.update(name.encode())
        h.update(text.encode())
    return h.hexdigest()[:16]


def write(scene: DemScene, directory) -> str:
    from pathlib import Path

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for name, text in files(scene).items():
        (d / name).write_text(text, encoding="utf-8")
    return str(d / "in.rake")
