"""The main job, short: `grains demo --quick` runs the whole mission in the sim and leaves a run
folder with the bag, the calibration, the detection plot, the map, the ground digest and the report.
It checks what the mission must achieve: the stop happened before contact, the map has an outline
and it lies on the buried brick (the scene's ground truth), the ground station got summaries; and
that every process is gone afterwards. Quick uploads the deployed calibration instead of calibrating."""
import json
import shutil
import signal
import subprocess

import jsonschema
import pytest
from mcap.reader import make_reader

from tests.helpers import REPO, env, grains_cmd

pytestmark = pytest.mark.smoke


# the exploration is done at its first outline: 3-9 slides mostly, the whole budget at worst
@pytest.mark.timeout(900)
def test_demo_quick_leaves_a_complete_run_folder(tmp_path):
    out = tmp_path / "runs"
    proc = subprocess.Popen(grains_cmd("demo", "--quick", "--out", str(out)), cwd=str(REPO), env=env(),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=840)
    except subprocess.TimeoutExpired:
        # Ctrl-C: the demo's finally stops its graph (a kill would orphan the graph's processes)
        proc.send_signal(signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
        pytest.fail(f"grains demo --quick did not finish in 840 s\n{stdout[-4000:]}{stderr[-4000:]}")
    log = stdout[-4000:] + stderr[-4000:]
    runs = list(out.glob("demo-*"))
    assert len(runs) == 1, log
    run = runs[0]
    for name in ("report.html", "figures.json", "detection.png", "map.png", "map.json", "ground_report.html",
                 "calibration/sand.json", "calibration/table.txt"):
        assert (run / name).is_file(), f"{name} missing\n{log}"
    assert list((run / "bag").glob("*.mcap")), log
    figs = json.loads((run / "figures.json").read_text())["figures"]
    prox = figs["proximity"]
    assert prox["outcome"] == "stopped_by_detector" and not prox["contact"], prox
    assert prox["stopped_before_contact"] and prox["gap_at_stop_m"] > 0
    assert prox["replay"]["same_as_live"], prox["replay"]
    expl = figs["exploration"]
    assert expl["state"] == "done" and expl["outlines"] >= 1, expl
    # the outline is on the brick (the scene's truth), not merely drawn: a mission that outlines
    # nothing real fails here (issue 16: two alarms 11-14 cm from the brick once confirmed each other)
    assert expl["outline_overlaps_object"] and expl["outline_truth"]["overlap_cells"] > 0, \
        (expl["outline_truth"], figs["alarm_truth"])
    # every alarm was compared with the truth (the proximity rake's stop among them)
    assert figs["alarm_truth"]["rows"] and all(r["gap_to_object_m"] is not None for r in figs["alarm_truth"]["rows"])
    assert figs["ground_summaries"] > 0
    assert proc.returncode == 0, log
    # the live ground page: its URL printed at the start, a screenshot linked from the report
    assert "ground station live page: http://127.0.0.1:" in stdout, log
    if shutil.which("chromium"):
        assert (run / "ground_page.png").stat().st_size > 10_000, log
        assert 'href="ground_page.png"' in (run / "report.html").read_text()
    # the bag's Foxglove views: the first message of every foxglove.* channel matches its schema
    firsts = {}
    with open(sorted((run / "bag").glob("*.mcap"))[0], "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name.startswith("foxglove.") and channel.topic not in firsts:
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
                firsts[channel.topic] = schema.name
    assert firsts == {"/foxglove/map": "foxglove.Grid", "/foxglove/map_outlines": "foxglove.SceneUpdate",
                      "/foxglove/objects": "foxglove.SceneUpdate", "/foxglove/probe": "foxglove.PoseInFrame"}
    # nothing left running from the demo's graph
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(run) not in ps, "processes of the demo are still running"
