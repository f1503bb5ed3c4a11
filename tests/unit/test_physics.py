"""The granular force simulator: periodicity, bed memory, precursor, contact, noise, determinism."""
import csv
import dataclasses
import math

import numpy as np
import pytest

from services.sim import (MATERIALS, PLANETS, Box, Cylinder, FTSensorModel, GranularBed, PenetrationError,
                          Prism, list_scenes, load_scene, simulate_trace)
from services.sim.scene import Scene
from shared.trajectory import period_prior_samples

EMPTY = "sample_container"


def acf_period(f: np.ndarray, prior: float) -> float:
    """Lag of the autocorrelation peak near the prior, refined by a parabola."""
    x = f - f.mean()
    n = len(x)
    ac = np.correlate(x, x, "full")[n - 1:] / np.arange(n, 0, -1)
    lo, hi = int(prior * 0.6), int(prior * 1.4)
    k = lo + int(np.argmax(ac[lo:hi]))
    y0, y1, y2 = ac[k - 1], ac[k], ac[k + 1]
    return k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)


def hf_noise(f: np.ndarray, window: int) -> float:
    """SD of what a running mean over `window` samples does not explain."""
    smooth = np.convolve(f, np.ones(window) / window, mode="same")
    return float((f - smooth)[window:-window].std())


def true_fxy(trace) -> np.ndarray:
    return np.hypot(trace.true_wrench[:, 0], trace.true_wrench[:, 1])


def one_object_scene(obj, material="sand") -> Scene:
    sc = load_scene(EMPTY).with_material(material)
    sc.objects = [obj]
    return sc


def test_scenes_load():
    names = list_scenes()
    for required in ("four_cylinders_sand", "triangle_beside_path", "sandbox_square", "cassia_two_objects",
                     "sample_container"):
        assert required in names
    for name in names:
        sc = load_scene(name)
        assert sc.rakes, name
        for r in sc.rakes:
            assert sc.bed.contains(*r.start) and sc.bed.contains(*r.goal)
    sandbox = load_scene("sandbox_square")
    assert sandbox.bed.x_max - sandbox.bed.x_min == pytest.approx(0.49)
    assert sandbox.bed.y_max - sandbox.bed.y_min == pytest.approx(0.47)
    assert load_scene("cassia_two_objects").material.name == "cassia_seed"
    assert len(load_scene("four_cylinders_sand").objects) == 4
    assert load_scene(EMPTY).objects == []


def test_object_geometry():
    c = Cylinder("c", 0.1, 0.1, 0.02)
    assert c.distance(0.15, 0.1) == pytest.approx(0.03) and c.contains(0.11, 0.1)
    assert c.ray_hit(0.0, 0.1, 1.0, 0.0) == pytest.approx(0.08)
    b = Box("b", 0.0, 0.0, 0.04, 0.02, yaw_deg=90.0)   # rotated: 2 cm along x, 4 cm along y
    assert b.contains(0.0, 0.019) and not b.contains(0.019, 0.0)
    assert b.distance(0.03, 0.0) == pytest.approx(0.02)
    p = Prism("p", [(0, 0), (0.1, 0), (0.05, 0.05)])
    assert p.contains(0.05, 0.01) and not p.contains(0.05, -0.01)
    assert p.distance(0.05, -0.01) == pytest.approx(0.01)
    assert p.ray_hit(0.05, -0.03, 0.0, 1.0) == pytest.approx(0.03)
    assert math.isinf(p.ray_hit(0.05, -0.03, 0.0, -1.0))


def test_mean_drag_level_and_gravity_scaling():
    sc = load_scene(EMPTY)
    kw = dict(kind="linear", start=(0.15, 0.2), goal=(0.25, 0.2), mv=0.3, seed=4)
    earth = true_fxy(simulate_trace(sc, **kw))[120:].mean()
    moon = true_fxy(simulate_trace(sc, planet="moon", **kw))[120:].mean()
    mars = true_fxy(simulate_trace(sc, planet="mars", **kw))[120:].mean()
    # A g d H^2 = 1.69 N in sand at 4 cm, times the fresh-bed factor: 2-3 N on Earth
    assert 1.7 < earth < 5.0
    assert moon / earth == pytest.approx(PLANETS["moon"] / PLANETS["earth"], rel=0.1)
    assert mars / earth == pytest.approx(PLANETS["mars"] / PLANETS["earth"], rel=0.1)
    deep = true_fxy(simulate_trace(sc, depth_m=0.05, **kw))[120:].mean()
    assert deep / earth == pytest.approx((0.05 / 0.04) ** 2, rel=0.15)


