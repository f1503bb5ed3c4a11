"""Presence map (GP + bayes_opt), outlines, IoU, serialisable map update and the Fig. 5 plot."""
import json

import numpy as np
import pytest

from services.explorer import (
    Explorer, ExplorerConfig, GridSpec, MapConfig, PresenceMap, Rake, RakeOutcome, components, decode_grid,
    iou, mask_polygon, object_mask, outlines, rasterize,
)
from services.explorer.oracle import Circle, square
from services.tools.plotting import plot_map

BOUNDS = ((0.0, 0.30), (0.0, 0.25))


def test_grid_spec_covers_the_area_at_5_mm():
    g = GridSpec.over(BOUNDS, 0.005)
    assert (g.nx, g.ny) == (61, 51)
    assert g.points().shape == (61 * 51, 2)
    j, i = g.index_of([(0.0, 0.0), (0.30, 0.25), (0.1001, 0.0499)])
    assert list(i) == [0, 60, 20] and list(j) == [0, 50, 10]


def test_zeros_kept_one_per_cm_and_thinned_to_the_cap():
    m = PresenceMap(BOUNDS, MapConfig(max_zero_obs=100))
    m.add_absence([(0.101, 0.101), (0.104, 0.108), (0.111, 0.101)])   # two share a 1 cm cell
    pts, y = m.observations()
    assert len(pts) == 2 and (y == 0).all()
    m.add_absence(np.random.default_rng(0).uniform(0, 0.25, (3000, 2)))
    m.add_presence((0.1, 0.1))
    pts, y = m.observations()
    assert (y == 0).sum() <= 100 and (y == 7).sum() == 1       # presence never thinned
    assert m.zero_cell_m > 0.01


def test_gp_mean_high_at_presence_low_at_absence_and_variance_falls_where_observed():
    m = PresenceMap(BOUNDS, MapConfig())
    assert m.mean.shape == (m.grid.ny, m.grid.nx)
    m.add_absence([(x, 0.05) for x in np.arange(0.02, 0.28, 0.01)])
    m.add_presence((0.2, 0.18))
    m.update()
    assert m.mean_at((0.2, 0.18))[0] > 4.0
    assert abs(m.mean_at((0.1, 0.05))[0]) < 0.5
    assert m.var_at((0.1, 0.05))[0] < 0.2 * m.prior_var
    assert m.var_at((0.05, 0.22))[0] > 0.8 * m.prior_var
    assert m.suggestion is not None and m.in_bounds(m.suggestion)
    assert m.max_mean_within((0.22, 0.18), 0.03) >= m.mean_at((0.2, 0.18))[0] - 1e-9


def test_update_is_deterministic_for_a_seed():
    def run():
        m = PresenceMap(BOUNDS, MapConfig(), seed=4)
        m.add_absence([(x, 0.1) for x in np.arange(0.02, 0.2, 0.01)])
        m.add_presence((0.22, 0.1))
        m.update()
        return m.suggestion, m.mean.copy()
    (s1, m1), (s2, m2) = run(), run()
    assert s1 == s2 and np.array_equal(m1, m2)


