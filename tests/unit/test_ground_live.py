"""The live ground page's model (services/ground_station/live.py), its HTTP server on loopback
(web.py, in-process), and the summariser's detection trace, on a synthetic downlink."""
import json

import pytest
import urllib.request

from services.ground_station.core import GroundLedger
from services.ground_station.live import GRACE_S, NS, LiveModel
from services.ground_station.web import GroundWeb, LiveHub
from tests.synthetic_downlink import RoverStory

T0 = 1_800_000_000 * NS          # a fixed ground time: nothing here reads the wall clock


def _deliver(model, story, ert_ns):
    s = story.close()
    s.header.wall_ns = ert_ns          # the rover's wall stamp; the link delay is 0 here
    model.on_summary(s, ert_ns)
    return s


def test_two_times_latest_values_and_staleness_from_the_registry_rate():
    story, model = RoverStory(window_s=0.2), LiveModel(light_delay_s=0.0)
    story.heartbeats()
    story.force()
    _deliver(model, story, T0)
    keys = {r["key"]: r for r in model.latest.values()}
    assert "rover/health/explorer" in keys and "rover/ft/wrench" in keys
    row = keys["rover/health/explorer"]
    assert row["rover_ns"] == 100 * NS and row["ert_ns"] == T0 and model.window_s == 0.2
    # heartbeat 2 Hz, window 0.2 s: expected every max(0.5, 0.2) s, plus the grace
    assert row["stale_after_s"] == pytest.approx(0.5 + GRACE_S)
    assert not model.is_stale("rover/health/explorer", T0 + int(1.4 * NS))
    assert model.is_stale("rover/health/explorer", T0 + int(1.6 * NS))
    model2 = LiveModel(light_delay_s=1.3)
    story.force()
    _deliver(model2, story, T0)
    # wrench 62.5 Hz: the window is the expected period; plus the light delay
    assert model2.latest["rover/ft/wrench"]["stale_after_s"] == pytest.approx(0.2 + 1.3 + GRACE_S)


def test_alarms_have_severity_and_their_acknowledgement_is_recorded(tmp_path):
    story, model = RoverStory(window_s=0.2), LiveModel()
    story.heartbeats(ready={"jamming_detector": False})
    story.rake_command(11)
    story.jamming_stop(11)
    story.arm_fault(12)
    _deliver(model, story, T0)
    kinds = {a.kind: a for a in model.alarms}
    assert kinds["jamming alarm"].severity == "warning"
    assert kinds["arm fault"].severity == "critical"
    assert kinds["detector disarmed"].active
    ledger = GroundLedger(str(tmp_path / "ledger.sqlite"))
    rec = model.ack(kinds["arm fault"].id, "ana", T0 + NS)
    ledger.record_ack(rec)
    assert model.ack(kinds["arm fault"].id, "bob", T0 + 2 * NS) is None        # once
    assert ledger.acks()[0]["operator"] == "ana" and ledger.acks()[0]["kind"] == "arm fault"
    story.heartbeats()                                                       # armed again: cleared
    _deliver(model, story, T0 + NS)
    assert not kinds["detector disarmed"].active


def test_link_outage_service_down_and_the_snapshot_after_the_gap():
    story, model = RoverStory(window_s=0.2), LiveModel()
    story.heartbeats()
    story.map(slides=2)
    _deliver(model, story, T0)
    model.tick(T0 + int(0.5 * NS))
    assert not model.link_down
    model.tick(T0 + int((model.outage_after_s() + 0.1) * NS))
    assert model.link_down and any(a.kind == "link outage" and a.active for a in model.alarms)
    assert not any(a.kind == "service down" for a in model.alarms)           # the link is out, not the services
    story.heartbeats(skip=("explorer",))
    story.map(slides=5)
    back = T0 + 5 * NS
    _deliver(model, story, back)
    assert not model.link_down
    gap = model.gap_view()[-1]
    assert gap["end_ert_ns"] == back
    changed = {c["key"]: c for c in gap["changed"]}
    assert "slides 2/20" in changed["rover/explorer/map"]["before"] and "slides 5/20" in changed["rover/explorer/map"]["after"]
    model.tick(back + int(0.5 * NS))          # no heartbeat of the explorer since before the outage: down
    assert any(a.kind == "service down" and "explorer" in a.text for a in model.alarms)