@pytest.mark.parametrize("mv", [0.2, 0.4, 0.7])
def test_spiral_period_matches_prior(mv):
    prior = period_prior_samples(0.02, 0.01, mv)
    tr = simulate_trace(load_scene(EMPTY), "spiral", (0.15, 0.2), (0.22, 0.2), mv, seed=11)
    measured = acf_period(tr.f_xy_N[int(prior):], prior)
    assert abs(measured / prior - 1.0) < 0.02


def test_spiral_steadier_than_linear_and_linear_rises_at_end():
    sc = load_scene(EMPTY)
    runs = {}
    for kind in ("linear", "spiral"):
        rakes = [simulate_trace(sc, kind, (0.15, 0.2), (0.30, 0.2), 0.2, seed=s).f_xy_N for s in range(8)]
        n = min(map(len, rakes))
        runs[kind] = np.array([r[:n] for r in rakes])
    sd = {k: v.std(axis=0, ddof=1) for k, v in runs.items()}
    assert sd["linear"].mean() > sd["spiral"].mean()
    assert sd["linear"].max() > sd["spiral"].max()
    lin = runs["linear"].mean(axis=0)
    n = len(lin)
    middle, end = lin[int(0.3 * n):int(0.5 * n)].mean(), lin[int(0.85 * n):].mean()
    assert end > 1.1 * middle
    assert sd["linear"][int(0.8 * n):].mean() > sd["linear"][int(0.3 * n):int(0.5 * n)].mean()
    spi = runs["spiral"].mean(axis=0)
    m = len(spi)
    assert abs(spi[int(0.85 * m):].mean() / spi[int(0.3 * m):int(0.5 * m)].mean() - 1.0) < 0.1


def test_static_friction_transient():
    tr = simulate_trace(load_scene(EMPTY), "spiral", (0.15, 0.2), (0.19, 0.2), 0.2, seed=2)
    f = true_fxy(tr)
    assert f[5:60].mean() > 1.3 * f[600:1040].mean()


def test_object_ahead_raises_force_before_contact_and_contact_is_flagged():
    sc = one_object_scene(Cylinder("post", 0.30, 0.20, 0.0125))
    tr = simulate_trace(sc, "linear", (0.12, 0.2), (0.33, 0.2), 0.2, seed=5)
    f = true_fxy(tr)
    far = f[(tr.gap_m > 0.08) & (tr.t_s > 2.5)].mean()
    near = f[(tr.gap_m > 0.003) & (tr.gap_m < 0.015)].mean()
    assert near > 1.5 * far
    assert tr.contact.any()
    first = int(np.argmax(tr.contact))
    assert tr.gap_m[first] <= 1e-4 and tr.nearest_object[first] == "post"
    assert not tr.contact[:first].any() and (tr.gap_m[:first] > 0).all()
    # the rod stops at the post (or snaps): it never ends up inside it
    intact = slice(0, tr.broken_index)
    assert (tr.x_m[intact] <= 0.30 - 0.0125 - 0.005 + 1e-4).all()
    assert f[first:].max() > f[:first].max() or tr.broken_index is not None


def test_spiral_senses_laterally_linear_does_not():
    sc = load_scene("triangle_beside_path")
    empty = dataclasses.replace(sc, objects=[])   # the same bed, without the brick
    rise = {}
    for name in ("linear_dist_1.5", "spiral_dist_1.5", "linear_dist_0.5"):
        rk = sc.rake(name)
        kw = dict(kind=rk.kind, start=rk.start, goal=rk.goal, mv=rk.mv, cr=rk.cr, av=rk.av, seed=3)
        with_obj = simulate_trace(sc, **kw)
        assert abs(with_obj.gap_m.min() - float(name.split("_")[-1]) / 100) < 5e-4
        without = simulate_trace(empty, **kw)
        w = 25
        diff = np.convolve(true_fxy(with_obj) - true_fxy(without), np.ones(w) / w, mode="valid")
        rise[name] = diff.max()
    assert rise["spiral_dist_1.5"] > 0.8
    assert rise["linear_dist_1.5"] < 0.2
    assert rise["linear_dist_0.5"] > 0.5


