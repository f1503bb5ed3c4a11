"""Zenoh's thread layout (shared/zenoh_config.py ZENOH_RUNTIME): a project process opening a session
runs zenoh's receive, accept and network tasks on the application runtime's one worker, and a
ZENOH_RUNTIME the user set is left alone. Each case is a fresh process (zenoh reads the variable once,
when its runtimes start): a router and a client on loopback, a message through them, then the
process lists its threads' names (tokio names them after their runtime: rx-0, app-0, ...)."""
import json
import subprocess
import sys

import pytest

from tests.helpers import REPO, free_port, grains_env

pytestmark = pytest.mark.integration

_PROBE = r"""
import json, os, sys, threading
from shared.bus import open_session
from shared.zenoh_config import client_config, endpoint, router_config
port = int(sys.argv[1])
router = open_session(router_config(port), retry_s=0)
client = open_session(client_config(endpoint(port)))
got = threading.Event()
sub = router.declare_subscriber("grains/test/runtime", lambda s: got.set())
pub = client.declare_publisher("grains/test/runtime")
for _ in range(200):                        # bounded: until the subscription has reached the client
    pub.put(b"x")
    if got.wait(0.05):
        break
names = sorted({open(f"/proc/self/task/{t}/comm").read().strip().split("-")[0]
                for t in os.listdir("/proc/self/task")})
print(json.dumps({"delivered": got.is_set(), "runtimes": names, "env": os.environ.get("ZENOH_RUNTIME")}))
client.close()
router.close()
"""


def _probe(**env) -> dict:
    e = grains_env(**env)
    if "ZENOH_RUNTIME" not in env:
        e.pop("ZENOH_RUNTIME", None)
    out = subprocess.run([sys.executable, "-c", _PROBE, str(free_port())], cwd=str(REPO), env=e,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_session_runs_receive_accept_and_network_on_the_app_runtime():
    r = _probe()
    assert r["delivered"], r
    assert "app" in r["runtimes"] and not {"rx", "acc", "net"} & set(r["runtimes"]), r


def test_a_zenoh_runtime_set_by_the_user_wins():
    r = _probe(ZENOH_RUNTIME="()")       # zenoh's defaults: a runtime (and its threads) each
    assert r["delivered"] and r["env"] == "()", r
    assert {"rx", "acc", "net"} <= set(r["runtimes"]), r
