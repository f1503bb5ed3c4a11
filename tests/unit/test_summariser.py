"""Summariser: priorities under the byte budget, superseded state, force statistics, the map
digest, and the service wiring on a FakeNetwork (subscribes to what the registry marks summarised,
publishes on downlink, re-offers until the link's intake ack)."""
import argparse
import threading

import numpy as np

from shared import topics as T
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.messages import (DownlinkSummary, Header, Heartbeat, JammingAlarm, LinkAck, MapSummary, RakeOutcome,
                             RakeResult, StopCommand, WrenchSample)
from services.ground_station.core import ascii_map
from services.summariser.core import Summariser, quantise_map
from services.summariser.main import SummariserService

NS = 1_000_000_000


def _wrench(f, seq):
    return WrenchSample(fx=f, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=f, sample_ns=seq, sensor_seq=seq, rake_id=3)


def _alarm(i):
    return JammingAlarm(rake_id=i, x=0.1, y=0.2, z_score=5.0, score=4.0, threshold=3.0, f_xy=5.0, mu=1.0, sigma=0.5,
                        trigger_seq=i, sample_ns=i)


def _map(n=40):
    rng = np.random.default_rng(0)
    return MapSummary(x0=0, y0=0, dx=0.01, nx=n, ny=n, mean=list(rng.uniform(0, 7, n * n)),
                      var=list(rng.uniform(0, 1, n * n)), slides_done=3, slides_budget=10, observations=200)


def test_force_stats_mean_max_sd():
    s = Summariser(4096)
    forces = [1.0, 2.0, 3.0, 6.0]
    for i, f in enumerate(forces):
        s.on_message("wrench", _wrench(f, i))
    out = s.close_window(10 * NS)
    (fs,) = [it for it in out.items if it.kind == "force_stats"]
    assert fs.body["n"] == 4 and fs.body["mean"] == 3.0 and fs.body["max"] == 6.0
    assert abs(fs.body["sd"] - float(np.std(forces))) < 1e-3


def test_alarms_first_and_budget_respected():
    s = Summariser(1024)
    for i in range(3):
        s.on_message("heartbeat", Heartbeat(service=f"svc{i}", pid=1, uptime_s=1.0))
    for i in range(40):
        s.on_message("alarm", _alarm(i))
    s.on_message("stop", StopCommand(reason="jamming", rake_id=1))
    out = s.close_window(10 * NS)
    # as published (a real header) and as re-stamped by the link (its epoch): still within budget
    header = Header(schema_name=out.SCHEMA, schema_version=out.VERSION, stamp_ns=2**62, wall_ns=2**62,
                    seq=123456, source="summariser")
    stamped = out.model_copy(update={"link_epoch": "abcdef01", "header": header, "summary_seq": 10**6})
    assert len(stamped.model_dump_json()) <= 1024
    kinds = [it.kind for it in out.items]
    assert kinds and set(kinds) <= {"alarm", "stop"}        # health did not fit: alarms come first
    # 3 health, 40 alarms, the stop and the detection trace of its rake (priority 1)
    assert out.dropped_items == 45 - len(out.items)


def test_state_items_superseded_by_the_newest():
    s = Summariser(4096)
    for up in (1.0, 2.0, 3.0):
        s.on_message("heartbeat", Heartbeat(service="detector", pid=1, uptime_s=up))
    s.on_message("map", _map(8))
    s.on_message("map", _map(8).model_copy(update={"slides_done": 4}))
    out = s.close_window(10 * NS)
    health = [it for it in out.items if it.kind == "health"]
    maps = [it for it in out.items if it.kind == "map"]
    assert len(health) == 1 and health[0].body["uptime_s"] == 3.0
    assert len(maps) == 1 and maps[0].body["slides_done"] == 4
    assert s.superseded == 3 and out.dropped_items == 0


