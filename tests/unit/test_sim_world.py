"""SimWorld: the granular simulator + calibrated GP detector as the explorer's RakeWorld."""
import numpy as np

from services.explorer import Explorer, ExplorerConfig, MapConfig, SafetyPolicy, run_exploration
from services.explorer.safety import blind_advance_m
from services.tools.worlds.sim_world import SimWorld
from services.jamming_detector.calibration import Calibration
from services.sim.scene import load_scene

CAL = Calibration.load("deploy/calibration/sand.json")


def test_penetration_above_the_brick_fails_and_counts_as_a_collision():
    scene = load_scene("sandbox_square")
    w = SimWorld(scene, CAL, mv=0.3)
    assert not w.penetrate((0.27, 0.25)) and w.collisions == 1
    assert w.penetrate((0.12, 0.12)) and w.collisions == 1


def test_short_exploration_has_no_collisions_and_keeps_one_bed():
    scene = load_scene("sandbox_square")
    w = SimWorld(scene, CAL, mv=0.3, seed=1)
    dc = w.detector_config
    blind = blind_advance_m(dc.skip + dc.train_window, "spiral", 0.02, 0.01, 0.3, dc.fs)
    assert 0.0 < blind < 0.09      # start skip + window of the calibration (shrinking with the detector's work)
    sa = scene.search_area
    cfg = ExplorerConfig(bounds=((sa["x_min"], sa["x_max"]), (sa["y_min"], sa["y_max"])), x_init=(0.10, 0.10),
                         max_slides=2, seed=1, presence_offset_m=0.03, map=MapConfig(max_zero_obs=200))
    ex = Explorer(cfg, SafetyPolicy(blind_m=blind))
    bed = w.bed
    summary = run_exploration(ex, w)
    assert summary["slides"] >= 1 and w.bed is bed
    assert w.collisions == 0 and ex.collisions == 0
    assert bed.loose.max() > 0                       # the raked wakes stay in the bed
    rec = w.records[0]
    assert rec.scored_from_m is not None or not rec.alarm
    steps = np.hypot(*np.diff(np.asarray(ex.paths[0][:-1]), axis=0).T)
    assert np.all(steps < 0.0125)
