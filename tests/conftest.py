import os
import tempfile

# Before anything imports shared.credentials: keep the sim dev credentials of the tests (and of the
# graphs they start, which inherit the environment) out of the user's home.
os.environ.setdefault("GRAINS_STATE_DIR", tempfile.mkdtemp(prefix="grains-test-state-"))

import pytest

from tests.helpers import Procs


@pytest.fixture
def procs():
    p = Procs()
    yield p
    p.stop_all()
