"""OracleWorld behaviour and a short BPES exploration of a 49x47 cm sandbox with a 10 cm brick."""
import math

import numpy as np

from services.explorer import Explorer, ExplorerConfig, MapConfig, RasterPlanner, iou, rasterize, run_exploration
from services.explorer.oracle import Circle, OracleWorld, signed_gap, square

SEARCH = ((0.05, 0.44), (0.05, 0.42))     # 49x47 cm sandbox, inset 5 cm from the walls (text S8)
BRICK = square((0.27, 0.25), 0.10)


def test_signed_gap_of_polygons_and_circles():
    g = signed_gap([(0.27, 0.25), (0.37, 0.25), (0.27, 0.32)], [BRICK])
    assert np.allclose(g, [-0.05, 0.05, 0.02])
    assert np.allclose(signed_gap([(0.0, 0.0), (0.3, 0.0)], [Circle((0.1, 0.0), 0.05)]), [0.05, 0.15])


def test_rake_towards_the_brick_alarms_within_sensing_range_and_never_touches_it():
    w = OracleWorld([BRICK])
    out = w.rake((0.06, 0.25), (0.30, 0.25), "spiral")
    assert out.penetrated and out.alarm and not out.collided
    gap = signed_gap([out.stop_xy], [BRICK])[0]
    assert w.probe_radius < gap < w.sensing_distance
    steps = np.hypot(*np.diff(np.asarray(out.path_xy_samples), axis=0).T)
    assert np.allclose(steps[:-1], 0.01, atol=0.002)          # one sample per cm of raking
    clear = w.rake((0.06, 0.08), (0.40, 0.08), "linear")
    assert not clear.alarm and math.dist(clear.stop_xy, (0.40, 0.08)) < 1e-6
    assert w.collisions == 0


def test_penetration_fails_near_the_brick_and_collides_on_top_of_it():
    w = OracleWorld([BRICK])
    assert w.penetrate((0.1, 0.1)) and w.collisions == 0
    assert not w.penetrate((0.34, 0.25)) and w.collisions == 0   # 2 cm from the edge: jamming, no contact
    assert not w.penetrate((0.27, 0.25)) and w.collisions == 1   # straight above it


def _explore(planner_cls, slides: int, seed: int = 0):
    # the oracle alarms only at objects: no wake-exit false alarms, so no wake rule (workflow.py)
    cfg = ExplorerConfig(bounds=SEARCH, x_init=(0.06, 0.06), max_slides=slides, seed=seed,
                         map=MapConfig(max_zero_obs=300), wake_lookback_m=0.0)
    planner = planner_cls(cfg)
    world = OracleWorld([BRICK])
    summary = run_exploration(planner, world)
    return planner, world, summary


def test_short_exploration_outlines_the_brick_without_collisions():
    ex, world, summary = _explore(Explorer, 12)
    assert summary["slides"] == 12
    assert world.collisions == 0 and ex.collisions == 0
    assert summary["alarms"] >= 2
    truth = rasterize([BRICK], ex.map.grid)
    assert iou(ex.object_mask(), truth) > 0.15
    polys = ex.outlines()
    assert polys and min(np.hypot(*(np.asarray(p).mean(axis=0) - (0.27, 0.25))) for p in polys) < 0.08


def test_raster_baseline_has_the_same_interface_and_no_collisions():
    raster, world, summary = _explore(RasterPlanner, 6)
    assert summary["slides"] == 6 and world.collisions == 0
    directions = [np.sign(p[-1][0] - p[0][0]) for p in raster.paths]
    assert directions == [1, -1, 1, -1, 1, -1]               # boustrophedon
    ys = [line[0][1] for line in raster.lines]
    assert min(ys) == SEARCH[1][0] and max(ys) <= SEARCH[1][1]

