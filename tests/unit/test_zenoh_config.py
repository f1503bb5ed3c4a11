"""Every zenoh config the project ships or builds: multicast scouting off, loopback endpoints only."""
from pathlib import Path

import pytest

from shared import zenoh_config as zc

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "deploy" / "zenoh").glob("*.json5"))


def test_there_are_shipped_configs():
    names = {p.name for p in SHIPPED}
    assert {"rover_router.json5", "ground_router.json5", "rover_client.json5", "ground_client.json5"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_is_loopback_only(path):
    import json
    import zenoh

    cfg = zenoh.Config.from_file(str(path))   # zenoh's own parser
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    for key in ("listen/endpoints", "connect/endpoints"):
        for ep in json.loads(cfg.get_json(key)):
            assert ep.startswith("tcp/127.0.0.1:") or ep.startswith("unix-sock"), ep
    zc.load_config_file(path)


def _built_configs():
    yield zc.router_config(7447)
    yield zc.router_config(7448, dictionary_file="/tmp/x")
    yield zc.client_config()
    yield zc.client_config("tcp/127.0.0.1:9999", credentials=zc.Credentials("u", "p"))
    yield zc.with_connect(zc.client_config(), ["tcp/127.0.0.1:1234"])


@pytest.mark.parametrize("cfg", list(_built_configs()))
def test_built_configs_are_loopback_only_in_zenoh_too(cfg):
    import json
    z = zc.to_zenoh(cfg)
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    for key in ("listen/endpoints", "connect/endpoints"):
        for ep in json.loads(z.get_json(key)):
            assert ep.startswith("tcp/127.0.0.1:")


@pytest.mark.parametrize("bad", [
    {"mode": "client", "scouting": {"multicast": {"enabled": True}, "gossip": {"enabled": False}},
     "listen": {"endpoints": []}, "connect": {"endpoints": []}},
    {"mode": "router", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
     "listen": {"endpoints": ["tcp/0.0.0.0:7447"]}, "connect": {"endpoints": []}},
    {"mode": "client", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
     "listen": {"endpoints": []}, "connect": {"endpoints": ["tcp/10.0.0.5:7447"]}},
    {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
     "connect": {"endpoints": []}},
])
def test_non_loopback_configs_are_refused(bad):
    with pytest.raises(ValueError):
        zc.to_zenoh(bad)


def test_no_source_file_enables_multicast_or_udp_multicast():
    offenders = []
    for path in list((REPO / "services").rglob("*.py")) + list((REPO / "shared").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        if "udp_multicast" in text or "0.0.0.0" in text:
            offenders.append(str(path))
    assert not offenders, offenders
