"""A private downlink rig of real processes, for integration tests and `grains bench link`.

Starts a rover router and a ground router (optionally with a usrpwd dictionary), the space_link and
the ground_station as separate processes on private loopback ports, and opens one client bus on
each router for the caller. Every process is stopped by PID on exit (SIGINT, then SIGKILL).
"""
from __future__ import annotations

import sqlite3
import subprocess
import time
from pathlib import Path

from shared.procs import grains_cmd, port_open as _port_open, spawn, stop_process
from shared import topics as T
from shared.bus import ZenohBus
from shared.credentials import load
from shared.messages import DownlinkSummary
from shared.zenoh_config import client_config, endpoint


stop = stop_process


class LinkRig:
    def __init__(self, tmp: Path, port: int, *, delay_s: float = 0.3, loss: float = 0.0,
                 outage: tuple[float, float] | None = None, seed: int = 0, bandwidth_bps: float = 0.0,
                 rto_s: float | None = None, credentials_file: Path | None = None):
        self.tmp = Path(tmp)
        self.rover_port, self.ground_port = port, port + 1
        self.credentials_file = credentials_file
        self.link_args = ["--delay", str(delay_s), "--loss", str(loss), "--seed", str(seed),
                          "--bandwidth-bps", str(bandwidth_bps), "--state-dir", str(self.tmp / "link")]
        if outage:
            self.link_args += ["--outage-at", str(outage[0]), "--outage-s", str(outage[1])]
        if rto_s is not None:
            self.link_args += ["--rto-s", str(rto_s)]
        self.archive = self.tmp / "ground"
        self.routers: list[subprocess.Popen] = []
        self.link: subprocess.Popen | None = None
        self.ground: subprocess.Popen | None = None
        self.summariser: subprocess.Popen | None = None
        self.rover_bus = self.ground_bus = None

    def _auth(self, flag: str) -> list[str]:
        return [flag, str(self.credentials_file)] if self.credentials_file else []

    def start_link(self) -> subprocess.Popen:
        self.link = spawn(grains_cmd("service", "space_link", "--connect", endpoint(self.rover_port),
                                     *self._auth("--credentials"), "--ground-connect", endpoint(self.ground_port),
                                     *self._auth("--ground-credentials"), *self.link_args), self.tmp / "space_link.log")
        return self.link

    def start_summariser(self, *args: str) -> subprocess.Popen:
        self.summariser = spawn(grains_cmd("service", "summariser", "--connect", endpoint(self.rover_port),
                                           *self._auth("--credentials"), *args), self.tmp / "summariser.log")
        return self.summariser

    def start_ground(self) -> subprocess.Popen:
        self.ground = spawn(grains_cmd("service", "ground_station", "--connect", endpoint(self.ground_port),
                                       *self._auth("--credentials"), "--archive-dir", str(self.archive),
                                       "--dashboard", "off"), self.tmp / "ground_station.log")
        return self.ground

    def __enter__(self) -> "LinkRig":
        try:
            for port, name in ((self.rover_port, "rover"), (self.ground_port, "ground")):
                if _port_open(port):
                    raise RuntimeError(f"port {port} is in use")
                self.routers.append(spawn(grains_cmd("router", "--port", str(port), "--name", name,
                                                     *self._auth("--dictionary-file")), self.tmp / f"router_{name}.log"))
            deadline = time.monotonic() + 20
            while not (_port_open(self.rover_port) and _port_open(self.ground_port)):
                if time.monotonic() > deadline:
                    raise RuntimeError("routers did not open their ports")
                time.sleep(0.05)     # polling ports with a deadline
            creds = load(self.credentials_file) if self.credentials_file else None
            self.rover_bus = ZenohBus("rig", client_config(endpoint(self.rover_port), credentials=creds))
            self.ground_bus = ZenohBus("rig", client_config(endpoint(self.ground_port), credentials=creds))
            self.start_ground()
            self.start_link()
            self.wait_alive([T.liveliness_key("space_link"), T.liveliness_key("ground_station", "ground")])
        except BaseException:
            self.__exit__()
            raise
        return self

    def wait_alive(self, keys: list[str], timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            have = (set(self.rover_bus.liveliness_get(f"{T.LIVELINESS_PREFIX}/*"))
                    | set(self.ground_bus.liveliness_get(f"{T.GROUND_LIVELINESS_PREFIX}/*")))
            if all(k in have for k in keys):
                return
            time.sleep(0.1)          # polling liveliness with a deadline
        raise RuntimeError(f"not alive within {timeout_s} s: {keys}; logs in {self.tmp}")

    def ledger(self) -> list[DownlinkSummary]:
        """Every summary the ground station has delivered, in delivery order (read from its ledger)."""
        path = self.archive / "ground_ledger.sqlite"
        if not path.exists():
            return []
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            rows = list(db.execute("SELECT payload FROM delivered ORDER BY rowid"))
        except sqlite3.OperationalError:    # the station has not created its tables yet
            return []
        finally:
            db.close()
        return [DownlinkSummary.model_validate_json(r[0]) for r in rows]

    def ledger_seqs(self) -> list[int]:
        """summary_seq (the link's numbering) of every delivered summary, in delivery order."""
        return [s.summary_seq for s in self.ledger()]

    def __exit__(self, *exc) -> None:
        for bus in (self.rover_bus, self.ground_bus):
            if bus is not None:
                bus.close()
        stop(self.summariser)
        stop(self.link)
        stop(self.ground)
        for r in self.routers:
            stop(r, 2.0)
