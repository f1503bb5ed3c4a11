"""Live = offline: `grains detect --bag` makes the decisions the live detector made.

fixtures/sand_cylinder_stop.mcap is one real rake (sim four_cylinders_sand, spiral at MV* toward
cylinder_2, real graph: sim, ft_reader, arm_driver, jamming_detector, logger) that the live detector
stopped, trimmed to the replay's keys. It holds the decisions of the detector core that recorded it:
WHEN THE DETECTOR CORE CHANGES (core.py, engines.py, calibration.py or deploy/calibration/sand.json),
RE-RECORD IT:

    .venv/bin/python tests/replay/make_fixture.py        # ~1 min; then commit the new fixture

A failure with "fitted hyper differs from live" on an unchanged core means this machine's BLAS
rounds differently from the recording's (another CPU kernel): re-record here, or check the
machine-independent `--hyper recorded` test below.

The synthetic test records a rake of the service on a FakeNetwork whose refits are held back by
random numbers of samples (what a loaded machine does live), writes it with the logger's recorder and
replays it: same alarm sample, same z, although an immediate-refit run would decide differently.
"""
from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from services.tools.cli.main import main as grains
from services.jamming_detector.core import run_trace
from services.jamming_detector.replay import Z_TOLERANCE, config_from_dict, load_rake, replay_bag, replay_rake
from services.logger.core import McapRecorder
from shared import topics as T
from shared.messages import STOP_REASON_ALARM
from tests.helpers import wait_until
from tests.unit.test_detector_service import HORIZON, SKIP, WINDOW, Harness, small_calibration, trace

FIXTURE = Path(__file__).parent / "fixtures" / "sand_cylinder_stop.mcap"
DOCUMENTED = {"alarm", "alarm_index", "alarm_t_s", "max_z", "threshold", "live_alarm_seq", "same_as_live"}


@pytest.fixture(scope="module")
def live():
    return load_rake(FIXTURE)


def test_the_fixture_is_a_rake_the_live_detector_stopped(live):
    assert FIXTURE.stat().st_size < 1_000_000
    assert live.end is not None and live.end.stop_reason == STOP_REASON_ALARM
    assert live.live_alarm is not None and live.refits and all(r.ok for r in live.refits)
    assert len(live.samples) == live.end.n_samples and live.samples[-1].seq == live.end.last_seq


@pytest.mark.parametrize("hyper", ["refit", "recorded"])
def test_offline_replay_makes_the_live_decisions(live, hyper):
    res = replay_rake(live, hyper)
    live_seq, live_z = live.live_alarm
    assert res.mismatches == []
    assert res.alarm_seq == live_seq and res.alarm_index == len(live.samples) - 1
    assert abs(res.alarm_z - live_z) <= Z_TOLERANCE
    assert abs(res.max_z - live.end.max_z) <= Z_TOLERANCE
    assert res.same_as_live and res.refits == len(live.refits)


def test_grains_detect_bag_prints_the_documented_json(live, capsys):
    assert grains(["detect", "--bag", str(FIXTURE), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert DOCUMENTED <= set(out)
    cfg = config_from_dict(live.start.config)
    assert out["alarm"] is True and out["same_as_live"] is True and out["live_alarm_seq"] == live.live_alarm[0]
    assert out["alarm_index"] == len(live.samples) - 1
    assert out["alarm_t_s"] == pytest.approx((live.samples[-1].sample_ns - live.start.t0_ns) / 1e9)
    assert out["threshold"] == cfg.threshold and out["max_z"] == pytest.approx(live.end.max_z, abs=Z_TOLERANCE)
    assert grains(["detect", "--bag", str(FIXTURE), "--rake-id", "12345"]) == 2
    assert "no detector record of rake 12345" in capsys.readouterr().err


def _record(net, path: Path) -> Path:
    rec = McapRecorder(path, T.logged_topics(), run_stamp="test")
    for i, (key, payload) in enumerate(net.log):
        rec.write(key, payload, 1_000_000_000 + i * 1000)
    rec.finish()
    return rec.paths[0]


def test_late_refits_are_replayed_where_they_landed(tmp_path):
    cal_dir = tmp_path / "cal"
    cal_dir.mkdir()
    small_calibration().save(cal_dir / "sand.json")
    h = Harness(cal_dir, hold_margin=0)
    rng = np.random.default_rng(7)
    x = trace(SKIP + WINDOW + 5 * HORIZON, ramp_start=SKIP + WINDOW + 3 * HORIZON, ramp_gain=3.0)
    try:
        h.start_rake(11)
        rake = h.svc.core.rake
        gate = threading.Event()
        real_refit = rake.detector.refit
        rake.detector.refit = lambda window: gate.wait(10.0) and real_refit(window)
        lag = int(rng.integers(1, HORIZON // 2))
        for v in x:
            if rake.stopped:
                break
            h.sample(float(v), 11, wait_refit=False)
            if rake.in_flight and rake.n_seen - rake.take_n >= lag:
                gate.set()                              # let the refit land now, `lag` samples late
                wait_until(lambda: h.svc.core._landed is not None, 10.0, what="the refit to land")
                gate.clear()
                lag = int(rng.integers(1, HORIZON // 2))
        h.end_rake(11)
    finally:
        gate.set()
        h.close()
    stop = h.net.messages("stop")[-1]
    assert stop.reason == STOP_REASON_ALARM
    refits = h.net.messages("detector_refit")
    assert len(refits) >= 4 and len({r.lag_samples for r in refits}) > 2
    res = replay_bag(_record(h.net, tmp_path / "bag"), 11)
    assert res.mismatches == [] and res.same_as_live
    assert res.alarm_seq == stop.trigger_seq and abs(res.alarm_z - stop.z) <= Z_TOLERANCE
    # the schedule matters: refitting at once (offline convenience) scores other predictions
    live = load_rake(_record(h.net, tmp_path / "bag2"), 11)
    t = np.array([(s.sample_ns - live.start.t0_ns) / 1e9 for s in live.samples])
    sync = run_trace(t, np.array([s.f_xy for s in live.samples]), config_from_dict(live.start.config))
    assert sync.alarm_index != res.alarm_index or not math.isclose(sync.max_stat, res.max_z, rel_tol=1e-9)


def test_replay_trace_keeps_every_decision_for_plots():
    from services.jamming_detector.replay import load_rake, replay_rake

    live = load_rake(FIXTURE)
    res = replay_rake(live, trace=True)
    assert res.same_as_live
    n = res.n_samples
    assert all(len(res.trace[k]) == n for k in ("t_s", "x", "mu", "sigma", "z", "score"))
    assert res.trace["z"][res.alarm_index] == res.alarm_z