def test_denser_packing_jams_earlier():
    sc = one_object_scene(Cylinder("post", 0.30, 0.20, 0.0125))
    intensity = {}
    for phi in (0.58, 0.63):
        tr = simulate_trace(sc, "linear", (0.15, 0.2), (0.28, 0.2), 0.3, seed=1, packing=phi)
        at = (tr.gap_m > 0.025) & (tr.gap_m < 0.03)
        intensity[phi] = tr.jam_intensity[at].mean()
    assert intensity[0.63] > intensity[0.58]


def test_penetration():
    sc = load_scene("four_cylinders_sand")
    bed = GranularBed(sc, seed=0)
    c = sc.objects[0]
    assert not bed.penetrate(c.x, c.y, 0.04)                       # above an object
    assert not bed.penetrate(c.x + c.radius + 0.002, c.y, 0.04)    # rod overlaps its edge
    assert bed.penetrate(c.x + c.radius + 0.01, c.y, 0.04)
    assert not bed.penetrate(-0.01, 0.2, 0.04)                     # outside the bed
    assert bed.penetrate(c.x, c.y, c.top_depth_m - 0.001)          # shallower than its top: fine
    deep = one_object_scene(Box("slab", 0.2, 0.2, 0.1, 0.1, top_depth_m=0.06))
    assert GranularBed(deep).penetrate(0.2, 0.2, 0.04)             # object below the tip
    with pytest.raises(PenetrationError):
        simulate_trace(sc, "linear", (c.x, c.y), (c.x + 0.05, c.y), 0.2)


def test_deterministic_by_seed():
    sc = load_scene("four_cylinders_sand")
    kw = dict(kind="spiral", start=(0.2, 0.19), goal=(0.23, 0.19), mv=0.5, cr=0.01)
    a, b = simulate_trace(sc, seed=9, **kw), simulate_trace(sc, seed=9, **kw)
    c = simulate_trace(sc, seed=10, **kw)
    for col in ("fx_N", "fy_N", "fz_N", "tx", "ty", "tz", "gap_m"):
        assert np.array_equal(getattr(a, col), getattr(b, col))
    assert not np.array_equal(a.fx_N, c.fx_N)


def test_noise_sand_smooth_soybean_spiky():
    sc = load_scene(EMPTY)
    rel = {}
    for mat in ("sand", "soybean"):
        vals = []
        for seed in range(2):
            tr = simulate_trace(sc.with_material(mat), "spiral", (0.15, 0.2), (0.19, 0.2), 0.3, seed=seed)
            f = true_fxy(tr)[300:]
            vals.append(hf_noise(f, 15) / f.mean())
        rel[mat] = np.mean(vals)
    assert rel["soybean"] > 2.0 * rel["sand"]


def test_soybean_smoother_at_higher_mv():
    sc = load_scene(EMPTY).with_material("soybean")
    rel = {}
    for mv in (0.2, 0.7):
        prior = period_prior_samples(0.02, 0.01, mv)
        vals = []
        for seed in range(3):
            tr = simulate_trace(sc, "spiral", (0.15, 0.2), (0.19, 0.2), mv, seed=seed)
            f = tr.f_xy_N[int(prior):]
            vals.append(hf_noise(f, max(3, int(prior / 20))) / f.mean())
        rel[mv] = np.mean(vals)
    assert rel[0.7] < 0.85 * rel[0.2]


def test_closed_loop_stop_and_csv(tmp_path):
    sc = load_scene(EMPTY)
    seen = []

    def stop_when(i, t_s, wrench):
        seen.append((i, t_s, wrench.shape))
        return i == 100

    tr = simulate_trace(sc, "spiral", (0.15, 0.2), (0.2, 0.2), 0.3, stop_when=stop_when)
    assert tr.stopped_index == 100 and len(tr) == 101 and len(seen) == 101
    assert seen[-1][2] == (6,) and seen[1][1] == pytest.approx(1 / 62.5)
    path = tmp_path / "t.csv"
    tr.to_csv(path)
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t_s", "x_m", "y_m", "fx_N", "fy_N", "fz_N", "f_xy_N", "gap_m", "contact"]
    assert len(rows) == 102


def test_sensor_model_and_rate():
    s = FTSensorModel(rate_hz=100, seed=1)
    w = np.array([1.0, -2.0, 0.5, 0.01, 0.02, 0.0])
    reads = np.array([s.measure(w, k / 100) for k in range(400)])
    assert np.allclose(reads.mean(axis=0)[:3], w[:3], atol=0.5)
    assert 0.05 < reads[:, 0].std() < 0.2
    assert np.allclose(reads[:, :3] / 0.01, np.round(reads[:, :3] / 0.01))
    tr = simulate_trace(load_scene(EMPTY), "linear", (0.15, 0.2), (0.17, 0.2), 0.3, fs=100.0)
    assert np.allclose(np.diff(tr.t_s), 0.01)
    # torques from the lever arm: the drag acts ~13 cm below the sensor
    f = tr.true_wrench
    lever = np.median(-f[50:, 4] / f[50:, 0])
    assert 0.12 < lever < 0.14