def test_command_history_joins_commands_and_outcomes_in_both_times():
    story, model = RoverStory(window_s=0.2), LiveModel()
    story.explore(7)
    story.rake_command(11)
    _deliver(model, story, T0)
    story.jamming_stop(11)
    story.explore_status(7, "done", 4)
    _deliver(model, story, T0 + NS)
    rake = model.commands["rake:11"]
    assert rake["outcome"].startswith("stopped_by_detector") and rake["ert_ns"] == T0 and rake["outcome_ert_ns"] == T0 + NS
    assert rake["rover_ns"] < rake["outcome_rover_ns"]
    assert model.commands["stop:11"]["outcome"].startswith("arm halted")
    assert model.commands["explore:7"]["outcome"].startswith("done")


def test_the_summary_carries_the_detection_trace_of_the_stopped_rake_within_budget():
    story = RoverStory(window_s=2.0, budget_bytes=2048)
    story.rake_command(11)
    story.map()
    for k in range(5):
        story.detector(11, z=0.5 + 0.2 * k)
        story.force(rake_id=11, n=60, spike=2.5 if k == 4 else 0.0)
        story.advance()
    story.jamming_stop(11, z=6.1, threshold=4.5)
    s = story.close()
    assert len(s.model_dump_json()) <= 2048
    det = next(it for it in s.items if it.kind == "detection")
    b = det.body
    assert b["rake_id"] == 11 and b["threshold"] == 4.5 and b["stop_z"] == 6.1
    assert len(b["f"]) >= 10 and max(v for v in b["f"] if v is not None) > 4.0       # the spike kept (bin max)
    assert b["z"][-1] == 6.1 and b["z_t"][-1] == 0.0 and len(b["z"]) == 6


def test_the_page_and_its_api_on_loopback():
    story = RoverStory(window_s=0.2)
    story.heartbeats()
    story.arm_fault(3)
    clock = [T0]
    hub = LiveHub(LiveModel(), clock=lambda: clock[0])
    acks = []
    web = GroundWeb(hub, 0, on_ack=acks.append).start()
    try:
        assert web.server.server_address[0] == "127.0.0.1"
        hub.update(lambda m: m.on_summary(story.close(), T0))
        page = urllib.request.urlopen(web.url, timeout=5).read().decode()
        assert "<canvas id=\"map\"" in page
        assert b"EventSource" in urllib.request.urlopen(web.url + "app.js", timeout=5).read()
        state = json.load(urllib.request.urlopen(web.url + "api/state", timeout=5))
        alarm = next(a for a in state["alarms"] if a["kind"] == "arm fault")
        req = urllib.request.Request(web.url + "api/ack", method="POST", headers={"Content-Type": "application/json"},
                                     data=json.dumps({"alarm_id": alarm["id"], "operator": "ana"}).encode())
        rec = json.load(urllib.request.urlopen(req, timeout=5))
        assert rec["operator"] == "ana" and acks == [rec]
        with urllib.request.urlopen(web.url + "api/events", timeout=5) as events:
            assert events.readline() == b"event: state\n"
            data = json.loads(events.readline()[len(b"data: "):])
            assert next(a for a in data["alarms"] if a["id"] == alarm["id"])["acked_by"] == "ana"
    finally:
        web.close()


def test_a_quiet_link_is_not_every_service_down():
    # window 2 s: a heartbeat is stale after 3 s, the link is out after 5 s without a summary
    story, model = RoverStory(window_s=2.0), LiveModel()
    story.heartbeats()
    _deliver(model, story, T0)
    model.tick(T0 + int(3.5 * NS))
    assert model.is_stale("rover/health/explorer", T0 + int(3.5 * NS))
    assert not model.link_down and not any(a.kind == "service down" for a in model.alarms)
    story.heartbeats(skip=("explorer",))
    _deliver(model, story, T0 + int(4.0 * NS))          # a summary came, without the explorer's heartbeat
    model.tick(T0 + int(4.1 * NS))
    assert [a.text for a in model.alarms if a.kind == "service down"] == ["no heartbeat of explorer for 3.0 s"]