def test_outline_of_a_disc_matches_it_and_iou_behaves():
    g = GridSpec.over(BOUNDS, 0.005)
    truth = rasterize([Circle((0.15, 0.12), 0.05)], g)
    mean = np.where(truth, 7.0, 0.0)
    mask = object_mask(mean)
    assert iou(mask, truth) == 1.0
    polys = outlines(mean, g)
    assert len(polys) == 1
    r = np.hypot(polys[0][:, 0] - 0.15, polys[0][:, 1] - 0.12)
    assert np.all(np.abs(r - 0.05) < 0.006)
    assert iou(np.zeros_like(truth), truth) == 0.0
    assert iou(np.zeros_like(truth), np.zeros_like(truth)) == 1.0
    half = truth.copy()
    half[:, : g.nx // 2] = False
    assert 0.3 < iou(half, truth) < 0.7
    with pytest.raises(ValueError):
        iou(truth, truth[:-1])


def test_mask_fills_enclosed_holes_and_splits_components():
    g = GridSpec.over(BOUNDS, 0.005)
    ring = rasterize([Circle((0.08, 0.1), 0.04)], g) & ~rasterize([Circle((0.08, 0.1), 0.025)], g)
    other = rasterize([square((0.23, 0.15), 0.04)], g)
    mean = np.where(ring | other, 7.0, 0.0)
    mask = object_mask(mean)
    assert mask[g.index_of((0.08, 0.1))][0]                  # the hole inside the ring is filled
    parts = components(mask)
    assert len(parts) == 2 and parts[0].sum() > parts[1].sum()
    poly = mask_polygon(parts[1], g)
    assert np.allclose(poly.mean(axis=0), (0.23, 0.15), atol=0.005)


def _explorer_with_data() -> Explorer:
    ex = Explorer(ExplorerConfig(bounds=BOUNDS, x_init=(0.02, 0.02), max_slides=4, seed=0))
    a = ex.next_action()
    ex.report(RakeOutcome(True, True, (0.15, 0.1), [(0.02 + k * 0.01, 0.02 + k * 0.0062) for k in range(12)]))
    assert isinstance(a, Rake)
    return ex


def test_map_update_is_a_plain_json_dict_in_both_encodings():
    ex = _explorer_with_data()
    msg = ex.map_update()
    text = json.dumps(msg)
    back = json.loads(text)
    assert back["grid"] == ex.map.grid.to_dict()
    assert back["slides_done"] == 1 and back["observations"] == len(ex.map.observations()[1])
    assert np.allclose(decode_grid(back, "mean"), ex.map.mean, atol=1e-3)
    assert back["presence_points"] == [[0.15, 0.1]]
    compact = json.loads(json.dumps(ex.map_update(encoding="f16")))
    assert np.allclose(decode_grid(compact, "var"), ex.map.var, rtol=2e-3, atol=2e-3)
    assert len(json.dumps(compact)) < len(text)
    for poly in back["outlines"]:
        assert all(len(p) == 2 for p in poly)


def test_plot_map_returns_a_png():
    ex = _explorer_with_data()
    png = plot_map(ex.map_update(), [square((0.18, 0.11), 0.05)], ex.paths)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_half_level_radius_is_where_an_isolated_presence_falls_to_the_level():
    from services.explorer.presence_map import half_level_radius

    cfg = MapConfig()
    r = half_level_radius(cfg, 0.5)
    assert 0.02 < r < 0.05
    pm = PresenceMap(((0.0, 0.3), (0.0, 0.3)), cfg)
    pm.add_presence((0.15, 0.15))
    mean = pm.estimate_mean([0])
    row = mean[pm.grid.index_of((0.15, 0.15))[0][0]]
    inside = pm.grid.xs[row > 0.5 * 7.0]
    assert abs((inside.max() - 0.15) - r) <= pm.grid.dx
    assert abs((0.15 - inside.min()) - r) <= pm.grid.dx
    assert half_level_radius(cfg, 0.99) == 0.0          # above the peak: no blob at that level


def test_estimate_mean_can_place_the_presence_points_elsewhere():
    pm = PresenceMap(((0.0, 0.3), (0.0, 0.3)), MapConfig())
    pm.add_presence((0.10, 0.15))
    moved = pm.estimate_mean([0], points=[(0.20, 0.15)])
    j, i = pm.grid.index_of((0.20, 0.15))
    assert moved[j[0], i[0]] > 6.0 and pm.estimate_mean([0])[j[0], i[0]] < 0.5
    with pytest.raises(ValueError):
        pm.estimate_mean([0], points=[(0.2, 0.1), (0.1, 0.1)])


def test_a_presence_points_confidence_weighs_it_in_the_estimate_only():
    pm = PresenceMap(((0.0, 0.3), (0.0, 0.3)), MapConfig())
    pm.add_presence((0.10, 0.15))
    pm.add_presence((0.20, 0.15), confidence=0.5)
    assert pm.presence_confidence == [1.0, 0.5]
    est = pm.estimate_mean([0, 1])
    (j1, j2), (i1, i2) = pm.grid.index_of([(0.10, 0.15), (0.20, 0.15)])
    assert est[j2, i2] == pytest.approx(0.5 * est[j1, i1], rel=0.02)
    pm.update()          # the map's own GP (EI, safety) takes both at 7
    assert pm.mean[j2, i2] == pytest.approx(pm.mean[j1, i1], rel=0.02)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError):
            pm.add_presence((0.1, 0.1), confidence=bad)


def test_the_bench_empty_sandbox_is_the_sandbox_without_its_brick():
    from services.tools.bench.explore import EMPTY, _scene, truth_shapes

    empty, sandbox = _scene(EMPTY), _scene("sandbox_square")
    assert empty.objects == [] and sandbox.objects and truth_shapes(empty) == []
    assert (empty.bed, empty.search_area, empty.material) == (sandbox.bed, sandbox.search_area, sandbox.material)