def test_material_presets():
    assert set(MATERIALS) == {"sand", "cassia_seed", "cat_litter", "soybean"}
    grain = {k: m.grain_d_m for k, m in MATERIALS.items()}
    assert grain["sand"] < grain["cassia_seed"] < grain["soybean"]
    rough = {k: m.roughness for k, m in MATERIALS.items()}
    assert rough["sand"] > rough["cat_litter"] > rough["cassia_seed"] > rough["soybean"]
    assert MATERIALS["sand"].drag_coeff_kg_m3 == pytest.approx(10728)


def test_soybean_near_field_chain_jam_leaves_object_free_traces_alone():
    """The near-field force-chain term (docs/sim_vs_dem.md): steep in the last few millimetres, and
    exactly nothing away from objects, so object-free traces (the calibration's) keep every bit."""
    soy = MATERIALS["soybean"]
    assert soy.chain_ratio > 0 and all(m.chain_ratio == 0 for k, m in MATERIALS.items() if k != "soybean")
    plain = dataclasses.replace(soy, chain_ratio=0.0)
    kw = dict(kind="spiral", start=(0.15, 0.2), goal=(0.25, 0.2), mv=0.5, cr=0.01, seed=4)
    free = load_scene(EMPTY).with_material("soybean")
    a = simulate_trace(free, **kw)
    b = simulate_trace(dataclasses.replace(free, material=plain), **kw)
    assert np.array_equal(a.fx_N, b.fx_N) and np.array_equal(a.fy_N, b.fy_N)
    post = dataclasses.replace(free, objects=[Cylinder("post", 0.27, 0.21, 0.0125)])
    c = simulate_trace(post, **kw)
    d = simulate_trace(dataclasses.replace(post, material=plain), **kw)
    near = (c.gap_m > 0) & (c.gap_m < 0.003) & ~c.contact
    assert near.sum() > 5
    assert true_fxy(c)[near].mean() > 1.8 * true_fxy(d)[near].mean()
    # reach 5 x 1.5 mm along rays that start up to 1.8 cm beside the rod (JAM_RAY_OFFSETS)
    first_within_reach = int(np.argmax(c.gap_m < 0.026))
    assert first_within_reach > 100
    assert np.array_equal(c.fx_N[:first_within_reach], d.fx_N[:first_within_reach])


def test_the_noise_filter_is_scipys_lfilter_bit_for_bit():
    from scipy.signal import lfilter

    from services.sim.noise import _first_order
    rng = np.random.default_rng(3)
    for pole in (0.3, 0.99, 0.999937):
        for b0 in (1.0, 1.0 - pole):
            x = rng.normal(size=4096) * (rng.pareto(2.2, 4096) + 1.0)
            zi = np.array([rng.normal()])
            want, want_z = lfilter([b0], [1.0, -pole], x, zi=zi)
            got, got_z = _first_order(b0, pole, x, zi)
            assert np.array_equal(got, want) and np.array_equal(got_z, want_z)
    assert _first_order(1.0, 0.5, np.zeros(0), np.array([0.25]))[1][0] == 0.25


@pytest.mark.parametrize("material", ["sand", "cat_litter", "cassia_seed", "soybean"])
def test_calibration_lanes_never_feel_the_container_walls(material):
    """Calibration rakes are object-free: the wedge must not reach the sample container's walls from
    any lane (the lane nearest a wall, full length), or a long jam length would put a wall precursor
    into every calibration and its thresholds."""
    from services.sim.physics import simulate_trace
    from services.sim.scene import load_scene
    from services.tools.worlds import sim_calibration as sc

    scene = load_scene(sc.SCENE).with_material(material)
    start = (sc.LANE_X0_M, sc.LANE_Y0_M)
    tr = simulate_trace(scene, "spiral", start, (start[0] + sc.MAX_LANE_M, start[1]), 0.7, cr=sc.CAL_CR_M,
                        av=sc.CAL_AV_M, depth_m=sc.CAL_DEPTH_M, seed=3)
    assert not tr.contact.any()
    assert float(np.max(tr.jam_intensity)) == 0.0
