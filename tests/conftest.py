import os
import tempfile

# Before anything imports shared.credentials: keep the sim dev credentials of the tests (and of the
# graphs they start, which inherit the environment) out of the user's home.
# Each pytest-xdist worker gets its own (workers inherit the controller's environment; two workers
# minting credentials in one folder would race).
_worker = os.environ.get("PYTEST_XDIST_WORKER")
if _worker or "GRAINS_STATE_DIR" not in os.environ:
    os.environ["GRAINS_STATE_DIR"] = tempfile.mkdtemp(prefix=f"grains-test-state-{_worker or 'main'}-")

import pytest

from tests.helpers import Procs


@pytest.fixture
def procs():
    p = Procs()
    yield p
    p.stop_all()


# The longest tiers first: under pytest-xdist (deploy/test.sh) the whole-graph modules start at
# once on every worker and the many short unit modules fill the gaps, instead of a 90 s smoke
# module starting last on one worker while the other idles. Order within a module is kept.
_TIER_ORDER = {"smoke": 0, "integration": 1, "browser": 2, "replay": 3, "unit": 4}


def pytest_collection_modifyitems(session, config, items):
    def tier(item) -> int:
        parts = item.nodeid.split("/")
        return _TIER_ORDER.get(parts[1] if len(parts) > 2 and parts[0] == "tests" else "", 5)

    items.sort(key=tier)
    # A module whose tests share a module-scoped fixture (a graph, a calibration) runs on one worker
    # (deploy/test.sh uses --dist loadgroup), so the fixture is built once, not once per worker.
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d and d[-1].scope == "module" for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
