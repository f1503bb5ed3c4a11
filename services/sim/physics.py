"""Reduced-order granular force model of a vertical rod raking a bed, and the trace simulator.

Pure library (numpy, scipy; never zenoh). What it models, and why:
- Mean drag F = A g d H^2 (Albert et al. PRL 1999; A = 10 728 kg/m^3 for sand, the GRAINS
  authors' simulator), scaled by packing (denser -> stronger) and by the bed state ahead of the rod.
- The bed is a 2 mm grid. The rod loosens a band around its path (a fluidised wake); loosened
  grains drag less. A spiral keeps moving through its own wake and only its leading crescent
  meets fresh grains, once per revolution: |F_xy| is periodic with the revolution (eq. S2).
- A pile of grains grows in front of a rod that keeps one direction and raises its effective
  depth; turning sheds it (deposited as surcharge). A straight rake drifts up toward its end with
  growing spread; a spiral sheds its pile all the time and stays steady (paper Fig. 2D-F).
- Static friction: a larger force after each start that decays over ~500 samples (paper Fig. 4A/B).
- Grain-scale fluctuations (services.sim.noise): stick-slip with power-law drops plus collisions,
  averaged over the path travelled per sample.
- Jamming precursor: the dense failure wedge in front of the moving rod loads any obstacle in it.
  Rays are cast ahead of the rod; an obstacle at distance g along a ray adds
  (jam_ratio - 1) * F * P(g) * lateral_weight, P rising exponentially as g closes (Stone et al.
  Nature 2004) with a length scale ~ sqrt(g * depth), longer for denser beds, over a reach of
  3 lengths within McKyes' (1.7-4) x depth, capped at 2.3 x depth (WEDGE_REACH_MAX_DEPTHS). The
  wedge is narrow: off-axis rays weigh exp(-(offset/0.6 cm)^2), so a straight rake barely senses an
  object beside it while a spiral turns its wedge through 360 deg.
  Materials with `chain_ratio` > 0 add the abrupt near-field jam of force chains that the LIGGGHTS
  set shows for 5.5-7 mm grains (4-7 x the drag in the last 0.5 cm, onset 1-1.5 cm: docs/sim_vs_dem.md):
  chain_ratio * F * C(g), C exponential in g with length chain_length_m, exactly 0 beyond
  CHAIN_REACH_LENGTHS lengths, along the same rays and lateral weights.
- Contact: the rod (ABS, 1 cm x 14 cm cantilever) cannot pass an obstacle; the arm's overtravel
  bends it and the force rises with its bending stiffness.
Coordinates: bed frame, metres; forces on the rod from the medium, torques about the sensor at the
rod's top (z up). Gaps are from the rod surface; a negative gap is the arm's overtravel past contact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.ndimage import gaussian_filter

from services.sim.ft_model import FTSensorModel
from services.sim.materials import EARTH_G, REFERENCE_DEPTH_M, Material, gravity
from services.sim.noise import GrainNoise
from services.sim.scene import BuriedObject, Scene, load_scene
from shared.trajectory import CONTROL_RATE_HZ, TrajectorySpec, period_prior_samples, waypoints

ROD_DIAMETER_M = 0.01
ROD_RADIUS_M = ROD_DIAMETER_M / 2
ROD_LENGTH_M = 0.14
ROD_BENDING_STIFFNESS_N_M = 3 * 2.1e9 * (math.pi * ROD_DIAMETER_M ** 4 / 64) / 0.127 ** 3  # ABS, 3EI/L^3
GRID_CELL_M = 0.002
PACKING_DRAG_GAIN = 8.0        # d ln F / d phi: drag grows steeply with packing (Gravish et al. 2010)
PACKING_JAM_GAIN = 6.0         # d ln(jam length) / d phi: denser beds jam earlier (paper text S3)
FRESH_BED_FACTOR = 1.30        # undisturbed bed ahead of the rod
LOOSE_BED_FACTOR = 0.85        # the rod's own fluidised wake
STATIC_DECAY_S = 1.8           # static-friction transient: ~500 samples at 62.5 Hz to fade
ELASTIC_LOAD_M = 4e-4          # force builds over this travel when the rod starts from rest
PILE_GAIN = 0.025              # initial pile height per metre of straight travel
PILE_FEEDBACK_M = 0.0008       # pile height at which its capture rate has doubled
PILE_MAX_M = 0.022             # the mound spills sideways beyond this height
PILE_TURN_RAD = 0.6            # turning by this angle sheds ~63 % of the pile
LATERAL_WEDGE_M = 0.006        # off-axis decay of the failure wedge (Fig. 2G: ~0.5 cm lateral reach)
# The wedge's reach (McKyes: 1.7-4 x depth for friction angles 30-40 deg) is capped at 2.3 x depth:
# a long jam length must not load the wedge from the calibration container's walls (>= 9.5 cm away).
WEDGE_REACH_MAX_DEPTHS = 2.3
CHAIN_REACH_LENGTHS = 5.0     # the near-field chain term is exactly 0 beyond this many chain lengths
JAM_RAY_OFFSETS = (-0.018, -0.012, -0.007, -0.0035, 0.0, 0.0035, 0.007, 0.012, 0.018)
SENSOR_FORCE_CAP_N = 300.0
# 3D-printed ABS breaks between layers at ~18 MPa: M = F * 0.127 m, sigma = M (d/2) / I -> ~14 N
ROD_BREAK_FORCE_N = 18e6 * (math.pi * ROD_DIAMETER_M ** 4 / 64) / (ROD_DIAMETER_M / 2) / 0.127


class PenetrationError(ValueError):
    """The probe cannot go down here (above an object or outside the bed)."""


@dataclass
class ProbeTruth:
    gap_m: float                     # rod surface to the nearest obstacle (inf if none); < 0: overtravel
    contact: bool                    # the rod touches an object
    nearest_object: str | None
    jam_intensity: float = 0.0       # 0..1, how loaded the failure wedge is by an obstacle
    broken: bool = False             # the rod snapped against an obstacle (paper Fig. 4E)
    wall_gap_m: float = math.inf     # rod surface to the container wall
    x_m: float = 0.0                 # where the rod actually is (it stops at obstacles)
    y_m: float = 0.0


def jam_scales(material: Material, g: float, depth_m: float, packing: float) -> tuple[float, float]:
    """(precursor length scale, wedge reach) of a rake at depth_m under gravity g in a bed of this packing."""
    lam = material.jam_length_m * math.sqrt(g * depth_m / (EARTH_G * REFERENCE_DEPTH_M))
    lam *= math.exp(PACKING_JAM_GAIN * (packing - material.packing))
    reach = min(max(3.0 * lam, 1.7 * depth_m), WEDGE_REACH_MAX_DEPTHS * depth_m)
    return lam, reach


def decay_profile(g: float, length: float, reach: float) -> float:
    """1 at contact (gap g <= 0), exactly 0 from `reach` on, exponential of `length` in between."""
    if g >= reach:
        return 0.0
    if g <= 0.0:
        return 1.0
    e_r = math.exp(-reach / length)
    return (math.exp(-g / length) - e_r) / (1.0 - e_r)


def _unit(x: float, y: float) -> tuple[float, float, float]:
    n = math.hypot(x, y)
    return (x / n, y / n, n) if n > 1e-15 else (0.0, 0.0, 0.0)


class GranularBed:
    """A stateful bed: penetrate, rake (step by step), and the bed remembers what raking did."""

    def __init__(self, scene: Scene | str, seed: int = 0, planet: str | float = "earth",
                 packing: float | None = None):
        self.scene = load_scene(scene) if isinstance(scene, (str, Path)) else scene
        self.material = self.scene.material
        self.g = gravity(planet)
        self.packing = float(packing if packing is not None else self.scene.packing_fraction)
        if not 0.0 < self.packing < 1.0:      # exp(gain * packing) overflows the physics otherwise
            raise ValueError(f"packing fraction must be in (0, 1), got {packing!r}")
        # independent streams, so that adding an object or a rake never reshuffles the others
        bed_ss, noise_ss, rake_ss, obj_ss = np.random.SeedSequence(seed).spawn(4)
        bed_rng = np.random.default_rng(bed_ss)
        self._rng = np.random.default_rng(rake_ss)
        bed = self.scene.bed
        self._nx = int(math.ceil((bed.x_max - bed.x_min) / GRID_CELL_M)) + 1
        self._ny = int(math.ceil((bed.y_max - bed.y_min) / GRID_CELL_M)) + 1
        self.loose = np.zeros((self._nx, self._ny))
        self.surcharge = np.zeros((self._nx, self._ny))
        # hand-prepared beds: a global packing offset plus centimetre-scale patches
        field_ = gaussian_filter(bed_rng.normal(size=(self._nx, self._ny)), sigma=0.01 / GRID_CELL_M)
        field_ /= field_.std() or 1.0
        het = self.material.heterogeneity_phi
        self.phi_offset = field_ * het + bed_rng.normal(0.0, 0.5 * het)
        self._noise = GrainNoise(self.material, np.random.default_rng(noise_ss))
        # each object jams a little differently: per-object length and strength factors
        self._jam_var = {}
        for o in self.scene.objects:
            obj_rng = np.random.default_rng([int(obj_ss.generate_state(1)[0]), *o.name.encode()])
            self._jam_var[o.name] = (float(obj_rng.lognormal(0.0, 0.15)), float(obj_rng.lognormal(0.0, 0.08)))
        r_loose = ROD_RADIUS_M + min(max(6 * self.material.grain_d_m, 0.004), 0.012)
        k = int(math.ceil(r_loose / GRID_CELL_M))
        ii, jj = np.mgrid[-k:k + 1, -k:k + 1]
        dist = np.hypot(ii, jj) * GRID_CELL_M
        self._loose_stamp = np.clip(1.2 - 0.6 * dist / r_loose, 0.0, 1.0) * (dist <= r_loose)
        self._stamp_k = k
        self._stamp_i, self._stamp_j = ii.astype(float), jj.astype(float)
        k2 = int(math.ceil(0.01 / GRID_CELL_M))
        i2, j2 = np.mgrid[-k2:k2 + 1, -k2:k2 + 1]
        d2 = np.hypot(i2, j2) * GRID_CELL_M
        self._pile_stamp = np.clip(1.0 - d2 / 0.01, 0.0, None)
        self._pile_stamp /= self._pile_stamp.max()
        self._pile_k = k2
        self._rod: tuple[float, float] | None = None
        self._depth = 0.0
        self._raking = False
        self._tip_force = 0.0

    # ---- geometry -------------------------------------------------------------------------
    def obstacles(self, depth_m: float | None = None) -> list[BuriedObject]:
        d = self._depth if depth_m is None else depth_m
        return [o for o in self.scene.objects if o.is_obstacle(d)]

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        bed = self.scene.bed
        i = int((x - bed.x_min) / GRID_CELL_M + 0.5)
        j = int((y - bed.y_min) / GRID_CELL_M + 0.5)
        return min(max(i, 0), self._nx - 1), min(max(j, 0), self._ny - 1)

    def _stamp(self, grid: np.ndarray, x: float, y: float, stamp: np.ndarray, k: int, mode: str,
               value: float = 1.0) -> None:
        i, j = self._cell(x, y)
        i0, i1 = max(i - k, 0), min(i + k + 1, self._nx)
        j0, j1 = max(j - k, 0), min(j + k + 1, self._ny)
        if i0 >= i1 or j0 >= j1:
            return
        s = stamp[i0 - (i - k):i1 - (i - k), j0 - (j - k):j1 - (j - k)]
        patch = grid[i0:i1, j0:j1]
        if mode == "max":
            np.maximum(patch, s * value, out=patch)
        elif mode == "add":
            patch += s * value
        else:  # "scale": flatten what the rod passes through
            patch *= 1.0 - s * value

    def nearest(self, x: float, y: float, depth_m: float | None = None) -> tuple[float, str | None]:
        """Gap from the rod surface at (x, y) to the nearest obstacle, and its name."""
        best, name = math.inf, None
        for o in self.obstacles(depth_m):
            d = o.distance(x, y) - ROD_RADIUS_M
            if d < best:
                best, name = d, o.name
        return best, name

    def _collides(self, x: float, y: float) -> bool:
        bed = self.scene.bed
        if not bed.contains(x, y, ROD_RADIUS_M):
            return True
        return any(o.distance(x, y) < ROD_RADIUS_M for o in self._near_obstacles)

    def _resolve_position(self, x: float, y: float) -> tuple[float, float, float]:
        """Where the rod ends up when the arm commands (x, y): it stops at the first obstacle."""
        px, py = self._rod
        if not self._collides(x, y):
            if not self._blocked:
                return x, y, 0.0
            # after a contact, stay put until the straight way from the rod to the arm is free
            n = 8
            if not any(self._collides(px + (x - px) * k / n, py + (y - py) * k / n) for k in range(1, n)):
                self._blocked = False
                return x, y, 0.0
            return px, py, math.hypot(x - px, y - py)
        lo, hi = 0.0, 1.0
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            if self._collides(px + (x - px) * mid, py + (y - py) * mid):
                hi = mid
            else:
                lo = mid
        ax, ay = px + (x - px) * lo, py + (y - py) * lo
        self._blocked = True
        return ax, ay, math.hypot(x - ax, y - ay)

    # ---- the rake ---------------------------------------------------------------------------
    def penetrate(self, x: float, y: float, depth_m: float) -> bool:
        """Push the rod down to depth_m at (x, y). False above an object, outside the bed or too deep."""
        bed = self.scene.bed
        if depth_m <= 0 or depth_m > bed.depth_m - 0.005 or not bed.contains(x, y, ROD_RADIUS_M):
            return False
        for o in self.scene.objects:
            if o.top_depth_m < depth_m and o.distance(x, y) < ROD_RADIUS_M:
                return False
        self._rod = (x, y)
        self._depth = depth_m
        self._stamp(self.loose, x, y, self._loose_stamp, self._stamp_k, "max", 0.6)
        # tip bearing (N_q ~ 20) while pushing down; half of it stays once the rod is held
        rho_g = self.material.bulk_density_kg_m3 * self.g
        self._tip_force = 0.5 * 20.0 * rho_g * depth_m * math.pi * ROD_RADIUS_M ** 2
        return True

    def begin_rake(self, x: float, y: float, depth_m: float) -> None:
        """Start raking from (x, y) at depth_m (penetrating first if needed): still grains, static friction."""
        if self._rod is None or math.dist(self._rod, (x, y)) > 1e-6 or abs(self._depth - depth_m) > 1e-9:
            if not self.penetrate(x, y, depth_m):
                raise PenetrationError(f"cannot penetrate to {depth_m} m at ({x:.3f}, {y:.3f})")
        self._raking = True
        self._t = 0.0
        self._s = 0.0
        self._static_amp = float(self._rng.uniform(0.7, 1.0))
        self._pile = 0.0
        self._pile_gain = PILE_GAIN * float(self._rng.lognormal(0.0, 0.3))
        self._heading: tuple[float, float] | None = None
        self._stopped_for = 0.0
        self._blocked = False
        self.broken = False
        self._last_stamp = (math.inf, math.inf)
        self._last_drag = 0.0
        lam, reach = self._jam_scales()
        self._jam_length, self._jam_reach = lam, reach
        self._chain_length = self.material.chain_length_m
        self._chain_reach = CHAIN_REACH_LENGTHS * self._chain_length if self.material.chain_ratio > 0 else 0.0
        margin = reach + 0.03
        self._near_obstacles = self.obstacles()
        self._cull = margin

    def end_rake(self) -> None:
        """Lift the rod out: the next rake starts from rest."""
        self._raking = False
        self._rod = None

    def _jam_scales(self) -> tuple[float, float]:
        return jam_scales(self.material, self.g, self._depth, self.packing)

    def _profile(self, g: float, lam: float) -> float:
        """Precursor profile: 1 at contact, 0 at the wedge's reach, exponential in between."""
        return decay_profile(g, lam, self._jam_reach)

    def _chain(self, g: float) -> float:
        """Near-field force-chain profile: 1 at contact, exactly 0 from the chain reach on."""
        return decay_profile(g, self._chain_length, self._chain_reach)

    def _jamming(self, px: float, py: float, mx: float, my: float):
        """Load of the failure wedge ahead (heading mx, my): (intensity, direction to obstacle, lever,
        near-field chain load)."""
        best = (0.0, 0.0, 0.0, None, 1.0)
        chain = 0.0
        nx, ny = -my, mx
        bed = self.scene.bed
        cands = []
        for o in self._near_obstacles:
            cx, cy, rad = o.bounding_circle
            if math.hypot(cx - px, cy - py) - rad < self._cull:
                var = self._jam_var.get(o.name, (1.0, 1.0))
                z = min(o.top_depth_m, self._depth) if o.top_depth_m > 0 else 0.0
                overlap = 1.0 - (z / self._depth) ** 2
                cands.append((o, var, overlap, o.name))
        if bed.wall_distance(px, py) < self._cull:
            cands.append((None, (1.0, 1.0), 1.0, "wall"))
        for o, (lam_f, ratio_f), overlap, name in cands:
            lam = self._jam_length * lam_f
            for off in JAM_RAY_OFFSETS:
                a = abs(off)
                w = 1.0 if a <= ROD_RADIUS_M else math.exp(-((a - ROD_RADIUS_M) / LATERAL_WEDGE_M) ** 2)
                ox, oy = px + off * nx, py + off * ny
                t = bed.wall_ray_hit(ox, oy, mx, my) if o is None else o.ray_hit(ox, oy, mx, my)
                if t == math.inf:
                    continue
                gap = t - math.sqrt(max(ROD_RADIUS_M ** 2 - a * a, 0.0))
                val = w * overlap * ratio_f * self._profile(gap, lam)
                if gap < self._chain_reach:
                    chain = max(chain, w * overlap * ratio_f * self._chain(gap))
                if val > best[0]:
                    hx, hy = ox + t * mx - px, oy + t * my - py
                    ux, uy, _ = _unit(hx, hy)
                    top = 0.0 if o is None else min(max(o.top_depth_m, 0.0), self._depth)
                    best = (val, ux or mx, uy or my, name, top)
        return (*best, chain)

    def _sample_bed(self, px, py, mx, my):
        ahead = ROD_RADIUS_M + 0.004
        i, j = self._cell(px + ahead * mx, py + ahead * my)
        i2, j2 = self._cell(px + 2.5 * ahead * mx, py + 2.5 * ahead * my)
        loose = 0.65 * self.loose[i, j] + 0.35 * self.loose[i2, j2]
        sur = self.surcharge[i, j]
        phi = self.phi_offset[i, j]
        side = ROD_RADIUS_M + 0.003
        il, jl = self._cell(px + ROD_RADIUS_M * mx - side * my, py + ROD_RADIUS_M * my + side * mx)
        ir, jr = self._cell(px + ROD_RADIUS_M * mx + side * my, py + ROD_RADIUS_M * my - side * mx)
        return loose, sur, phi, self.loose[il, jl] - self.loose[ir, jr]

    def step(self, x: float, y: float, vx: float, vy: float, dt: float) -> tuple[np.ndarray, ProbeTruth]:
        """Move the rod toward the arm's (x, y) with velocity (vx, vy) over dt; the true wrench there."""
        if not self._raking:
            raise RuntimeError("step() outside a rake: call begin_rake() first")
        m = self.material
        if self.broken:
            # what is left of the rod hangs in the air: the sensor sees nothing but itself
            gap, name = self.nearest(x, y)
            return np.zeros(6), ProbeTruth(gap_m=gap, contact=True, nearest_object=name, broken=True,
                                           wall_gap_m=self.scene.bed.wall_distance(x, y) - ROD_RADIUS_M,
                                           x_m=x, y_m=y)
        px, py = self._rod
        ax, ay, over = self._resolve_position(x, y)
        self._rod = (ax, ay)
        dx, dy, ds = _unit(ax - px, ay - py)
        vux, vuy, speed = _unit(vx, vy)
        s0 = self._s
        self._s += ds
        self._t += dt
        if speed > 1e-6:
            mx, my = vux, vuy
        elif ds > 1e-9:
            mx, my = dx, dy
        elif self._heading is not None:
            mx, my = self._heading
        else:
            mx, my = 1.0, 0.0
        moving = speed > 1e-6 and (ds > 1e-9 or over > 0.0)
        self._stopped_for = 0.0 if moving else self._stopped_for + dt
        H = self._depth

        # ---- the pile in front of the rod: grows when going straight, shed when turning
        if self._heading is not None and ds > 0.0:
            turn = math.atan2(self._heading[0] * my - self._heading[1] * mx,
                              self._heading[0] * mx + self._heading[1] * my)
            shed = self._pile * (1.0 - math.exp(-abs(turn) / PILE_TURN_RAD))
            if self._rng.random() < ds / 0.05 * (self._pile / 0.01):
                shed += self._pile * float(_avalanche(self._rng))   # pile avalanches, power-law sizes
            shed = min(shed, self._pile)
            self._pile -= shed
            if shed > 0.0:
                self._stamp(self.surcharge, ax + mx * 0.012, ay + my * 0.012, self._pile_stamp,
                            self._pile_k, "add", 0.5 * shed)
            # a bigger mound captures more grains (growth speeds up) until it spills at PILE_MAX_M
            self._pile += (self._pile_gain * ds * (1.0 + self._pile / PILE_FEEDBACK_M)
                           * max(1.0 - self._pile / PILE_MAX_M, 0.0))
        if ds > 0.0 or speed > 1e-6:
            self._heading = (mx, my)

        # ---- the bed ahead
        loose, sur, dphi, side_loose = self._sample_bed(ax, ay, mx, my)
        h_eff = H + self._pile + sur
        phi_eff = self.packing + dphi
        drag = (m.drag_coeff_kg_m3 * self.g * ROD_DIAMETER_M * h_eff * h_eff
                * math.exp(PACKING_DRAG_GAIN * (phi_eff - m.packing))
                * (FRESH_BED_FACTOR + (LOOSE_BED_FACTOR - FRESH_BED_FACTOR) * min(loose, 1.0)))
        drag *= 1.0 + self._static_amp * math.exp(-self._t / STATIC_DECAY_S)
        drag *= 1.0 - math.exp(-self._s / ELASTIC_LOAD_M)

        # ---- the bed behind: the rod leaves a loosened wake and flattens surcharge
        if math.hypot(ax - self._last_stamp[0], ay - self._last_stamp[1]) >= 0.5 * GRID_CELL_M:
            # the wake: grains beside and behind the rod are sheared loose, those ahead are pushed
            k = self._stamp_k
            behind = (self._stamp_i * mx + self._stamp_j * my) <= 0.0
            self._stamp(self.loose, ax, ay, self._loose_stamp * behind, k, "max")
            self._stamp(self.surcharge, ax, ay, self._loose_stamp, self._stamp_k, "scale", 0.5)
            self._last_stamp = (ax, ay)

        e_drag, e_lat, e_jam = self._noise.window(s0, self._s)
        jam_i, jdx, jdy, jam_name, jam_top, chain_i = self._jamming(ax, ay, mx, my)
        if not moving:
            # a held rod: stresses relax toward a residual and the grains stop rearranging
            drag = self._last_drag * (0.4 + 0.6 * math.exp(-self._stopped_for / 0.5))
        else:
            self._last_drag = drag
        f_drag = max(drag * (1.0 + e_drag * (1.0 + 2.0 * jam_i)), 0.03 * drag)
        jam_size = 0.6 + 0.1 * m.grain_d_m / 1e-3
        jam_noise = max(1.0 + 0.5 * jam_size * e_jam, 0.2)
        f_jam = drag * (m.jam_ratio - 1.0) * jam_i * jam_noise
        if chain_i > 0.0:          # (a separate term: materials without it keep their traces to the bit)
            f_jam += drag * m.chain_ratio * chain_i * jam_noise
        f_lat = drag * (0.25 * side_loose + e_lat)
        gap, name = self.nearest(ax, ay)
        contact_obj = gap <= 1e-4
        wall_gap = self.scene.bed.wall_distance(ax, ay) - ROD_RADIUS_M
        f_contact = min(ROD_BENDING_STIFFNESS_N_M * over, SENSOR_FORCE_CAP_N)
        cnx, cny = jdx, jdy
        if over > 0.0:
            cnx, cny, _ = _unit(x - ax, y - ay)
        fx = -f_drag * mx - f_lat * my - f_jam * jdx - f_contact * cnx
        fy = -f_drag * my + f_lat * mx - f_jam * jdy - f_contact * cny
        fz = 0.2 * f_drag + 0.1 * f_jam + self._tip_force * (0.6 if moving else 1.0)
        # levers below the sensor: drag stress grows with depth -> resultant at 2/3 of the depth
        lever_drag = ROD_LENGTH_M - H / 3.0
        zt = jam_top
        zc = (2.0 / 3.0) * (H ** 3 - zt ** 3) / max(H ** 2 - zt ** 2, 1e-12)
        lever_jam = ROD_LENGTH_M - H + zc
        fx_d, fy_d = -f_drag * mx - f_lat * my, -f_drag * my + f_lat * mx
        fx_j, fy_j = fx - fx_d, fy - fy_d
        tx = lever_drag * fy_d + lever_jam * fy_j
        ty = -(lever_drag * fx_d + lever_jam * fx_j)
        tz = ROD_RADIUS_M * f_drag * 0.5 * e_lat
        wrench = np.array([fx, fy, fz, tx, ty, tz])
        if over > 0.0:
            gap = -over
        if (over > 0.0 or contact_obj) and math.hypot(fx, fy) > ROD_BREAK_FORCE_N:
            self.broken = True
        truth = ProbeTruth(gap_m=gap, contact=bool(contact_obj or (over > 0.0 and wall_gap > 1e-4)),
                           nearest_object=name, jam_intensity=jam_i, broken=self.broken, wall_gap_m=wall_gap,
                           x_m=ax, y_m=ay)
        return wrench, truth