def test_bulk_registration_fills_bayes_opt_as_one_register_per_point():
    """PresenceMap.update registers its observations in one go (gp_backend.register_all): the
    optimiser must end up as bayes_opt's own register() leaves it (points outside the bounds and
    a duplicate included), with the same suggestion and predictions."""
    from services.explorer.gp_backend import register_all

    m = PresenceMap(BOUNDS, MapConfig())
    rng = np.random.default_rng(1)
    pts = np.vstack([rng.uniform(-0.02, 0.32, (40, 2)), [[0.1, 0.1], [0.1, 0.1]]])
    y = np.where(rng.random(len(pts)) < 0.2, 7.0, 0.0)
    one, bulk = m._optimizer(), m._optimizer()
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for (px, py), t in zip(pts, y):
            one.register(params={"x": px, "y": py}, target=float(t))
        register_all(bulk, pts, y)
        s1, s2 = one.suggest(), bulk.suggest()
    assert np.array_equal(one._space.params, bulk._space.params)
    assert np.array_equal(one._space.target, bulk._space.target)
    assert one._space._cache == bulk._space._cache
    assert one._space.n_duplicate_points == bulk._space.n_duplicate_points == 1
    assert s1 == s2
    grid = m.grid.points()
    a = one.predict([{"x": px, "y": py} for px, py in grid], return_std=True, fit_gp=False)
    b = bulk._gp.predict(grid, return_std=True)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_the_lean_gp_predicts_the_floats_sklearn_does():
    """gp_backend.LeanGPR skips sklearn's input validation for plain float arrays: its mean and
    std must be sklearn's own, bit for bit, for one point (bayes_opt's L-BFGS-B), many and the grid;
    anything else (lists, return_cov) is sklearn's path."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    from services.explorer.gp_backend import LeanGPR, register_all

    m = PresenceMap(BOUNDS, MapConfig())
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.02, 0.32, (60, 2))
    y = np.where(rng.random(len(pts)) < 0.2, 7.0, 0.0)
    bo = m._optimizer()
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        register_all(bo, pts, y)
        bo.suggest()
    gp = bo._gp
    assert isinstance(gp, LeanGPR)
    for q in (rng.uniform(0, 0.3, (1, 2)), rng.uniform(-0.1, 0.4, (7, 2)), m.grid.points()):
        lean, sk = gp.predict(q, return_std=True), GaussianProcessRegressor.predict(gp, q, return_std=True)
        assert np.array_equal(lean[0], sk[0]) and np.array_equal(lean[1], sk[1])
        assert np.array_equal(gp.predict(q), GaussianProcessRegressor.predict(gp, q))
    assert np.array_equal(gp.predict([[0.1, 0.1]]), GaussianProcessRegressor.predict(gp, np.array([[0.1, 0.1]])))
    assert gp.predict(q[:3], return_cov=True)[1].shape == (3, 3)
    # the map's kernel takes the lean kernel path, and a refit (new training points) is not
    # served the previous fit's scaled points
    assert gp._lean_parts() is not None
    gp.fit(pts[:30], y[:30])
    q = rng.uniform(0, 0.3, (5, 2))
    lean, sk = gp.predict(q, return_std=True), GaussianProcessRegressor.predict(gp, q, return_std=True)
    assert np.array_equal(lean[0], sk[0]) and np.array_equal(lean[1], sk[1])


def test_the_lean_expected_improvement_is_bayes_opts_to_the_bit():
    """gp_backend.LeanExpectedImprovement computes EI without scipy.stats' norm objects (the L-BFGS-B
    search calls it one point at a time); its floats must be bayes_opt's own, zero and infinite
    z included (a zero std at a training point)."""
    from bayes_opt import acquisition

    from services.explorer.gp_backend import LeanExpectedImprovement

    rng = np.random.default_rng(5)
    mean = np.concatenate([rng.normal(0, 4, 500), [0.0, 7.1, -3.0, 7.1]])
    std = np.concatenate([rng.uniform(0, 4, 500), [0.0, 0.0, 0.0, 1e-300]])
    lean, ref = LeanExpectedImprovement(xi=0.1), acquisition.ExpectedImprovement(xi=0.1)
    lean.y_max = ref.y_max = 7.0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a, b = lean.base_acq(mean, std), ref.base_acq(mean, std)
        one_a, one_b = lean.base_acq(mean[:1], std[:1]), ref.base_acq(mean[:1], std[:1])
    assert np.array_equal(a, b, equal_nan=True) and np.array_equal(one_a, one_b)
    with pytest.raises(ValueError):
        LeanExpectedImprovement(xi=0.1).base_acq(mean, std)    # y_max unset: bayes_opt's own error
