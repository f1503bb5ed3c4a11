"""One clock interface for every service: wall time on the rover, the simulator's clock in the sim.

Services take "now", rates, deadlines and watchdog timeouts from a `Clock`, never from `time`
directly, so the whole graph runs faster than real time in the sim profile without any service
noticing (like ROS `use_sim_time`). The simulator owns the sim clock and publishes `ClockTick`s on
the `clock` topic; `SimClock.on_tick` is the subscriber callback that advances it.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...
    def estimate_ns(self) -> int: ...
    def wall_ns(self) -> int: ...
    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool: ...
    def sleep(self, dt_s: float, stop: threading.Event | None = None) -> bool: ...
    @property
    def is_sim(self) -> bool: ...


class WallClock:
    """Monotonic wall time. `sleep*` return False when `stop` was set while waiting."""
    is_sim = False

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def estimate_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        dt = (t_ns - self.now_ns()) / 1e9
        if dt <= 0:
            return not (stop and stop.is_set())
        if stop is None:
            time.sleep(dt)
            return True
        return not stop.wait(dt)

    def sleep(self, dt_s: float, stop: threading.Event | None = None) -> bool:
        return self.sleep_until(self.now_ns() + int(dt_s * 1e9), stop)


# Consecutive ticks are 50 ms of sim time apart (a few hundred ms when the sim races at --speed 0):
# a tick further ahead than this did not come from the running sim.
MAX_TICK_JUMP_NS = 10_000_000_000
# Ticks are 50 ms of sim time apart while the arm moves and 200 ms at rest (services/sim/core.py): a
# reader that dates another clock's samples by the last tick dates them up to a tick early, and its
# least-delay offset keeps that error (120 ms early stamps halted a rake on stale force in CI).
MAX_EXTRAPOLATION_NS = 200_000_000
_NEVER = 1 << 62


class SimClock:
    """Time as published by the simulator. Until the first tick, now_ns() is 0.

    `max_wait_s` bounds any sleep in wall time, so a service whose sim has died still wakes up to
    check its stop event; `stalled_for_s()` tells how long the clock has not moved (wall time).
    """
    is_sim = True

    def __init__(self, max_wait_s: float = 0.2, monotonic=time.monotonic):
        self._mono = monotonic
        self._t_ns = 0
        self._last_tick_wall = monotonic()
        self._cond = threading.Condition()
        self._max_wait_s = max_wait_s
        # The earliest sim time a sleeper waits for: a tick before it wakes nobody (the sim advances
        # its clock every 2 ms control tick, services follow 20 Hz ticks; a heartbeat waits 0.5 s).
        self._wake_at_ns = _NEVER
        self.speed = 1.0
        self.counters: dict[str, int] = {}     # rejected ticks (heartbeat counters)

    def on_tick(self, tick) -> None:
        """A ClockTick from the bus. Time never goes back (a tick behind is counted and ignored), and
        after the first tick a jump ahead of more than MAX_TICK_JUMP_NS is a rogue or corrupt tick:
        counted and ignored (one bad tick would otherwise stop every service's clock until the sim
        caught up with it)."""
        t = tick.sim_time_ns
        if self._t_ns and t > self._t_ns + MAX_TICK_JUMP_NS:
            self.counters["clock_jumps_rejected"] = self.counters.get("clock_jumps_rejected", 0) + 1
            return
        if t < self._t_ns:
            self.counters["clock_backward_ticks"] = self.counters.get("clock_backward_ticks", 0) + 1
        self.advance_to(t, getattr(tick, "speed", 1.0))

    def advance_to(self, t_ns: int, speed: float = 1.0) -> None:
        with self._cond:
            if t_ns > self._t_ns:
                self._t_ns = t_ns
            self.speed = speed
            self._last_tick_wall = self._mono()
            if self._t_ns >= self._wake_at_ns:
                self._wake_at_ns = _NEVER       # the sleepers still waiting register again
                self._cond.notify_all()

    def now_ns(self) -> int:
        return self._t_ns

    def estimate_ns(self) -> int:
        """Sim time now, run on from the last tick at its speed for at most MAX_EXTRAPOLATION_NS (none at
        speed 0, racing: its pace is unknown). For mapping another clock onto this one (the F/T
        sensor's), never for deadlines or stamps: it can run ahead of the next tick."""
        with self._cond:
            t, speed, since_s = self._t_ns, self.speed, self._mono() - self._last_tick_wall
        if not t or speed <= 0:
            return t
        return t + min(int(since_s * speed * 1e9), MAX_EXTRAPOLATION_NS)

    def wall_ns(self) -> int:
        return time.time_ns()

    def stalled_for_s(self) -> float:
        return self._mono() - self._last_tick_wall

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None,
                    wall_timeout_s: float | None = None) -> bool:
        """Wait until sim time reaches t_ns (or `stop`, or `wall_timeout_s` of wall time passed)."""
        give_up = None if wall_timeout_s is None else time.monotonic() + wall_timeout_s
        with self._cond:
            while self._t_ns < t_ns:
                if stop is not None and stop.is_set():
                    return False
                if give_up is not None and time.monotonic() >= give_up:
                    break
                self._wake_at_ns = min(self._wake_at_ns, t_ns)
                self._cond.wait(self._max_wait_s)
        return not (stop and stop.is_set())

    def sleep(self, dt_s: float, stop: threading.Event | None = None) -> bool:
        return self.sleep_until(self.now_ns() + int(dt_s * 1e9), stop)


class ManualClock(SimClock):
    """A clock tests and in-process benchmarks advance by hand."""

    def __init__(self, t_ns: int = 0):
        super().__init__(max_wait_s=0.05)
        self._t_ns = t_ns

    def tick(self, dt_s: float) -> None:
        self.advance_to(self._t_ns + int(dt_s * 1e9))

    def estimate_ns(self) -> int:
        return self._t_ns          # time moves by hand only


class Rate:
    """Fixed-rate loop helper on a Clock (no drift: deadlines advance by the period).

    `wall_timeout_s`: on a sim clock, also wake after this much wall time while sim time is held
    (a watchdog that must fire in wall time); the sim-time deadline then stays where it was.
    """

    def __init__(self, clock: Clock, hz: float, wall_timeout_s: float | None = None):
        self.clock = clock
        self.period_ns = int(1e9 / hz)
        self._next = clock.now_ns() + self.period_ns
        self.wall_timeout_s = wall_timeout_s if clock.is_sim else None

    def sleep(self, stop: threading.Event | None = None) -> bool:
        if self.wall_timeout_s is not None:
            ok = self.clock.sleep_until(self._next, stop, wall_timeout_s=self.wall_timeout_s)
        else:
            ok = self.clock.sleep_until(self._next, stop)
        now = self.clock.now_ns()
        if now < self._next:
            return ok       # woke on the wall timeout or on stop: the same deadline stands
        self._next += self.period_ns
        if self._next < now:  # fell behind (or the clock jumped): do not try to catch up in a burst
            self._next = now + self.period_ns
        return ok
