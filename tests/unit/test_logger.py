"""The logger core and service shell without a network: MCAP layout, Foxglove-compatible schemas,
rotation, the time-bound chunk flush (crash loss), the bounded queue, flow acks."""
from __future__ import annotations

import math

import argparse
import errno
import json
import re
import shutil
import threading

import jsonschema
from mcap.reader import make_reader

from shared import bag
from shared import topics as T
from shared.bus import FakeNetwork
from shared.messages import WrenchSample
from services.logger.core import IngestQueue, McapRecorder, header_stamps
from services.logger.main import Logger
from tests.helpers import wait_until
from tests.unit.logger_examples import example, published_records, record_all


def test_every_logged_topic_has_an_example():
    for t in T.logged_topics():
        assert isinstance(example(t), t.type)


def test_round_trip_of_every_logged_type_with_valid_json_schemas(tmp_path):
    rec, records = record_all(tmp_path, per_topic=3)
    [path] = rec.paths
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(records)
        assert summary.chunk_indexes and all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)     # message indexes written
        # one schema per type, encoding jsonschema, a valid draft 2020-12 schema
        assert {s.name for s in summary.schemas.values()} == {t.type.SCHEMA for t in T.logged_topics()}
        validators = {}
        for sid, s in summary.schemas.items():
            assert s.encoding == "jsonschema"
            schema = json.loads(s.data)
            jsonschema.Draft202012Validator.check_schema(schema)
            # Foxglove: a top-level object schema; only internal $refs (#/$defs/...) are supported
            assert schema["type"] == "object"
            assert all(ref.startswith("#/$defs/") for ref in re.findall(r'"\$ref":\s*"([^"]*)"', s.data.decode()))
            validators[sid] = jsonschema.Draft202012Validator(schema)
        # one channel per key, json encoding, topic = the zenoh key
        assert {c.topic for c in summary.channels.values()} == {k for k, _ in records}
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        got = []
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            doc = json.loads(msg.data)
            validators[schema.id].validate(doc)          # what Foxglove would check
            assert msg.publish_time == doc["header"]["wall_ns"]
            assert msg.sequence == doc["header"]["seq"]
            assert channel.metadata["topic_name"] == T.topic_for_key(channel.topic).name
            got.append((channel.topic, msg.data))
    assert got == records                                # payloads unchanged, in order
    # and they decode back into the registry's models
    decoded = list(bag.iter_messages(path))
    assert [type(m) for _k, _t, m in decoded] == [T.topic_for_key(k).type for k, _ in records]


def test_rotation_by_size_names_and_keeps_every_message(tmp_path):
    rec, records = record_all(tmp_path, per_topic=60, rotate_bytes=20_000, chunk_bytes=4096)
    assert len(rec.paths) >= 3
    assert all(re.fullmatch(r"grains_20240101-000000_\d{3}\.mcap", p.name) for p in rec.paths)
    assert [p.name[-8:-5] for p in rec.paths] == [f"{i:03d}" for i in range(len(rec.paths))]
    counts = [bag.info(p).messages for p in rec.paths]
    assert sum(counts) == len(records) and all(counts)
    # every file stands alone: its channels and schemas are registered again
    for p in rec.paths:
        for _key, _t, _m in bag.iter_messages(p):
            pass


def test_rotation_by_duration(tmp_path):
    # records 1 ms apart (3 per logged topic), a new file every 10 ms
    rec, records = record_all(tmp_path, per_topic=3, rotate_s=0.010)
    assert len(rec.paths) == math.ceil(len(records) / 10)
    infos = [bag.info(p) for p in rec.paths]
    assert sum(i.messages for i in infos) == len(records)
    assert all(i.end_ns - i.start_ns < 10_000_000 for i in infos)


