"""The logger as a real process behind a private loopback router: clean stop, SIGKILL + recover,
and `grains bag replay` to a subscriber. Every process is started and stopped here by PID."""
from __future__ import annotations

import signal
import sys
import threading

import pytest
from mcap.reader import make_reader

from shared import bag
from shared import topics as T
from shared.bus import ZenohBus
from shared.messages import WrenchSample
from shared.zenoh_config import client_config, endpoint
from tests.helpers import free_port, grains_cmd, wait_until
from tests.unit.logger_examples import record_all

pytestmark = pytest.mark.integration


def _sample(i: int) -> WrenchSample:
    return WrenchSample(fx=0.01 * i, fy=0.5, fz=2.0, tx=0, ty=0, tz=0, f_xy=0.5, sample_ns=16_000_000 * i,
                        sensor_seq=i, rake_id=1)


@pytest.fixture
def router(procs):
    port = free_port()
    procs.start(grains_cmd("router", "--port", str(port)))
    return endpoint(port)


def _start_logger(procs, ep, out, *extra):
    return procs.start([sys.executable, "-m", "services.logger.main", "--connect", ep, "--out", str(out), *extra])


def _bus(ep):
    return ZenohBus("test_logger", client_config(ep))


def test_clean_stop_records_everything_sent(procs, router, tmp_path):
    logger = _start_logger(procs, router, tmp_path / "out")
    with _bus(router) as bus:
        wait_until(lambda: bus.liveliness_get(T.liveliness_key("logger")), 20.0, what="logger alive")
        acked = []
        bus.subscribe("flow_ack", lambda m, _k: acked.append(m.last_seq), consumer="logger")
        pub = bus.publisher("wrench")
        n = 3000
        for i in range(1, n + 1):
            pub.put(_sample(i))
        wait_until(lambda: acked and acked[-1] == n, 20.0, what="logger ack of the last sample")
        assert procs.stop(logger) == 0            # SIGINT: drain and finish()
    [path] = sorted((tmp_path / "out").glob("grains_*_000.mcap"))
    tr = bag.wrench_trace(path)
    assert list(tr["seq"]) == list(range(1, n + 1))
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_sigkill_while_flowing_leaves_a_recoverable_file(procs, router, tmp_path):
    logger = _start_logger(procs, router, tmp_path / "out", "--flush-s", "0.1")
    with _bus(router) as bus:
        wait_until(lambda: bus.liveliness_get(T.liveliness_key("logger")), 20.0, what="logger alive")
        acked = [0]
        bus.subscribe("flow_ack", lambda m, _k: acked.__setitem__(0, m.last_seq), consumer="logger")
        pub = bus.publisher("wrench")
        stop = threading.Event()
        sent = [0]

        def flow():                                # keeps publishing until the kill
            while not stop.is_set() and sent[0] < 2_000_000:
                sent[0] += 1
                pub.put(_sample(sent[0]))
                if sent[0] % 50 == 0:
                    stop.wait(0.001)               # ~tens of kHz, leaves CPU to the logger
        t = threading.Thread(target=flow)
        t.start()
        try:
            wait_until(lambda: acked[0] >= 5000, 30.0, what="5000 samples logged")
            file = wait_until(lambda: sorted((tmp_path / "out").glob("*.mcap")), 5.0, what="file")[0]
            # let the time bound flush what was acked so far, then kill mid-stream
            size = file.stat().st_size
            wait_until(lambda: file.stat().st_size > size, 10.0, what="a chunk flushed to disk")
            acked_at_kill = acked[0]
            logger.send_signal(signal.SIGKILL)
            logger.wait(10)
        finally:
            stop.set()
            t.join(10)
    with pytest.raises(bag.BagError):
        bag.info(file)                             # unfinished: no summary
    out = tmp_path / "recovered.mcap"
    from services.tools.cli.main import main as grains
    assert grains(["bag", "recover", str(file), "--out", str(out)]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count > 0
    seqs = list(bag.wrench_trace(out)["seq"])
    print(f"sent {sent[0]}, acked at kill {acked_at_kill}, recovered {len(seqs)}")
    assert seqs == list(range(1, len(seqs) + 1))  # a gap-free prefix of the stream
    # "most": everything but the open chunk; here at least half of what the logger had acked
    assert len(seqs) >= acked_at_kill // 2 and len(seqs) >= 2500


def test_replay_republishes_unchanged_payloads_in_order(procs, router, tmp_path):
    rec, records = record_all(tmp_path / "run", per_topic=5, dt_ns=2_000_000)
    received = []
    done = threading.Event()
    with _bus(router) as bus:
        def on(key, payload):
            received.append((key, payload))
            if len(received) == len(records):
                done.set()
        for t in T.logged_topics():
            bus.subscribe_raw(t.pattern, on)
        rp = procs.start(grains_cmd("bag", "replay", str(rec.paths[0]), "--rate", "10", "--connect", router))
        assert rp.wait(30) == 0
        assert done.wait(10), f"received {len(received)} of {len(records)}; missing: {_missing(records, received)}"
    # byte-identical payloads, in order per key (zenoh may reorder across priorities, not within a key)
    assert _per_key(received) == _per_key(records)


def _missing(records, received) -> list[str]:
    """Which recorded messages never arrived, as key#index (index in that key's recorded order)."""
    got = _per_key(received)
    return [f"{key}#{i}" for key, payloads in _per_key(records).items()
            for i, p in enumerate(payloads) if p not in got.get(key, [])]


def _per_key(records):
    out = {}
    for key, payload in records:
        out.setdefault(key, []).append(payload)
    return out


def test_replay_key_filter(procs, router, tmp_path):
    rec, records = record_all(tmp_path / "run", per_topic=5, dt_ns=1_000_000)
    received = []
    with _bus(router) as bus:
        bus.subscribe_raw("**", lambda k, p: received.append((k, p)))
        rp = procs.start(grains_cmd("bag", "replay", str(rec.paths[0]), "--rate", "max", "--connect", router,
                                    "--keys", "wrench", "rover/health/*"))
        assert rp.wait(30) == 0
        wanted = [r for r in records if r[0] in (T.topic("wrench").key(), "rover/health/logger")]
        wait_until(lambda: len([r for r in received if r in wanted]) == len(wanted), 10.0, what="replayed keys")
    assert _per_key(received) == _per_key(wanted)     # nothing else replayed
