"""The logger's Foxglove views (services/logger/foxglove.py): a bag written by the logger's recorder is
read back with the mcap reader and every foxglove.* channel validates against its stored schema."""
import base64
import json
import struct
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

from shared import bag
from shared import topics as T
from shared.messages import Header, MapSummary, ProbeState, SceneTruth
from services.logger import foxglove
from services.logger.core import McapRecorder

REPO = Path(__file__).resolve().parents[2]
NS = 1_000_000_000


def _payload(msg, stamp_ns, seq) -> bytes:
    msg.header = Header(schema_name=msg.SCHEMA, schema_version=msg.VERSION, stamp_ns=stamp_ns,
                        wall_ns=1_800_000_000 * NS + stamp_ns, seq=seq, source="test")
    return msg.model_dump_json().encode()


def _write_bag(out: Path) -> Path:
    rec = McapRecorder(out, views=foxglove.FoxgloveView())     # as the logger service writes
    scene = SceneTruth(scene="four_cylinders_sand", material="sand", planet="earth", objects=[
        {"type": "cylinder", "name": "c1", "x": 0.3, "y": 0.2, "radius": 0.02, "top_depth_m": 0.01},
        {"type": "box", "name": "b1", "x": 0.2, "y": 0.3, "width": 0.05, "length": 0.1, "yaw_deg": 30, "top_depth_m": 0.0},
        {"type": "prism", "name": "p1", "vertices": [[0.1, 0.1], [0.15, 0.1], [0.12, 0.15]], "top_depth_m": 0.02}])
    rec.write(T.topic("scene").key(), _payload(scene, NS, 1), NS)
    for i in range(50):                       # 0.5 s of probe state at 100 Hz
        t = 2 * NS + i * NS // 100
        rec.write(T.topic("probe_state").key(), _payload(ProbeState(x=0.1 + i * 1e-3, y=0.2, z=-0.04), t, i + 1), t)
    nx, ny = 4, 3
    m = MapSummary(x0=0.0, y0=0.1, dx=0.05, nx=nx, ny=ny, mean=[i / 12 for i in range(12)], var=[0.5] * 12,
                   slides_done=2, slides_budget=20, observations=30, outlines=[[(0.05, 0.15), (0.1, 0.15), (0.1, 0.2)]])
    rec.write(T.topic("map").key(), _payload(m, 3 * NS, 1), 3 * NS)
    rec.finish()
    return rec.paths[0]


def test_every_foxglove_channel_validates_against_its_schema(tmp_path):
    path = _write_bag(tmp_path)
    seen: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if not schema.name.startswith("foxglove."):
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            body = json.loads(message.data)
            jsonschema.validate(body, json.loads(schema.data))
            seen.setdefault(f"{channel.topic} {schema.name}", []).append(body)
    assert set(seen) == {"/foxglove/map foxglove.Grid", "/foxglove/map_outlines foxglove.SceneUpdate",
                         "/foxglove/objects foxglove.SceneUpdate", "/foxglove/probe foxglove.PoseInFrame"}
    assert len(seen["/foxglove/probe foxglove.PoseInFrame"]) == 10          # 100 Hz decimated to 20 Hz
    grid = seen["/foxglove/map foxglove.Grid"][0]
    cells = struct.unpack(f"<{4 * 3 * 2}f", base64.b64decode(grid["data"]))
    assert grid["column_count"] == 4 and grid["row_stride"] == 32 and abs(cells[2 * 5] - 5 / 12) < 1e-6
    objects = seen["/foxglove/objects foxglove.SceneUpdate"][0]["entities"]
    assert [len(e["cylinders"]) + len(e["cubes"]) + len(e["lines"]) for e in objects] == [1, 1, 1]


def test_the_registry_readers_ignore_the_views(tmp_path):
    path = _write_bag(tmp_path)
    keys = {k for k, _t, _m in bag.iter_messages(path)}
    assert keys == {T.topic("scene").key(), T.topic("probe_state").key(), T.topic("map").key()}


def test_the_shipped_layout_opens_the_panels_on_channels_the_bag_has():
    layout = json.loads((REPO / "deploy" / "foxglove" / "grains_layout.json").read_text())
    text = json.dumps(layout)
    keys = [T.topic(n).key() for n in ("wrench", "detector_status", "alarm", "probe_state")]
    for topic in keys + ["/foxglove/map", "/foxglove/probe", "/foxglove/objects", "/foxglove/map_outlines"]:
        assert topic in text, topic
    panels = layout["configById"]
    assert {p.split("!")[0] for p in panels} == {"Plot", "3D"}
    assert set(json.dumps(layout["layout"]).split('"')) >= set(panels)     # every panel is placed