def test_time_bound_flush_leaves_salvageable_chunks_in_an_open_file(tmp_path):
    """A crash (file never finished) loses only what arrived since the last flush."""
    net = FakeNetwork()
    pub = net.bus("t").publisher("wrench")
    rec = McapRecorder(tmp_path / "run", chunk_bytes=1 << 20, flush_s=0.25, run_stamp="x")
    t0 = 1_000_000_000_000
    key = T.topic("wrench").key()
    for i in range(100):                     # 100 samples over 0.99 s: big chunks, so only time closes them
        pub.put(example(T.topic("wrench"), i))
        t = t0 + i * 10_000_000
        rec.write(key, net.log[-1][1], t)
        rec.tick(t)
    crashed = tmp_path / "crashed.mcap"
    shutil.copy(rec.current_path, crashed)   # what a SIGKILL would leave on disk
    rep = bag.recover(crashed, tmp_path / "recovered.mcap")
    # flushes at 0.25, 0.5, 0.75 s: messages up to t = 0.75 s are safe, at most 0.25 s lost
    assert rep.messages == 76
    with open(tmp_path / "recovered.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 76
    rec.finish()
    assert bag.info(rec.paths[0]).messages == 100


def test_header_stamps_fast_path_fallback_and_rejects():
    payload = example(T.topic("wrench")).model_copy()
    payload.header.wall_ns, payload.header.seq = 123, 7
    compact = payload.model_dump_json().encode()
    assert header_stamps(compact) == (123, 7)
    spaced = json.dumps(json.loads(compact), indent=2).encode()
    assert header_stamps(spaced) == (123, 7)
    assert header_stamps(b"not json") is None
    assert header_stamps(b'{"fx": 1}') is None


def test_recorder_counts_rejected_and_unknown(tmp_path):
    rec = McapRecorder(tmp_path, run_stamp="x")
    assert not rec.write(T.topic("wrench").key(), b"garbage", 1)
    assert not rec.write("rover/not/a/topic", b"{}", 1)
    assert rec.stats.rejected == 1 and rec.stats.unknown_key == 1 and rec.paths == []
    rec.finish()


def test_ingest_queue_counts_drops_and_high_water():
    q = IngestQueue(maxsize=3)
    assert all(q.offer("k", b"x", i) for i in range(3))
    assert not q.offer("k", b"x", 3) and not q.offer("k", b"x", 4)
    assert q.dropped == 2 and q.high_water == 3 and q.offered == 3


def _logger_args(out, **kw):
    base = dict(out=str(out), rotate_mb=0.0, rotate_s=0.0, chunk_kib=32.0, flush_s=0.25, queue=1000, foxglove_views=True,
                retry_s=5.0)
    return argparse.Namespace(**{**base, **kw})


def test_service_records_logged_keys_acks_wrench_and_finishes(tmp_path):
    net = FakeNetwork()
    bus = net.bus("logger")
    stop = threading.Event()
    svc = Logger(bus, stop, _logger_args(tmp_path / "out"))
    svc.setup()
    runner = threading.Thread(target=svc.run, name="logger-run")
    runner.start()
    try:
        records = published_records(per_topic=2)
        for key, payload in records:
            net.put(key, payload)
        net.put(T.topic("link_ack_rover").key(), b"{}")        # not logged: not recorded
        wrench = [m for m in net.messages("wrench")]
        last_seq = wrench[-1].sensor_seq             # the sim's flow gate counts sensor samples
        assert last_seq != wrench[-1].header.seq
        wait_until(lambda: any(a.last_seq == last_seq for a in net.messages("flow_ack")), 5.0, what="flow ack")
    finally:
        stop.set()
        runner.join(5.0)
        svc.close()
    ack = net.messages("flow_ack")[-1]
    assert (ack.consumer, ack.stream, ack.last_seq) == ("logger", "wrench", last_seq)
    assert svc.counters["written"] == len(records) and svc.counters["dropped"] == 0
    [path] = svc.recorder.paths
    assert bag.info(path).messages == len(records) + svc.recorder.stats.derived    # + the /foxglove/* views


def test_service_reports_drops_when_its_queue_is_full(tmp_path):
    net = FakeNetwork()
    svc = Logger(net.bus("logger"), threading.Event(), _logger_args(tmp_path, queue=5))
    svc.setup()                       # no writer loop running: the queue fills up
    pub = net.bus("sim").publisher("wrench")
    for i in range(8):
        pub.put(WrenchSample(fx=1, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=1, sample_ns=i, sensor_seq=i))
    svc.close()                       # drains what was queued, finishes the file
    assert svc.counters["dropped"] == 3 and svc.counters["queue_high_water"] == 5
    assert svc.counters["written"] == 5
    hb = svc.heartbeat()
    assert hb.counters["dropped"] == 3


def test_writer_loop_flushes_on_time_without_new_messages(tmp_path):
    """The time bound holds even when the stream stops: an idle writer still closes the chunk."""
    net = FakeNetwork()
    stop = threading.Event()
    svc = Logger(net.bus("logger"), stop, _logger_args(tmp_path, chunk_kib=1024.0, flush_s=0.05))
    svc.setup()
    runner = threading.Thread(target=svc.run)
    runner.start()
    try:
        net.bus("sim").publisher("wrench").put(example(T.topic("wrench")))
        wait_until(lambda: svc.recorder.current_path is not None, 5.0, what="file opened")

        def salvaged() -> int:
            shutil.copy(svc.recorder.current_path, tmp_path / "copy.mcap")
            return bag.recover(tmp_path / "copy.mcap", tmp_path / "copy_rec.mcap").messages
        wait_until(lambda: salvaged() == 1, 5.0, what="chunk flushed by time")
    finally:
        stop.set()
        runner.join(5.0)
        svc.close()


class _SmallDisk:
    """A file that refuses to grow past `limit` bytes, as on a full disk (or under RLIMIT_FSIZE)."""

    def __init__(self, path, limit):
        self._f, self._limit = open(path, "wb"), limit

    def write(self, data):
        if self._f.tell() + len(data) > self._limit:
            raise OSError(errno.EFBIG, "File too large")
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_a_full_disk_is_reported_the_file_stays_readable_and_acks_go_on(tmp_path, monkeypatch):
    import shared.mcap_writer as mw
    monkeypatch.setattr(mw, "open", lambda path, mode: _SmallDisk(path, 6000), raising=False)
    net = FakeNetwork()
    stop = threading.Event()
    svc = Logger(net.bus("logger"), stop, _logger_args(tmp_path, chunk_kib=1.0, flush_s=0.01, retry_s=1e6))
    svc.setup()
    runner = threading.Thread(target=svc.run)
    runner.start()
    pub = net.bus("ft_reader").publisher("wrench")
    try:
        for i in range(1, 401):
            pub.put(WrenchSample(fx=i, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=i, sample_ns=i, sensor_seq=i))
        wait_until(lambda: svc.counters.get("write_errors", 0) >= 1, 5.0, what="the write error")
        wait_until(lambda: any(a.last_seq == 400 for a in net.messages("flow_ack")), 5.0,
                   what="acks up to the last sample despite the full disk")
    finally:
        stop.set()
        runner.join(5.0)
        svc.close()
    hb = svc.heartbeat()
    assert not hb.ready and "File too large" in hb.detail
    assert hb.counters["dropped_disk_full"] > 0
    assert svc.counters["written"] + hb.counters["dropped_disk_full"] >= 400
    [path] = svc.recorder.paths
    assert bag.recover(path, tmp_path / "rec.mcap").messages > 0      # what reached the disk is readable


def test_ingest_queue_hands_records_over_in_order_and_keeps_them_when_a_write_fails():
    """Batched hand-off (one wake-up per wake_batch records): every record comes out once and in
    order, and a write that raises leaves the records after it queued, first in line."""
    class Flaky:
        def __init__(self):
            self.got, self.fail_at = [], 5

        def write(self, key, payload, t):
            if len(self.got) == self.fail_at:
                self.fail_at = None
                raise OSError("disk")
            self.got.append(t)

        def tick(self, _now):
            pass

    q = IngestQueue(maxsize=100, wake_batch=8)
    for i in range(12):
        q.offer("k", b"x", i)
    rec = Flaky()
    try:
        q.drain_into(rec, timeout_s=0.0)
    except OSError:
        pass
    assert rec.got == [0, 1, 2, 3, 4] and q.depth() == 6      # record 5 failed, 6..11 kept
    assert q.drain_into(rec, timeout_s=0.0) == 6 and rec.got == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]
    assert q.drain_into(rec, timeout_s=0.0) == 0