def test_fail_safe_results_become_faults():
    s = Summariser(4096)
    s.on_message("rake_result", RakeResult(rake_id=1, outcome=RakeOutcome.STALE_FORCE))
    s.on_message("rake_result", RakeResult(rake_id=2, outcome=RakeOutcome.REACHED_GOAL))
    out = s.close_window(NS)
    assert [(it.kind, it.priority) for it in out.items] == [("fault", 0), ("rake_result", 1)]


def test_big_map_is_downsampled_to_fit_and_readable_on_the_ground():
    body = quantise_map(_map(64), 2048)
    assert body["nx"] < 64 and len(body["mean_q"]) == body["nx"] * body["ny"]
    rows = ascii_map(body)
    assert len(rows) == body["ny"] and all(len(r) == body["nx"] for r in rows)


def test_service_on_fake_network_publishes_and_reoffers_until_intake_ack():
    net = FakeNetwork()
    clock = ManualClock(0)
    bus = net.bus("summariser", clock)
    args = argparse.Namespace(budget_bytes=2048, window_s=10.0, reoffer_s=2.0)
    svc = SummariserService(bus, threading.Event(), args)
    svc.setup()
    rover = net.bus("detector", clock)
    summarised = {t.name for t in T.summarised_topics()}
    assert {"alarm", "wrench", "map", "heartbeat"} <= summarised
    rover.publisher("alarm").put(_alarm(1))
    wrench = rover.publisher("wrench")
    for i in range(10):
        wrench.put(_wrench(1.0 + i, i))
    clock.tick(10.0)
    svc.tick(clock.now_ns())
    sent = net.messages("downlink")
    assert len(sent) == 1 and sent[0].items[0].kind == "alarm"
    assert len(sent[0].model_dump_json()) <= 2048
    clock.tick(2.0)
    svc.tick(clock.now_ns())                      # no intake ack yet: offered again, byte for byte
    raw = [p for k, p in net.log if T.topic("downlink").matches(k)]
    assert len(raw) == 2 and raw[0] == raw[1]
    net.bus("space_link", clock).publisher("downlink_intake_ack").put(LinkAck(summary_seq=1, link_epoch="e"))
    clock.tick(2.0)
    svc.tick(clock.now_ns())
    assert len([k for k, _p in net.log if T.topic("downlink").matches(k)]) == 2
    assert isinstance(sent[0], DownlinkSummary)


def test_summaries_to_archive_to_html_report(tmp_path):
    """Summariser digests -> the ground's MCAP archive (logger recorder core) -> `grains ground --report`."""
    from services.ground_station.report import load_archive, write_report
    from services.logger.core import McapRecorder

    s = Summariser(4096)
    rec = McapRecorder(tmp_path / "ground", topics=[T.topic("ground_summary")])
    key = T.topic("ground_summary").key()
    for w in range(1, 6):
        for i in range(20):
            s.on_message("wrench", _wrench(1.0 + w + 0.1 * i, i))
        s.on_message("heartbeat", Heartbeat(service="detector", pid=1, uptime_s=w * 10.0))
        if w == 3:
            s.on_message("alarm", _alarm(w))
            s.on_message("map", _map(16))
        out = s.close_window(w * 10 * NS)
        out.header = Header(schema_name=out.SCHEMA, schema_version=out.VERSION, stamp_ns=w * 10 * NS,
                            wall_ns=w, seq=w, source="summariser")
        out.link_epoch = "feedbeef"
        rec.write(key, out.model_dump_json().encode(), w)
        if w == 2:
            rec.write(key, out.model_dump_json().encode(), w)     # a copy archived twice: shown once
    rec.finish()
    assert [x.summary_seq for x in load_archive(tmp_path / "ground")] == [1, 2, 3, 4, 5]
    out_html = tmp_path / "report.html"
    assert write_report(tmp_path / "ground", out_html) == 5
    text = out_html.read_text()
    assert text.count("data:image/png;base64,") == 2           # map + force statistics
    assert "alarm" in text and "detector" in text and "<script" not in text
