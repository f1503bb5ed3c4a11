"""The contract: every message shares the envelope, the registry is complete and consistent."""
import re
from pathlib import Path

import pytest

from shared import messages as m
from shared import topics as T
from shared.bus import FakeNetwork

REPO = Path(__file__).resolve().parents[2]


def test_every_message_has_schema_and_envelope():
    names = set()
    for cls in m.ALL_MESSAGES:
        assert issubclass(cls, m.Message)
        assert cls.SCHEMA.startswith("grains.") and cls.SCHEMA not in names
        names.add(cls.SCHEMA)
        assert "header" in cls.model_fields
        schema = cls.model_json_schema()
        assert schema["type"] == "object"


def test_every_topic_type_is_a_registered_message():
    for t in T.TOPICS.values():
        assert t.type in m.ALL_MESSAGES, t.name
        assert t.segment in ("rover", "ground", "sim"), t.key_template


def test_keys_are_unique_and_patterns_match_instances():
    keys = [t.key_template for t in T.TOPICS.values()]
    assert len(keys) == len(set(keys))
    hb = T.topic("heartbeat")
    assert hb.matches(hb.key(service="ft_reader"))
    assert T.topic_for_key("rover/health/arm_driver") is hb
    assert T.topic_for_key("rover/ft/wrench") is T.topic("wrench")
    assert T.topic_for_key("nowhere/at/all") is None


def test_critical_keys_never_drop():
    for name in ("stop", "rake_cmd", "rake_result", "alarm", "wrench", "downlink"):
        assert T.topic(name).qos.congestion == "block", name
    assert T.topic("stop").qos.express and T.topic("stop").qos.priority == "real_time"


def test_key_matching():
    assert T.key_matches("rover/**", "rover/a/b")
    assert T.key_matches("rover/*/b", "rover/a/b")
    assert not T.key_matches("rover/*", "rover/a/b")
    assert T.key_matches("**", "sim/truth/probe")


def test_no_key_string_written_outside_the_registry():
    """Every key literal lives in shared/topics.py; code elsewhere uses topic names."""
    key_literal = re.compile(r"""["'](rover|ground|sim)/[A-Za-z_{}*]+(/[A-Za-z_{}*]+)*["']""")
    offenders = []
    for path in list((REPO / "services").rglob("*.py")) + list((REPO / "shared").rglob("*.py")):
        if path.name == "topics.py" and path.parent.name == "shared":
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if key_literal.search(line) and not line.lstrip().startswith("#"):
                offenders.append(f"{path.relative_to(REPO)}:{i}: {line.strip()}")
    assert not offenders, "key strings outside shared/topics.py:\n" + "\n".join(offenders)


def test_wrong_schema_and_malformed_payloads_are_rejected_and_counted():
    net = FakeNetwork()
    pub_bus, sub_bus = net.bus("pub"), net.bus("sub")
    got = []
    sub_bus.subscribe("stop", lambda msg, key: got.append(msg))
    pub_bus.publisher("stop").put(m.StopCommand(reason="test"))
    net.put(T.topic("stop").key(), b"not json")
    net.put(T.topic("stop").key(), m.RakeCommand(rake_id=1, start=(0, 0), goal=(1, 0)).model_dump_json().encode())
    # a payload claiming another schema version
    bad = m.StopCommand(reason="x")
    bad.header = m.Header(schema_name=bad.SCHEMA, schema_version=99, source="evil", seq=1)
    net.put(T.topic("stop").key(), bad.model_dump_json().encode())
    pub_bus.publisher("stop").put(m.StopCommand(reason="after"))
    assert [g.reason for g in got] == ["test", "after"]
    assert sub_bus.stats.rejected["stop"] == 3


def test_publisher_stamps_the_envelope():
    net = FakeNetwork()
    bus = net.bus("ft_reader")
    pub = bus.publisher("wrench")
    for i in range(3):
        pub.put(m.WrenchSample(fx=1, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=1, sample_ns=i, sensor_seq=i))
    msgs = net.messages("wrench")
    assert [x.header.seq for x in msgs] == [1, 2, 3]
    assert all(x.header.source == "ft_reader" and x.header.schema_name == "grains.WrenchSample" for x in msgs)
    with pytest.raises(TypeError):
        pub.put(m.StopCommand(reason="wrong type"))


def test_a_failing_callback_does_not_stop_delivery():
    net = FakeNetwork()
    bus = net.bus("sub")
    seen = []

    def cb(msg, key):
        seen.append(msg.reason)
        if msg.reason == "boom":
            raise RuntimeError("bug")
    bus.subscribe("stop", cb)
    pub = net.bus("pub").publisher("stop")
    pub.put(m.StopCommand(reason="boom"))
    pub.put(m.StopCommand(reason="fine"))
    assert seen == ["boom", "fine"] and bus.stats.callback_errors == 1
