"""The only place Zenoh configurations are built or loaded.

Every config this project writes or builds listens and connects only on loopback
(`tcp/127.0.0.1:PORT` or `unix-sock/...`) and disables multicast and gossip scouting, so no
process ever sends a packet off this machine. `assert_loopback_only` checks a config and is
called on every config before a session opens, and by the tests on every shipped file.

Topology: one router per segment (rover, ground) and clients around it (client mode is the simple
topology: peers meeting through a router with gossip off would receive nothing). The router may run
in a Python process (`grains router`) or be a stock zenohd given the same JSON5 file.

Authentication: Zenoh user/password. A router given a `dictionary_file` admits only sessions that
present a user/password listed there; clients present theirs from a credentials file outside the
repo (the sim profile falls back to a development default, see shared/credentials.py).
"""
from __future__ import annotations

import copy
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

# The port layout, one home: rover router P, ground router P + 1, the sim's CAN hub P + 13.
DEFAULT_ROVER_PORT = 7447
GROUND_PORT_OFFSET = 1
SIM_CAN_PORT_OFFSET = 13
DEFAULT_GROUND_PORT = DEFAULT_ROVER_PORT + GROUND_PORT_OFFSET

# Zenoh's own threads (ZENOH_RUNTIME, RON; read once, when a process first opens a session): the
# receive, accept and network tasks run on the application runtime's one worker instead of four
# more threads, so a message wakes one thread, not a chain of them (figures: docs/graph.md). The
# transmit runtime stays apart: a blocking put from a callback must not wait on the thread that
# would flush it. A ZENOH_RUNTIME already set wins.
ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"

_LOOPBACK_ENDPOINT = re.compile(r"^(tcp|tls|quic)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):\d+(#.*)?$|^unix-sock(stream)?/.+")

# Fast reconnect after a router restart (~10 ms instead of ~3 s with the defaults).
_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def _base(mode: str) -> dict:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": []},
        "connect": {"endpoints": []},
    }


def router_config(port: int = DEFAULT_ROVER_PORT, *, connect: list[str] | None = None,
                  dictionary_file: str | Path | None = None, access_control: dict | None = None) -> dict:
    """A router listening on loopback `port`; with `dictionary_file`, only listed users get in;
    with `access_control` (shared/acl.py), each user may do only what its role may."""
    cfg = _base("router")
    cfg["listen"]["endpoints"] = [endpoint(port)]
    cfg["connect"]["endpoints"] = list(connect or [])
    if dictionary_file is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}
    if access_control is not None:
        cfg["access_control"] = access_control
    assert_loopback_only(cfg)
    return cfg


def client_config(connect: str | list[str] = endpoint(DEFAULT_ROVER_PORT), *,
                  credentials: Credentials | None = None) -> dict:
    """A client session connecting to a loopback router; never listens."""
    cfg = _base("client")
    cfg["connect"]["endpoints"] = [connect] if isinstance(connect, str) else list(connect)
    cfg["connect"]["retry"] = dict(_RETRY)
    if credentials is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": credentials.user, "password": credentials.password}}}
    assert_loopback_only(cfg)
    return cfg


def assert_loopback_only(cfg: dict) -> None:
    """Raise ValueError unless multicast scouting is off and every endpoint is loopback."""
    scouting = cfg.get("scouting", {})
    if scouting.get("multicast", {}).get("enabled", True) is not False:
        raise ValueError("zenoh config must disable multicast scouting (scouting/multicast/enabled: false)")
    if scouting.get("gossip", {}).get("enabled", True) is not False:
        raise ValueError("zenoh config must disable gossip scouting")
    listen = cfg.get("listen", {}).get("endpoints")
    if listen is None:
        # Zenoh's default would listen on every interface (tcp/[::]:7447).
        raise ValueError("zenoh config must set listen/endpoints explicitly")
    connect = cfg.get("connect", {}).get("endpoints", [])
    for ep in _flatten_endpoints(listen) + _flatten_endpoints(connect):
        if not _LOOPBACK_ENDPOINT.match(ep):
            raise ValueError(f"zenoh endpoint {ep!r} is not loopback")


def _flatten_endpoints(value) -> list[str]:
    # Zenoh accepts either a list or a per-mode dict {"router": [...], "peer": [...]}.
    if isinstance(value, dict):
        return [ep for eps in value.values() for ep in eps]
    return list(value)


def load_config_file(path: str | Path) -> dict:
    """Load a shipped JSON5 config through zenoh's own parser and return it as a dict."""
    import zenoh

    zc = zenoh.Config.from_file(str(path))
    cfg = {key: json.loads(zc.get_json(key)) for key in ("mode", "scouting", "listen", "connect")}
    acl = json.loads(zc.get_json("access_control"))
    if acl.get("enabled"):
        cfg["access_control"] = acl
    assert_loopback_only(cfg)
    return cfg


def to_zenoh(cfg: dict):
    """A zenoh.Config from a dict built here (checked again, so nothing unchecked opens)."""
    import zenoh

    assert_loopback_only(cfg)
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)    # before the first session starts zenoh's runtimes
    return zenoh.Config.from_json5(json.dumps(cfg))


def with_connect(cfg: dict, endpoints: list[str]) -> dict:
    out = copy.deepcopy(cfg)
    out["connect"]["endpoints"] = list(endpoints)
    assert_loopback_only(out)
    return out
