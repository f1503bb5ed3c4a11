"""Who may speak: a router given a usrpwd dictionary refuses sessions without (or with wrong)
credentials, admits the listed user; a service without credentials cannot join; the downlink works
end to end through authenticated routers. Verified against eclipse-zenoh 1.10 (shared/credentials.py)."""
import subprocess

import pytest

from shared import credentials
from shared.bus import ZenohBus
from shared.messages import DownlinkSummary, StopCommand
from shared.zenoh_config import Credentials, client_config, endpoint
from services.tools.harness.link_rig import LinkRig, grains_cmd, spawn, stop
from tests.helpers import free_port, free_port_pair, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture
def auth_router(tmp_path):
    creds_file = credentials.create_dev_default(tmp_path)
    port = free_port()
    router = spawn(grains_cmd("router", "--port", str(port), "--dictionary-file", str(creds_file)),
                   tmp_path / "router.log")
    try:
        ok = credentials.load(creds_file)
        bus = wait_until(lambda: _try_open(port, ok, retry_s=0.5), 20, interval_s=0.1, what="router up")
        yield port, creds_file, bus
        bus.close()
    finally:
        stop(router)


def _try_open(port, creds, retry_s=1.0):
    try:
        return ZenohBus("auth-test", client_config(endpoint(port), credentials=creds), retry_s=retry_s)
    except ConnectionError:
        return None


def test_unauthenticated_and_wrong_password_sessions_are_refused(auth_router):
    port, creds_file, admitted = auth_router
    assert _try_open(port, None) is None
    assert _try_open(port, Credentials(credentials.load(creds_file).user, "wrong")) is None
    # the listed user can exchange data (a stop command, the most sensitive key)
    got = []
    admitted.subscribe("stop", lambda msg, _k: got.append(msg))
    other = _try_open(port, credentials.load(creds_file))
    try:
        pub = other.publisher("stop")
        wait_until(lambda: pub.put(StopCommand(reason="auth test")) and got, 10, interval_s=0.1,
                   what="stop delivered between authenticated sessions")
    finally:
        other.close()


def test_a_service_without_credentials_cannot_join(auth_router, tmp_path):
    port, _creds, _bus = auth_router
    proc = spawn(grains_cmd("service", "summariser", "--connect", endpoint(port)), tmp_path / "intruder.log")
    try:
        rc = proc.wait(30)     # open_session retries for 10 s, then the service exits non-zero
    except subprocess.TimeoutExpired:
        rc = None
    finally:
        stop(proc)
    log = (tmp_path / "intruder.log").read_text()
    assert rc not in (None, 0) and "cannot open zenoh session" in log, log[-2000:]


def test_downlink_through_authenticated_routers(tmp_path):
    creds_file = credentials.create_dev_default(tmp_path / "creds")
    with LinkRig(tmp_path, free_port_pair(), delay_s=0.2, credentials_file=creds_file) as rig:
        rig.rover_bus.publisher("downlink").put(DownlinkSummary(summary_seq=1, window_start_ns=0,
                                                                window_end_ns=1, items=[]))
        wait_until(lambda: rig.ledger_seqs() == [1], 20, interval_s=0.1, what="summary delivered with auth on")
