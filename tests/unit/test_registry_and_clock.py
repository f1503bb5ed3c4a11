"""The process registry parses and is consistent; the clocks behave."""
import threading

from shared import topics as T
from shared.clock import ManualClock, Rate, SimClock, WallClock
from shared.messages import ClockTick
from shared.process_registry import load_registry


def test_registry_loads_and_every_module_exists():
    import importlib.util
    reg = load_registry()
    assert {"sim", "onboard", "ground"} <= set(reg.profiles)
    for p in reg.processes:
        assert importlib.util.find_spec(p.module) is not None, p.module
        assert p.restart in ("always", "on-failure", "never")
        assert p.watchdog_s >= 0 and p.max_restarts >= 0
        assert p.segment in ("rover", "ground")
    for prof in reg.profiles.values():
        for r in prof.routers:
            assert r in reg.routers


def test_sim_clock_sleeps_until_ticked():
    clock = SimClock(max_wait_s=0.01)
    woke = threading.Event()

    def sleeper():
        clock.sleep_until(2_000_000_000)
        woke.set()
    th = threading.Thread(target=sleeper)
    th.start()
    clock.advance_to(1_000_000_000)
    assert not woke.wait(0.05)
    clock.advance_to(2_000_000_000)
    assert woke.wait(5.0)
    th.join(5.0)


def test_sim_clock_ticks_wake_each_sleeper_when_its_own_time_comes():
    # a tick wakes sleepers only once the earliest deadline is reached: the later sleeper must
    # register again after that wake-up (a long max_wait_s: only a tick can wake them here)
    clock = SimClock(max_wait_s=60.0)
    woke = {1: threading.Event(), 3: threading.Event()}

    def sleeper(s):
        clock.sleep_until(s * 1_000_000_000)
        woke[s].set()
    threads = [threading.Thread(target=sleeper, args=(s,), daemon=True) for s in woke]
    for th in threads:
        th.start()
    clock.advance_to(1_000_000_000)
    assert woke[1].wait(5.0)
    clock.advance_to(2_000_000_000)
    assert not woke[3].is_set()
    clock.advance_to(3_000_000_000)
    assert woke[3].wait(5.0)
    for th in threads:
        th.join(5.0)


def test_sim_clock_sleep_returns_false_on_stop():
    clock = SimClock(max_wait_s=0.01)
    stop = threading.Event()
    stop.set()
    assert clock.sleep(10.0, stop) is False


def test_rate_follows_the_manual_clock():
    clock = ManualClock()
    rate = Rate(clock, 10.0)
    stop = threading.Event()
    ticks = []

    def loop():
        for _ in range(3):
            if rate.sleep(stop):
                ticks.append(clock.now_ns())
    th = threading.Thread(target=loop)
    th.start()
    for _ in range(400):
        if not th.is_alive():
            break
        clock.tick(0.05)
        th.join(0.005)
    stop.set()
    th.join(5.0)
    assert len(ticks) == 3 and ticks[0] >= 100_000_000


def test_wall_clock_is_monotonic():
    c = WallClock()
    a = c.now_ns()
    assert c.now_ns() >= a and not c.is_sim


def test_liveliness_keys_per_segment():
    assert T.liveliness_key("x").startswith(T.LIVELINESS_PREFIX)
    assert T.liveliness_key("x", "ground").startswith(T.GROUND_LIVELINESS_PREFIX)


def test_sim_clock_sleep_gives_up_after_wall_timeout():
    clock = SimClock(max_wait_s=0.01)
    assert clock.sleep_until(10**18, None, wall_timeout_s=0.05) is True
    assert clock.now_ns() == 0


def test_sim_clock_ignores_and_counts_rogue_ticks():
    from shared.clock import MAX_TICK_JUMP_NS, SimClock
    from shared.messages import ClockTick
    clock = SimClock()
    clock.on_tick(ClockTick(sim_time_ns=500 * 10**9))             # the first tick sets the time
    clock.on_tick(ClockTick(sim_time_ns=500 * 10**9 + MAX_TICK_JUMP_NS + 1))
    clock.on_tick(ClockTick(sim_time_ns=400 * 10**9))
    assert clock.now_ns() == 500 * 10**9
    assert clock.counters == {"clock_jumps_rejected": 1, "clock_backward_ticks": 1}
    clock.on_tick(ClockTick(sim_time_ns=500 * 10**9 + 10**7))     # the sim's next tick is taken
    assert clock.now_ns() == 500 * 10**9 + 10**7


def test_heartbeats_keep_their_rate_when_clock_ticks_are_coarser_than_the_period(monkeypatch):
    """At rest the sim ticks every 0.2 s: a 2 Hz heartbeat due at 0.5 s steps must fire on the due grid
    (0.6, 1.0, 1.6, 2.0, ... s), 2 Hz on average, not once per 0.6 s as due = now + period made it.
    Wall time stands still here, so no beat is forced by a wall second without one."""
    from types import SimpleNamespace

    from shared import lifecycle
    from shared.bus import FakeNetwork
    from shared.lifecycle import Service, _Beater

    monkeypatch.setattr(lifecycle, "time", SimpleNamespace(monotonic=lambda: 0.0))

    clock = ManualClock(t_ns=1_000_000_000)
    net = FakeNetwork()
    stamps = []
    net.bus("watcher", clock).subscribe("heartbeat", lambda hb, _k: stamps.append(hb.header.stamp_ns))
    beater = _Beater(Service(net.bus("svc", clock), threading.Event()))
    beater.beat_if_due()
    for _ in range(50):               # 10 s of sim time in 0.2 s ticks
        clock.tick(0.2)
        beater.beat_if_due()
    assert len(stamps) == 21, [t / 1e9 for t in stamps]      # 1.0, 1.6, 2.0, 2.6, ... 11.0 s
    gaps = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:])]
    assert max(gaps) <= 0.6 + 1e-9 and min(gaps) >= 0.4 - 1e-9


def test_sim_clock_estimate_runs_on_from_the_last_tick_at_its_speed_for_at_most_one_rest_tick():
    from shared.clock import MAX_EXTRAPOLATION_NS
    wall = [100.0]
    clock = SimClock(max_wait_s=0.01, monotonic=lambda: wall[0])
    assert clock.estimate_ns() == 0                 # no tick yet: no time to run on from
    clock.on_tick(ClockTick(sim_time_ns=10_000_000_000, speed=2.0))
    wall[0] += 0.030
    assert clock.now_ns() == 10_000_000_000         # deadlines keep the ticks' time
    assert clock.estimate_ns() == 10_060_000_000
    wall[0] += 10.0
    assert clock.estimate_ns() == 10_000_000_000 + MAX_EXTRAPOLATION_NS
    clock.on_tick(ClockTick(sim_time_ns=10_050_000_000, speed=0.0))   # racing: pace unknown
    wall[0] += 0.030
    assert clock.estimate_ns() == 10_050_000_000