def _avalanche(rng) -> float:
    u = rng.random()
    lo, hi, a = 0.05, 0.6, -0.5          # P(f) ~ f^-1.5 on [0.05, 0.6]
    return (lo ** a + u * (hi ** a - lo ** a)) ** (1.0 / a)


# ---- traces -------------------------------------------------------------------------------------
CSV_COLUMNS = ("t_s", "x_m", "y_m", "fx_N", "fy_N", "fz_N", "f_xy_N", "gap_m", "contact")


@dataclass
class Trace:
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    fx_N: np.ndarray
    fy_N: np.ndarray
    fz_N: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    tz: np.ndarray
    gap_m: np.ndarray
    contact: np.ndarray
    stopped_index: int | None = None
    broken_index: int | None = None             # first sample after the rod snapped (None: intact)
    true_wrench: np.ndarray | None = None       # (n, 6) wrench before the sensor model
    jam_intensity: np.ndarray | None = None
    nearest_object: list = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def f_xy_N(self) -> np.ndarray:
        return np.hypot(self.fx_N, self.fy_N)

    def __len__(self) -> int:
        return len(self.t_s)

    def to_csv(self, path) -> None:
        cols = [self.t_s, self.x_m, self.y_m, self.fx_N, self.fy_N, self.fz_N, self.f_xy_N, self.gap_m,
                self.contact.astype(int)]
        fmt = ["%.4f", "%.6f", "%.6f", "%.3f", "%.3f", "%.3f", "%.3f", "%.6f", "%d"]
        np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(CSV_COLUMNS),
                   comments="", fmt=fmt)


