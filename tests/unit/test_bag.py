"""shared/bag.py and `grains bag` on files written by the logger core (no network)."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from shared import bag
from shared import topics as T
from services.tools.cli.main import main as grains
from services.jamming_detector.csvio import read_force_csv
from tests.unit.logger_examples import key_of, record_all

T0 = 1_700_000_000_000_000_000


@pytest.fixture
def recorded(tmp_path):
    rec, records = record_all(tmp_path / "run", per_topic=5, t0_ns=T0, dt_ns=1_000_000)
    return rec.paths[0], records


def test_info_counts_rates_duration_schemas(recorded):
    path, records = recorded
    bi = bag.info(path)
    assert bi.messages == len(records) and bi.compression == ["zstd"]
    assert bi.duration_s == pytest.approx((len(records) - 1) * 1e-3)
    wrench = next(c for c in bi.channels if c.key == T.topic("wrench").key())
    assert wrench.count == 5 and wrench.schema_name == "grains.WrenchSample" and wrench.message_encoding == "json"
    # wrench messages are every 16th record (16 logged topics, 5 each, topic after topic)
    assert wrench.rate_hz == pytest.approx(1000.0)
    assert {s.encoding for s in bi.schemas} == {"jsonschema"}
    assert "rover/ft/wrench" in bag.format_info(bi)
    json.dumps(bi.as_dict())


def test_iter_messages_filters_by_name_and_key_expression(recorded):
    path, _ = recorded
    hb = list(bag.iter_messages(path, ["heartbeat"]))
    assert len(hb) == 5 and all(k == key_of(T.topic("heartbeat")) for k, _t, _m in hb)
    assert len(list(bag.iter_messages(path, ["rover/health/*"]))) == 5
    sim_topics = [t for t in T.logged_topics() if t.segment == "sim"]
    assert len(list(bag.iter_messages(path, ["sim/**"]))) == 5 * len(sim_topics)
    assert list(bag.iter_messages(path, ["rover/nothing"])) == []
    times = [t for _k, t, _m in bag.iter_messages(path)]
    assert times == sorted(times)


def test_wrench_trace_arrays_and_rake_filter(recorded):
    path, _ = recorded
    tr = bag.wrench_trace(path)
    assert list(tr["seq"]) == [1, 2, 3, 4, 5]
    assert tr["t_s"][0] == 0.0 and tr["t_s"] == pytest.approx(np.arange(5) * 0.016)
    assert tr["f_xy"] == pytest.approx(np.hypot(tr["fx"], tr["fy"]))
    rake2 = bag.wrench_trace(path, rake_id=2)
    assert list(rake2["seq"]) == [2, 4] and rake2["t_s"][0] == 0.0
    assert len(bag.wrench_trace(path, rake_id=99)["t_s"]) == 0


def test_export_wrench_csv_is_readable_by_the_detector(recorded, tmp_path):
    path, _ = recorded
    out = tmp_path / "wrench.csv"
    assert grains(["bag", "export", str(path), "--key", "rover/ft/wrench", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 5
    assert list(rows[0])[:3] == ["t_s", "fx_N", "fy_N"]
    assert {"header_seq", "header_wall_ns", "header_schema_name", "log_time_ns", "rake_id"} <= set(rows[0])
    trace = read_force_csv(str(out))
    assert trace.t_s == pytest.approx(bag.wrench_trace(path)["t_s"])
    assert trace.f_xy == pytest.approx(bag.wrench_trace(path)["f_xy"])


def test_export_flattens_nested_lists_as_json(recorded, tmp_path):
    path, _ = recorded
    out = tmp_path / "map.csv"
    assert bag.export_csv(path, "map", out) == 5
    row = next(csv.DictReader(open(out)))
    assert json.loads(row["mean"]) == [0.0, 1.0, 2.0, 3.0]
    assert json.loads(row["outlines"]) == [[[0.0, 0.0], [0.1, 0.0], [0.1, 0.1]]]
    assert "t_s" not in row


def test_export_of_an_absent_key_is_a_cli_error(recorded, tmp_path, capsys):
    path, _ = recorded
    assert grains(["bag", "export", str(path), "--key", "rover/none", "--csv", str(tmp_path / "x.csv")]) == 2
    assert "no messages" in capsys.readouterr().err


def test_replay_keeps_payloads_and_scales_timing(recorded):
    path, records = recorded

    class FakeTime:
        t = 100.0

        def now(self):
            return self.t

        def sleep(self, dt):
            self.t += dt
    ft = FakeTime()
    sent, at = [], []

    def sink(key, payload):
        sent.append((key, payload))
        at.append(ft.t)
    assert bag.replay(path, sink, rate=4.0, sleep=ft.sleep, now=ft.now) == len(records)
    assert sent == records
    # recorded 1 ms apart, replayed at 4x: 0.25 ms apart
    assert np.diff(at) == pytest.approx(np.full(len(records) - 1, 0.25e-3))

    ft2 = FakeTime()
    slept = []
    bag.replay(path, lambda k, p: None, rate=math.inf, sleep=slept.append, now=ft2.now)
    assert slept == []
    only = []
    bag.replay(path, lambda k, p: only.append(k), rate=math.inf, topics=["wrench", "stop"])
    assert set(only) == {T.topic("wrench").key(), T.topic("stop").key()} and len(only) == 10


def test_key_parts():
    assert bag.key_parts(T.topic("heartbeat"), "rover/health/detector") == {"service": "detector"}
    assert bag.key_parts(T.topic("wrench"), "rover/ft/wrench") == {}
    with pytest.raises(bag.BagError):
        bag.key_parts(T.topic("heartbeat"), "rover/health/a/b")


@pytest.mark.parametrize("which", [0.2, 0.5, 0.99])
def test_recover_file_cut_inside_a_chunk_keeps_every_earlier_chunk(tmp_path, which):
    rec, records = record_all(tmp_path / "run", per_topic=40, chunk_bytes=2048, t0_ns=T0, dt_ns=1000)
    path = rec.paths[0]
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    cut_chunk = chunks[int(len(chunks) * which)]
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(path.read_bytes()[:cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2])
    with pytest.raises(bag.BagError, match="recover"):
        bag.info(broken)
    out = tmp_path / "fixed.mcap"
    rep = bag.recover(broken, out)
    expected = (cut_chunk.message_start_time - T0) // 1000      # records before the cut chunk
    assert rep.messages == expected and rep.stopped_by != "end of file"
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == rep.messages
        got = [(c.topic, m.data) for _s, c, m in reader.iter_messages(log_time_order=False)]
    assert got == records[:rep.messages]          # a prefix, nothing invented or reordered


def test_recover_of_a_good_file_keeps_everything(recorded, tmp_path, capsys):
    path, records = recorded
    out = tmp_path / "copy.mcap"
    assert grains(["bag", "recover", str(path), "--out", str(out)]) == 0
    assert f"recovered {len(records)} messages" in capsys.readouterr().out
    assert bag.info(out).messages == len(records)
    assert {s.name for s in bag.info(out).schemas} == {s.name for s in bag.info(path).schemas}


def test_info_cli_and_errors(recorded, tmp_path, capsys):
    path, records = recorded
    assert grains(["bag", "info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == len(records)
    assert grains(["bag", "info", str(tmp_path / "missing.mcap")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"hello")
    assert grains(["bag", "info", str(tmp_path / "junk.mcap")]) == 2
    assert "not a readable MCAP" in capsys.readouterr().err
