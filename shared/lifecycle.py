"""How every service process lives and dies: one start-up and one shutdown path.

    class FtReader(Service):
        name = "ft_reader"
        def setup(self): ...            # declare publishers / subscribers on self.bus
        def run(self): ...              # optional loop; return when self.stop is set
    if __name__ == "__main__": sys.exit(run_service(FtReader))

run_service: parse the common options (--connect, --clock, --profile, --credentials) and the
service's own; SIGINT/SIGTERM set the stop event; open the bus (client of the segment router);
follow the sim clock if asked; declare the liveliness token `<segment>/alive/<name>`; publish the
heartbeat on the service's clock (and at least once a wall second, so a paused sim does not look
like a dead service); run; then close the service, undeclare everything, close the session, exit 0.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from shared import topics as T
from shared.bus import Bus, ZenohBus
from shared.clock import Clock, SimClock, WallClock
from shared.messages import Heartbeat
from shared.procs import install_stack_dumps
from shared.zenoh_config import Credentials, client_config, endpoint, DEFAULT_ROVER_PORT

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
SWITCH_INTERVAL_S = 0.0005     # the GIL hand-over interval of every service process (Python's default: 5 ms)
log = logging.getLogger("grains")


class Service:
    """Base of every service. Subclasses set `name` and override setup/run/close."""
    name: str = "service"
    segment: T.Segment = "rover"
    heartbeat_hz: float = 2.0

    def __init__(self, bus: Bus, stop: threading.Event, args: argparse.Namespace | None = None):
        self.bus = bus
        self.clock: Clock = bus.clock
        self.stop = stop
        self.args = args or argparse.Namespace()
        self.name = getattr(self.args, "instance", None) or type(self).name
        self.started_mono = time.monotonic()
        self.ready = True           # shown in the heartbeat; e.g. detector armed
        self.detail = ""
        self.counters: dict[str, float] = {}

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Service-specific command-line options."""

    def setup(self) -> None:
        """Declare publishers and subscribers."""

    def run(self) -> None:
        """Main loop; the default waits for the stop event (callback-driven services)."""
        self.stop.wait()

    def close(self) -> None:
        """Release what setup acquired (the bus itself is closed by run_service)."""

    def beat_if_due(self) -> None:
        """Publish the heartbeat now if one is due (run_service installs the real one)."""

    def heartbeat(self) -> Heartbeat:
        return Heartbeat(service=self.name, pid=os.getpid(), uptime_s=time.monotonic() - self.started_mono,
                         ready=self.ready, detail=self.detail, rejected=self.bus.stats.rejected_total,
                         published=dict(self.bus.stats.published),
                         counters={**getattr(self.clock, "counters", {}), **self.counters})


def common_parser(service_cls: type[Service]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"grains service {service_cls.name}")
    p.add_argument("--connect", default=endpoint(DEFAULT_ROVER_PORT), help="router endpoint (loopback)")
    p.add_argument("--clock", choices=["wall", "sim"], default="wall")
    p.add_argument("--profile", default="onboard")
    p.add_argument("--credentials", default=None, help="file with 'user:password' for the router")
    p.add_argument("--instance", default=service_cls.name,
                   help="service name on the bus (the registry entry's name)")
    p.add_argument("--log-level", default=os.environ.get("GRAINS_LOG", "INFO"))
    service_cls.add_arguments(p)
    return p


def read_credentials(path: str | None) -> Credentials | None:
    if not path:
        return None
    text = open(path, encoding="utf-8").read().strip()
    user, _, password = text.partition(":")
    return Credentials(user, password)