def simulate_trace(scene: Scene | str, kind: str, start, goal, mv: float, cr: float = 0.02,
                   av: float = 0.01, depth_m: float = 0.04, seed: int = 0, fs: float = 62.5,
                   planet: str | float = "earth", packing: float | None = None,
                   stop_when: Callable[[int, float, np.ndarray], bool] | None = None,
                   bed: GranularBed | None = None, sensor: FTSensorModel | None = None) -> Trace:
    """One rake along shared.trajectory waypoints, sampled by the F/T sensor at fs.

    `stop_when(i, t_s, measured_wrench6)` is asked after every sample; True stops the rod there.
    Pass `bed` to rake a bed that earlier rakes have already disturbed.
    """
    sc = load_scene(scene) if isinstance(scene, (str, Path)) else scene
    bed = bed or GranularBed(sc, seed=seed, planet=planet, packing=packing)
    sensor = sensor or FTSensorModel(rate_hz=fs, seed=seed + 7919)
    spec = TrajectorySpec(kind=kind, start=tuple(start), goal=tuple(goal), mv=mv, cr=cr, av=av)
    wp = waypoints(spec, rate_hz=CONTROL_RATE_HZ)
    n = int(math.floor(wp.duration_s * fs)) + 1
    t = np.arange(n) / fs
    xs, ys = np.interp(t, wp.t_s, wp.x_m), np.interp(t, wp.t_s, wp.y_m)
    vxs, vys = np.interp(t, wp.t_s, wp.vx_m_s), np.interp(t, wp.t_s, wp.vy_m_s)
    vxs[-1] = vys[-1] = 0.0
    bed.begin_rake(float(xs[0]), float(ys[0]), depth_m)
    meas = np.zeros((n, 6))
    true = np.zeros((n, 6))
    pos = np.zeros((n, 2))
    gap = np.full(n, math.inf)
    contact = np.zeros(n, dtype=bool)
    jam = np.zeros(n)
    names: list = []
    stopped = broken = None
    dt = 1.0 / fs
    px, py = float(xs[0]), float(ys[0])
    for i in range(n):
        x, y = float(xs[i]), float(ys[i])
        step_len = math.hypot(x - px, y - py)
        n_sub = max(1, int(math.ceil(step_len / (0.5 * GRID_CELL_M))))
        if n_sub == 1:
            w, tr = bed.step(x, y, float(vxs[i]), float(vys[i]), dt)
        else:
            w = np.zeros(6)
            for k in range(1, n_sub + 1):
                f = k / n_sub
                wk, tr = bed.step(px + (x - px) * f, py + (y - py) * f, float(vxs[i]), float(vys[i]), dt / n_sub)
                w += wk / n_sub
        px, py = x, y
        true[i] = w
        meas[i] = sensor.measure(w, float(t[i]))
        pos[i] = (tr.x_m, tr.y_m)
        gap[i], contact[i], jam[i] = tr.gap_m, tr.contact, tr.jam_intensity
        names.append(tr.nearest_object)
        if tr.broken and broken is None:
            broken = i
        if stop_when is not None and stop_when(i, float(t[i]), meas[i]):
            stopped = i
            break
    bed.end_rake()
    k = (stopped + 1) if stopped is not None else n
    meta = {"scene": sc.name, "material": sc.material.name, "kind": kind, "start": tuple(start),
            "goal": tuple(goal), "mv": mv, "cr": cr, "av": av, "depth_m": depth_m, "seed": seed, "fs": fs,
            "planet": planet, "packing": bed.packing}
    if kind == "spiral":
        meta["period_prior_samples"] = period_prior_samples(cr, av, mv, fs)
    return Trace(t_s=t[:k], x_m=pos[:k, 0], y_m=pos[:k, 1], fx_N=meas[:k, 0], fy_N=meas[:k, 1],
                 fz_N=meas[:k, 2], tx=meas[:k, 3], ty=meas[:k, 4], tz=meas[:k, 5], gap_m=gap[:k],
                 contact=contact[:k], stopped_index=stopped, broken_index=broken, true_wrench=true[:k], jam_intensity=jam[:k],
                 nearest_object=names[:k], meta=meta)
