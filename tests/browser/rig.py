"""A ground segment for the page's browser tests and screenshots: a ground router and a real
ground_station process serving its live page, fed by a synthetic downlink put on the ground router
as the space link does (tests/synthetic_downlink.py); Debian's chromium driven by playwright.
Every process is stopped by PID on exit."""
from __future__ import annotations

import shutil
import sqlite3
import subprocess
import time
from pathlib import Path

from shared import topics as T
from shared.bus import ZenohBus
from shared.procs import free_port, grains_cmd, port_open, spawn, stop_process
from shared.zenoh_config import client_config, endpoint
from tests.synthetic_downlink import publish


def chromium_path() -> str | None:
    """Debian's chromium (playwright's own browser download is not reachable from these machines)."""
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


class GroundPageRig:
    def __init__(self, tmp: Path, *, delay_s: float = 1.0):
        self.tmp = Path(tmp)
        self.ground_port, self.web_port = free_port(), free_port()
        self.delay_s = delay_s
        self.archive = self.tmp / "ground"
        self.procs: list[subprocess.Popen] = []
        self.bus: ZenohBus | None = None
        self.url = f"http://127.0.0.1:{self.web_port}/"

    def __enter__(self) -> "GroundPageRig":
        try:
            self.procs.append(spawn(grains_cmd("router", "--port", str(self.ground_port), "--name", "ground"),
                                    self.tmp / "router.log"))
            self._wait(lambda: port_open(self.ground_port), 20, "the ground router")
            self.procs.append(spawn(grains_cmd("service", "ground_station", "--connect", endpoint(self.ground_port),
                                               "--archive-dir", str(self.archive), "--dashboard", "off",
                                               "--delay", str(self.delay_s), "--web-port", str(self.web_port)),
                                    self.tmp / "ground_station.log"))
            self.bus = ZenohBus("page_rig", client_config(endpoint(self.ground_port)))
            self._wait(lambda: port_open(self.web_port), 30, "the live page's port")
            alive = T.liveliness_key("ground_station", "ground")
            self._wait(lambda: alive in self.bus.liveliness_get(f"{T.GROUND_LIVELINESS_PREFIX}/*"), 30,
                       "the ground station's liveliness")
        except BaseException:
            self.__exit__()
            raise
        return self

    def _wait(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} not up within {timeout_s} s; logs in {self.tmp}")
            time.sleep(0.05)      # polling with a deadline

    def send(self, summary) -> None:
        publish(self.bus, summary)

    def acks(self) -> list[tuple]:
        """The operator acknowledgements in the ground station's ledger (read-only)."""
        path = self.archive / "ground_ledger.sqlite"
        if not path.exists():
            return []
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            return list(db.execute("SELECT alarm_id, kind, operator FROM operator_acks ORDER BY rowid"))
        except sqlite3.OperationalError:
            return []
        finally:
            db.close()

    def __exit__(self, *exc) -> None:
        if self.bus is not None:
            self.bus.close()
        for p in reversed(self.procs):
            stop_process(p, 5.0)
