"""`grains foxglove`'s bridge (services/tools/cli/cmd_foxglove.py) into a foxglove-sdk context, read back
through the SDK's own MCAP sink: the raw keys and the views, named as in the logger's bags."""
import json

import jsonschema
import pytest
from mcap.reader import make_reader

from shared import topics as T
from shared.messages import Header, MapSummary, ProbeState, WrenchSample

foxglove = pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (the `foxglove` extra)")


def _payload(msg, stamp_ns, seq=1) -> bytes:
    msg.header = Header(schema_name=msg.SCHEMA, schema_version=msg.VERSION, stamp_ns=stamp_ns, wall_ns=stamp_ns,
                        seq=seq, source="test")
    return msg.model_dump_json().encode()


def test_the_bridge_forwards_raw_keys_and_foxglove_views(tmp_path):
    from services.tools.cli.cmd_foxglove import FoxgloveBridge

    ctx = foxglove.Context()
    path = tmp_path / "live.mcap"
    writer = foxglove.open_mcap(str(path), context=ctx)
    bridge = FoxgloveBridge(ctx)
    bridge.on_record(T.topic("wrench").key(), _payload(WrenchSample(fx=1, fy=0, fz=0, tx=0, ty=0, tz=0, f_xy=1,
                                                                    sample_ns=1, sensor_seq=1), 10**9), 10**9)
    bridge.on_record(T.topic("probe_state").key(), _payload(ProbeState(x=0.1, y=0.2, z=-0.04), 10**9), 10**9)
    bridge.on_record(T.topic("map").key(), _payload(MapSummary(x0=0, y0=0, dx=0.1, nx=2, ny=2, mean=[0, 1, 2, 3],
                                                               var=[1] * 4, slides_done=1, slides_budget=5,
                                                               observations=4), 2 * 10**9), 2 * 10**9)
    bridge.on_record("rover/not/a/key", b"{}")
    writer.close()
    seen = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            seen[channel.topic] = schema.name
            if schema.name.startswith("foxglove."):
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
    assert seen == {"rover/ft/wrench": "grains.WrenchSample", "rover/arm/state": "grains.ProbeState",
                    "rover/explorer/map": "grains.MapSummary", "/foxglove/probe": "foxglove.PoseInFrame",
                    "/foxglove/map": "foxglove.Grid", "/foxglove/map_outlines": "foxglove.SceneUpdate"}
    assert bridge.forwarded == 3
