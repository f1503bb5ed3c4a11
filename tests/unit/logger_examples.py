"""One valid example message per logged topic, and a helper that records them (logger and bag tests)."""
from __future__ import annotations

from pathlib import Path

from shared import messages as m
from shared import topics as T
from shared.bus import FakeNetwork


def example(topic: T.Topic, i: int = 0) -> m.Message:
    """A valid message of the topic's type; `i` varies the values."""
    x = 0.01 * i
    by_type = {
        m.ClockTick: lambda: m.ClockTick(sim_time_ns=16_000_000 * i, speed=2.0),
        m.WrenchSample: lambda: m.WrenchSample(fx=0.5 + x, fy=-0.2 - x, fz=3.0, tx=0.01, ty=0.0, tz=0.0,
                                               f_xy=((0.5 + x) ** 2 + (0.2 + x) ** 2) ** 0.5,
                                               sample_ns=16_000_000 * i, sensor_seq=i, tared=True,
                                               rake_id=1 + i % 2),
        m.ProbeState: lambda: m.ProbeState(x=x, y=0.1, z=-0.04, state=m.RakeState.RAKING, rake_id=1, progress=0.5),
        m.RakeCommand: lambda: m.RakeCommand(rake_id=i, start=(0.0, 0.0), goal=(0.3, 0.0)),
        m.StopCommand: lambda: m.StopCommand(reason="jamming", rake_id=1, trigger_seq=i, z=3.2),
        m.RakeResult: lambda: m.RakeResult(rake_id=i, outcome=m.RakeOutcome.STOPPED_BY_DETECTOR,
                                           start=(0.0, 0.0), stop_xy=(0.12, 0.0), halt_latency_ns=1_200_000),
        m.JammingAlarm: lambda: m.JammingAlarm(rake_id=1, x=0.12, y=0.0, z_score=3.4, score=3.2, threshold=3.0, f_xy=2.5,
                                               mu=1.0, sigma=0.4, trigger_seq=i, sample_ns=i),
        m.DetectorStatus: lambda: m.DetectorStatus(armed=True, trained=True, last_z=0.3, refits=i, refit_ms=4.5),
        m.CalibrationInfo: lambda: m.CalibrationInfo(
            material="sand", mv_star=0.2, t_star=1.3, threshold=3.0, cr=0.02, av=0.01, fs=62.5,
            train_window=200, horizon=25, rows=[m.CalibrationRow(mv=0.2, period_prior=1.3, rmse=0.1, max_z=2.0)]),
        m.CalibrationUpload: lambda: m.CalibrationUpload(upload_id=i, material="sand", calibration={"threshold": 3.0}),
        m.DetectorRake: lambda: m.DetectorRake(rake_id=1, state="started", first_seq=i, t0_ns=i, start_ns=i, cr=0.02,
                                               av=0.01, mv=0.7, material="sand", config={"threshold": 3.0}),
        m.DetectorRefit: lambda: m.DetectorRefit(rake_id=1, refit=i + 1, window_end_seq=10 + i, window_end_index=i,
                                                 installed_seq=12 + i, installed_index=i + 2, ok=True, engine="fast",
                                                 hyper={"period_s": 2.0}),
        m.ExploreCommand: lambda: m.ExploreCommand(explore_id=i, slides=5, bounds=(0.1, 0.4, 0.1, 0.4),
                                                   x_init=(0.11, 0.11)),
        m.ExploreStatus: lambda: m.ExploreStatus(explore_id=i, state="running", slides_done=i, slides_budget=5),
        m.SimWorldCommand: lambda: m.SimWorldCommand(scene="sandbox_square", material="sand", seed=i),
        m.SimFaultCommand: lambda: m.SimFaultCommand(kind="freeze_sensor", duration_s=float(i)),
        m.ExplorationObservation: lambda: m.ExplorationObservation(x=x, y=0.2, value=7.0, slide=i),
        m.MapSummary: lambda: m.MapSummary(x0=0.0, y0=0.0, dx=0.1, nx=2, ny=2, mean=[0.0, 1.0, 2.0, 3.0],
                                           var=[1.0] * 4, slides_done=i, slides_budget=10, observations=4,
                                           outlines=[[(0.0, 0.0), (0.1, 0.0), (0.1, 0.1)]]),
        m.Heartbeat: lambda: m.Heartbeat(service="logger", pid=123, uptime_s=x, published={"flow_ack": i},
                                         counters={"written": float(i)}),
        m.SupervisorStatus: lambda: m.SupervisorStatus(
            profile="sim", processes=[m.ProcessStatus(name="logger", state="running", pid=42)]),
        m.DownlinkSummary: lambda: m.DownlinkSummary(
            summary_seq=i, window_start_ns=0, window_end_ns=10,
            items=[m.SummaryItem(kind="alarm", priority=0, rover_ns=5, body={"x": 0.1})]),
        m.TruthSample: lambda: m.TruthSample(x=x, y=0.0, gap_m=0.05, contact=False, nearest_object="rock", rake_id=1),
        m.SceneTruth: lambda: m.SceneTruth(scene="s1", material="sand", planet="moon",
                                           objects=[{"shape": "sphere", "r": 0.03}]),
    }
    return by_type[topic.type]()


def key_of(topic: T.Topic) -> str:
    return topic.key(**{p: "logger" for p in topic.placeholders})


def published_records(per_topic: int = 3) -> list[tuple[str, bytes]]:
    """Every logged topic, `per_topic` messages each, stamped by a real Publisher (FakeNetwork)."""
    net = FakeNetwork()
    bus = net.bus("test")
    for t in T.logged_topics():
        pub = bus.publisher(t, **{p: "logger" for p in t.placeholders})
        for i in range(per_topic):
            pub.put(example(t, i))
    return list(net.log)


def record_all(out_dir: Path, per_topic: int = 3, t0_ns: int = 1_700_000_000_000_000_000, dt_ns: int = 1_000_000,
               **recorder_kw):
    """Record `published_records` with log times t0 + k*dt; returns (recorder, records)."""
    from services.logger.core import McapRecorder

    records = published_records(per_topic)
    rec = McapRecorder(out_dir, run_stamp="20240101-000000", **recorder_kw)
    for k, (key, payload) in enumerate(records):
        assert rec.write(key, payload, t0_ns + k * dt_ns)
    rec.finish()
    return rec, records
