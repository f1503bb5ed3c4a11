"""Ground truth in the tools' reports: every alarm's gap to the nearest object, the outline against the
scene, and the demo report rendering them, interrupted runs included."""
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from services.explorer.outline import outlines
from services.explorer.presence_map import GridSpec
from services.sim.physics import ROD_RADIUS_M
from services.sim.scene import load_scene
from services.tools.truth import alarm_summary, alarm_truth, outline_truth, scene_from_truth
from shared.messages import JammingAlarm, SceneTruth

SANDBOX = load_scene("sandbox_square")       # one 6 cm brick at (0.27, 0.25), yaw 10 deg


def _state(blob_centre, half=0.02) -> dict:
    """A map state whose mean is presence (7) on a square blob, with the explorer's outline of it."""
    grid = GridSpec.over(((0.09, 0.40), (0.09, 0.38)))
    pts = grid.points()
    inside = (np.abs(pts[:, 0] - blob_centre[0]) <= half) & (np.abs(pts[:, 1] - blob_centre[1]) <= half)
    mean = np.where(inside, 7.0, 0.0).reshape(grid.ny, grid.nx)
    return {"grid": {"x0": grid.x0, "y0": grid.y0, "dx": grid.dx, "nx": grid.nx, "ny": grid.ny}, "encoding": "list",
            "mean": mean.tolist(), "var": np.ones_like(mean).tolist(),
            "outlines": [p.tolist() for p in outlines(mean, grid)], "presence_points": [], "slides_done": 3,
            "max_slides": 20, "observations": 10}


def test_alarm_gap_is_the_rod_surface_to_the_footprint():
    # 5 cm right of the brick's centre: 2 cm beyond the (rotated) 3 cm half-width, less the rod radius
    brick = SANDBOX.objects[0]
    rows = alarm_truth([(0.32, 0.25), (0.171, 0.127)], SANDBOX)
    assert rows[0]["nearest_object"] == "square"
    assert abs(rows[0]["gap_to_object_m"] - round(brick.distance(0.32, 0.25) - ROD_RADIUS_M, 4)) < 1e-9
    assert 0.0 < rows[0]["gap_to_object_m"] < 0.03
    assert rows[1]["gap_to_object_m"] > 0.1               # the quick demo's false alarm of issue 16
    s = alarm_summary(rows)
    assert (s["alarms"], s["near_object"], s["far_from_objects"]) == (2, 1, 1)


def test_no_object_means_no_gap():
    empty = SimpleNamespace(objects=[], bed=SANDBOX.bed)
    rows = alarm_truth([(0.2, 0.2)], empty)
    assert rows[0]["gap_to_object_m"] is None and rows[0]["nearest_object"] is None
    assert alarm_summary(rows)["far_from_objects"] == 1


def test_outline_on_the_brick_overlaps_and_one_elsewhere_does_not():
    on = outline_truth(_state((0.27, 0.25), half=0.03), SANDBOX)
    assert on["outline_overlaps_object"] and on["outline_iou"] > 0.6 and on["iou"] > 0.6
    off = outline_truth(_state((0.15, 0.13)), SANDBOX)
    assert off["outlines"] == 1 and not off["outline_overlaps_object"] and off["outline_iou"] == 0.0
    assert off["per_outline"][0]["centroid_gap_to_object_m"] > 0.1


def test_scene_from_truth_uses_the_published_objects():
    moved = {**SANDBOX.objects[0].to_dict(), "x": 0.2}
    sc = scene_from_truth(SceneTruth(scene="sandbox_square[sand]", material="sand", planet="earth", objects=[moved]))
    assert sc.objects[0].x == 0.2 and sc.bed == SANDBOX.bed


def _alarm(x, y, rake_id=7):
    return JammingAlarm(rake_id=rake_id, x=x, y=y, z_score=4.0, score=3.1, threshold=2.93, f_xy=1.0, mu=0.5,
                        sigma=0.1, trigger_seq=1, sample_ns=1)


def test_interrupted_demo_report_renders_the_truth(tmp_path: Path):
    from services.tools.harness.mission import DemoOptions, DemoResult
    from services.tools.harness.report import write_report

    scene_msg = SceneTruth(scene="sandbox_square[sand]", material="sand", planet="earth",
                           objects=[o.to_dict() for o in SANDBOX.objects])
    session = SimpleNamespace(alarm_log=[(_alarm(0.171, 0.127), scene_msg), (_alarm(0.31, 0.25), scene_msg)],
                              paths={1: [(0.1, 0.1), (0.2, 0.2)]})
    result = DemoResult(tmp_path, figures={"phases": {}}, timings_s={"total": 1.0}, interrupted="exploration")
    mission = SimpleNamespace(opts=DemoOptions(), result=result, calibration=None, session=session,
                              map_state=_state((0.15, 0.13)))
    page = write_report(mission).read_text()
    assert "INTERRUPTED" in page and "Every alarm against the ground truth" in page and "overlaps no object" in page
    figs = json.loads((tmp_path / "figures.json").read_text())
    assert figs["interrupted"] == "exploration"
    expl = figs["figures"]["exploration"]
    assert expl["state"] == "interrupted" and expl["outline_overlaps_object"] is False
    at = figs["figures"]["alarm_truth"]
    assert [r["nearest_object"] for r in at["rows"]] == ["square", "square"]
    assert at["per_scene"]["sandbox_square"]["far_from_objects"] == 1 and expl["alarm_truth"]["alarms"] == 2


def test_report_without_a_session_still_renders(tmp_path: Path):
    from services.tools.harness.mission import DemoOptions, DemoResult
    from services.tools.harness.report import write_report

    result = DemoResult(tmp_path, figures={"phases": {}}, timings_s={}, interrupted="startup")
    mission = SimpleNamespace(opts=DemoOptions(), result=result, calibration=None, session=None)
    assert "no alarm was raised" in write_report(mission).read_text()