class _Beater:
    """Publishes the service's heartbeat when one is due on its clock (or a wall second has passed).
    The heartbeat thread calls it, and so may a service's data path: the detector beats from the
    thread that scores the samples, so a detector that keeps up with the force stream never looks
    dead in sim time because a loaded machine starved its heartbeat thread."""

    def __init__(self, svc: Service):
        self.svc = svc
        topic = T.topic("ground_heartbeat" if svc.segment == "ground" else "heartbeat")
        self.pub = svc.bus.publisher(topic, service=svc.name)
        self.period_ns = int(1e9 / svc.heartbeat_hz)
        self.next_due = svc.clock.now_ns()
        self.last_wall = 0.0
        self._lock = threading.Lock()

    def beat_if_due(self) -> None:
        now_ns = self.svc.clock.now_ns()
        if now_ns < self.next_due and time.monotonic() - self.last_wall < 1.0:
            return
        with self._lock:
            if now_ns < self.next_due and time.monotonic() - self.last_wall < 1.0:
                return
            if now_ns >= self.next_due:
                # No drift: due times step by the period, so ticks 0.2 s apart at rest still give
                # 2 Hz on average (now + period gave one beat per 0.6 s); a beat a period late resets.
                nxt = self.next_due + self.period_ns
                self.next_due = nxt if nxt > now_ns else now_ns + self.period_ns
            self.last_wall = time.monotonic()
        try:
            self.pub.put(self.svc.heartbeat())
        except Exception:
            log.exception("%s: heartbeat failed", self.svc.name)


def _heartbeat_loop(svc: Service, beater: _Beater, stop: threading.Event) -> None:
    while not stop.is_set():
        beater.beat_if_due()
        # Wake on the service clock, but at least once a wall second (a paused sim is not a dead service).
        if svc.clock.is_sim:
            svc.clock.sleep_until(beater.next_due, stop,
                                  wall_timeout_s=max(0.0, 1.0 - (time.monotonic() - beater.last_wall)))
        else:
            stop.wait(min(0.2, beater.period_ns / 1e9))


def watch_parent(stop: threading.Event, period_s: float = 0.5) -> None:
    """Set `stop` if the supervisor that started us (GRAINS_PARENT_PID) goes away: no orphans."""
    parent = os.environ.get("GRAINS_PARENT_PID")
    if not parent:
        return
    parent_pid = int(parent)

    def loop():
        while not stop.wait(period_s):
            if os.getppid() != parent_pid:
                log.warning("supervisor %d is gone: stopping", parent_pid)
                stop.set()
    threading.Thread(target=loop, name="parent-watch", daemon=True).start()


def run_service(service_cls: type[Service], argv: list[str] | None = None) -> int:
    args = common_parser(service_cls).parse_args(argv)
    name = args.instance
    # SIGUSR1 writes every thread's stack to stderr (the service's log under `grains up`), also
    # while the main thread is blocked in native code (already so under `grains service`)
    install_stack_dumps()
    # A zenoh callback thread waits for the GIL while the service's own thread runs Python: at the
    # default 5 ms that wait is most of a hop's latency on the flow-control round trip (docs/graph.md).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    logging.basicConfig(level=args.log_level.upper(),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("%s: signal %d, stopping", name, signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    watch_parent(stop)

    clock: Clock = SimClock() if args.clock == "sim" else WallClock()
    cfg = client_config(args.connect, credentials=read_credentials(args.credentials))
    bus = ZenohBus(name, cfg, clock=clock)
    bus.enforce_ground_truth_rule = service_cls.name not in T.GROUND_TRUTH_READERS   # no sim/ keys onboard
    try:
        if isinstance(clock, SimClock):
            bus.subscribe("clock", lambda tick, _key: clock.on_tick(tick))
        svc = service_cls(bus, stop, args)
        svc.setup()
        bus.liveliness_token(T.liveliness_key(svc.name, svc.segment))
        beater = _Beater(svc)
        svc.beat_if_due = beater.beat_if_due
        hb = threading.Thread(target=_heartbeat_loop, args=(svc, beater, stop), name="heartbeat", daemon=True)
        hb.start()
        try:
            svc.run()
        finally:
            stop.set()
            hb.join(timeout=2.0)
            svc.close()
    except Exception:
        log.exception("%s: fatal error", name)
        bus.close()
        return 1
    bus.close()
    log.info("%s: stopped cleanly", name)
    return 0
