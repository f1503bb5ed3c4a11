"""The jamming_detector service on a FakeNetwork with a ManualClock: arming, stop-before-alarm,
start transient, per-rake reset, the detector_behind fail-safe and flow acks."""
from __future__ import annotations

import argparse
import threading

import pytest

from services.jamming_detector.calibration import Calibration, CalibrationRow
from services.jamming_detector.main import REASON_ALARM, REASON_BEHIND, JammingDetector
from services.jamming_detector.synthetic import synthetic_trace
from shared import topics as T
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.messages import CalibrationUpload, ProbeState, RakeCommand, RakeState, WrenchSample
from shared.trajectory import period_prior_samples
from tests.helpers import wait_until

FS = 62.5
WINDOW, HORIZON, REFIT, SKIP = 400, 120, 40, 50


def small_calibration(material: str = "sand") -> Calibration:
    """A calibration with a short window so a test rake is a few hundred samples."""
    t = period_prior_samples(0.02, 0.01, 0.5, FS)
    row = CalibrationRow(mv=0.5, t_prior=t, t_fit=t, rmse=1.0, max_z=5.0, max_z_sustained=6.0, n_segments=8,
                         n_scored=1000)
    return Calibration(material=material, rows=[row], mv_star=0.5, t_star=t, t_star_fit=t, threshold=6.0, cr=0.02,
                       av=0.01, fs=FS, train_window=WINDOW, horizon=HORIZON, refit_every=REFIT, start_skip=SKIP,
                       min_consecutive=2, two_sided=False, threshold_margin=0.0, engine="fast",
                       created="test", trend=False)


class Harness:
    def __init__(self, cal_dir, material: str = "sand", hold_margin: int = 30):
        self.net = FakeNetwork()
        self.clock = ManualClock(1_000_000_000)
        self.stop = threading.Event()
        args = argparse.Namespace(material=material, calibration_dir=str(cal_dir), calibration=None, ack_every=8,
                                  hold_margin=hold_margin)
        self.svc = JammingDetector(self.net.bus("jamming_detector", self.clock), self.stop, args)
        self.svc.setup()
        self.driver = self.net.bus("arm_driver", self.clock)
        self.ft = self.net.bus("ft_reader", self.clock)
        self.pub_cmd = self.driver.publisher("rake_cmd")
        self.pub_state = self.driver.publisher("probe_state")
        self.pub_wrench = self.ft.publisher("wrench")
        self.seq = 0

    def start_rake(self, rake_id: int, mv: float = 0.5) -> None:
        self.pub_cmd.put(RakeCommand(rake_id=rake_id, start=(0.1, 0.1), goal=(0.3, 0.1), mv=mv))
        self.pub_state.put(ProbeState(x=0.1, y=0.1, z=-0.04, state=RakeState.PENETRATING, rake_id=rake_id))
        self.pub_state.put(ProbeState(x=0.1, y=0.1, z=-0.04, state=RakeState.RAKING, rake_id=rake_id))

    def end_rake(self, rake_id: int) -> None:
        self.pub_state.put(ProbeState(x=0.2, y=0.1, z=-0.04, state=RakeState.STOPPED, rake_id=rake_id))

    def sample(self, f_xy: float, rake_id: int | None, wait_refit: bool = True) -> None:
        self.clock.tick(1 / FS)
        self.seq += 1
        self.pub_wrench.put(WrenchSample(fx=f_xy, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0, f_xy=f_xy,
                                         sample_ns=self.clock.now_ns(), sensor_seq=self.seq, tared=True,
                                         rake_id=rake_id))
        rake = self.svc.core.rake
        if wait_refit and rake is not None and rake.in_flight:
            wait_until(lambda: self.svc.core._landed is not None, 60.0, what="the refit to land")

    def keys(self, *names: str) -> list[tuple[int, str]]:
        """(log index, topic name) of every message on these topics, in publication order."""
        out = []
        for i, (key, _payload) in enumerate(self.net.log):
            for n in names:
                if T.topic(n).matches(key):
                    out.append((i, n))
        return out

    def close(self) -> None:
        self.stop.set()
        self.svc.close()


@pytest.fixture
def cal_dir(tmp_path):
    small_calibration().save(tmp_path / "sand.json")
    return tmp_path


@pytest.fixture
def harness(cal_dir):
    h = Harness(cal_dir)
    yield h
    h.close()


def trace(n: int, mv: float = 0.5, seed: int = 1, **kw):
    return synthetic_trace(n, period_prior_samples(0.02, 0.01, mv, FS), FS, seed=seed, **kw).f_xy


def test_refuses_to_arm_without_a_calibration(tmp_path):
    h = Harness(tmp_path)          # empty folder: no sand.json
    try:
        hb = h.svc.heartbeat()
        assert hb.ready is False
        assert "no calibration for material 'sand'" in hb.detail and "grains calibrate" in hb.detail
        status = h.net.messages("detector_status")[-1]
        assert status.armed is False and "not armed" in status.reason
        assert h.net.messages("calibration") == []
        # a rake the arm should not have started is not scored
        h.start_rake(1)
        for x in trace(50):
            h.sample(float(x), 1)
        assert h.svc.core.rake is None and h.net.messages("stop") == []
        assert h.net.messages("flow_ack")[-1].last_seq == 48      # acks still flow (every 8 samples)
    finally:
        h.close()


def test_refuses_a_calibration_of_another_material(tmp_path):
    small_calibration("soybean").save(tmp_path / "sand.json")
    h = Harness(tmp_path)
    try:
        assert h.svc.heartbeat().ready is False
        assert "is for 'soybean'" in h.svc.heartbeat().detail
    finally:
        h.close()


def test_arms_with_a_calibration_and_publishes_it(harness):
    hb = harness.svc.heartbeat()
    assert hb.ready is True and "armed" in hb.detail
    info = harness.net.messages("calibration")[-1]
    assert info.material == "sand" and info.threshold == 6.0 and info.train_window == WINDOW
    harness.start_rake(1)
    assert len(harness.net.messages("calibration")) == 2        # again at the rake command


def test_stop_goes_out_before_the_alarm_on_a_jamming_ramp(harness):
    n = SKIP + WINDOW + 200
    x = trace(n, ramp_start=SKIP + WINDOW + 60, ramp_gain=3.0)
    harness.start_rake(7)
    for v in x:
        harness.sample(float(v), 7)
    order = harness.keys("stop", "alarm")
    assert [name for _i, name in order] == ["stop", "alarm"]
    stop = harness.net.messages("stop")[0]
    alarm = harness.net.messages("alarm")[0]
    assert stop.reason == REASON_ALARM and stop.rake_id == 7 and stop.header.source == "jamming_detector"
    # the alarm's z is the probe height (x, y, z: the latest probe state); its z-score is in the stop
    assert stop.trigger_seq == alarm.trigger_seq and stop.z == pytest.approx((alarm.f_xy - alarm.mu) / alarm.sigma)
    assert stop.trigger_seq > SKIP + WINDOW + 60
    assert stop.z > alarm.threshold == 6.0 and alarm.sigma > 0
    assert (alarm.x, alarm.y) == (0.1, 0.1) and alarm.z_score == stop.z and alarm.score > alarm.threshold
    assert harness.svc.counters["alarms"] == 1 and harness.svc.counters["behind_stops"] == 0
    statuses = harness.net.messages("detector_status")
    assert any(s.trained and s.refits >= 1 and s.rake_id == 7 for s in statuses)
    acks = harness.net.messages("flow_ack")
    assert acks and all(a.consumer == "jamming_detector" and a.stream == "wrench" for a in acks)
    assert acks[-1].last_seq <= harness.seq and harness.seq - acks[-1].last_seq < 8


def test_no_alarm_during_the_start_transient(harness):
    # static friction: +6 N decaying over ~2 s, far beyond anything the threshold would allow
    x = trace(SKIP + WINDOW + 50, transient=6.0, transient_tau=120)
    harness.start_rake(3)
    for i, v in enumerate(x):
        harness.sample(float(v), 3)
        if i < SKIP + WINDOW:
            assert harness.svc.core.rake.detector.prediction is None
    assert harness.net.messages("stop") == [] and harness.net.messages("alarm") == []
    assert harness.svc.core.rake.detector.prediction is not None     # trained after the transient


def test_detector_resets_at_every_rake(harness):
    harness.start_rake(1)
    x = trace(SKIP + WINDOW + 150, ramp_start=SKIP + WINDOW + 40, ramp_gain=3.0)
    for v in x:
        harness.sample(float(v), 1)
    assert [s.rake_id for s in harness.net.messages("stop")] == [1]
    first = harness.svc.core.rake.detector
    harness.end_rake(1)
    assert harness.svc.core.rake is None
    harness.start_rake(2, mv=0.3)
    rake = harness.svc.core.rake
    assert rake.rake_id == 2 and rake.detector is not first and rake.detector.prediction is None
    assert rake.config.period_prior_s * FS == pytest.approx(period_prior_samples(0.02, 0.01, 0.3, FS))
    assert "differs from the calibrated MV* 0.5" in harness.net.messages("detector_status")[-1].reason
    for v in trace(SKIP + WINDOW + 30, mv=0.3, seed=2):
        harness.sample(float(v), 2)
    assert [s.rake_id for s in harness.net.messages("stop")] == [1]     # nothing new in rake 2
    assert rake.detector.prediction is not None and rake.n_seen == SKIP + WINDOW + 30


def _first_prediction_then_stuck_refits(harness, rake_id: int):
    """A rake fed until its first prediction landed, then every refit held until `release` is set
    (a refit that does not land in time). Returns (trace, samples fed, release)."""
    harness.start_rake(rake_id)
    x = trace(SKIP + WINDOW + 3 * HORIZON)
    i = 0
    while harness.svc.core.rake.detector.prediction is None:
        harness.sample(float(x[i]), rake_id)
        i += 1
    det = harness.svc.core.rake.detector
    release = threading.Event()
    real_refit = det.refit

    def stuck_refit(window):
        release.wait(10.0)
        return real_refit(window)

    det.refit = stuck_refit
    return x, i, release


def test_fail_safe_stop_when_the_horizon_runs_out(harness):
    x, i, release = _first_prediction_then_stuck_refits(harness, 5)
    try:
        acks_before = len(harness.net.messages("flow_ack"))
        while not harness.net.messages("stop") and i < len(x):
            harness.sample(float(x[i]), 5, wait_refit=False)
            i += 1
        stop = harness.net.messages("stop")[-1]
        assert stop.reason == REASON_BEHIND and stop.rake_id == 5 and stop.z is None
        assert harness.net.messages("alarm") == []
        assert harness.svc.counters["behind_stops"] == 1
        # acks were held while the refit was late and the horizon nearly used up
        assert harness.svc.counters["acks_held"] >= 1
        stop_at = next(i for i, name in harness.keys("stop") if name == "stop")
        acks_before_stop = [T.topic("flow_ack").type.model_validate_json(p)
                            for k, p in harness.net.log[:stop_at] if T.topic("flow_ack").matches(k)]
        assert len(acks_before_stop) > acks_before and acks_before_stop[-1].last_seq < stop.trigger_seq - 8
        # after the stop the acks flow again, so the sim can carry out the halt
        assert harness.net.messages("flow_ack")[-1].last_seq == stop.trigger_seq
        assert "stopped: detector_behind" in harness.net.messages("detector_status")[-1].reason
    finally:
        release.set()


def test_held_acks_are_kept_alive_as_busy_at_the_acked_seq(harness):
    """A held sim sends no samples: the heartbeat tells the flow gate the detector is busy, not hung."""
    x, i, release = _first_prediction_then_stuck_refits(harness, 6)
    core = harness.svc.core
    try:
        harness.svc.heartbeat()
        assert not any(a.busy for a in harness.net.messages("flow_ack"))     # nothing held yet
        while not core._acks_held and not harness.net.messages("stop") and i < len(x):
            harness.sample(float(x[i]), 6, wait_refit=False)
            i += 1
        assert core._acks_held
        harness.svc.heartbeat()
        ack = harness.net.messages("flow_ack")[-1]
        assert ack.busy and ack.last_seq == core._acked_seq < core._last_seq
        # the rake ends (an operator's stop, say) while the fit is in flight: the sim goes at once
        harness.end_rake(6)
        ack = harness.net.messages("flow_ack")[-1]
        assert not ack.busy and ack.last_seq == core._last_seq and not core._acks_held
        n = len(harness.net.messages("flow_ack"))
        harness.svc.heartbeat()
        assert len(harness.net.messages("flow_ack")) == n       # nothing held, nothing to say
    finally:
        release.set()


# --- calibration upload ------------------------------------------------------------------------------------
def _upload(h: Harness, data: dict, material: str = "sand", upload_id: int = 1) -> None:
    h.net.bus("ground").publisher("calibration_cmd").put(
        CalibrationUpload(upload_id=upload_id, material=material, calibration=data, requester="test"))


def test_an_uploaded_calibration_is_saved_armed_and_published(tmp_path):
    h = Harness(tmp_path)                  # no sand.json: not armed
    try:
        assert h.svc.heartbeat().ready is False
        cal = small_calibration()
        cal.threshold = 7.5
        _upload(h, cal.to_dict())
        assert h.svc.heartbeat().ready is True and "threshold 7.50" in h.svc.heartbeat().detail
        saved = Calibration.load(tmp_path / "sand.json")
        assert saved.to_dict() == cal.to_dict()
        assert not [p for p in tmp_path.iterdir() if p.name != "sand.json"]      # no temporary left
        info = h.net.messages("calibration")[-1]
        assert info.material == "sand" and info.threshold == 7.5
        status = h.net.messages("detector_status")[-1]
        assert status.armed and status.upload.startswith("calibration upload 1 from test accepted")
        h.start_rake(1)                    # the next rake scores with it
        assert h.svc.core.rake.config.threshold == 7.5
    finally:
        h.close()


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d.update(material="soybean"), "is for material 'soybean'"),
    (lambda d: d.update(threshold="high"), "threshold must be a number"),
    (lambda d: d.update(threshold=float("inf")), "threshold must be"),      # JSON null
    (lambda d: d.update(version=7), "unsupported calibration version 7"),
    (lambda d: d.pop("horizon"), "bad fields"),
    (lambda d: d.update(colour="red"), "bad fields"),
    (lambda d: d.update(train_window=5), "train_window must be an integer >= 10"),
    (lambda d: d.update(engine="magic"), "unknown engine 'magic'"),
    (lambda d: d.update(rows=[]), "no calibration rows"),
])
def test_a_bad_upload_is_rejected_and_the_calibration_in_force_stays(harness, cal_dir, mutate, why):
    before = (cal_dir / "sand.json").read_bytes()
    data = small_calibration().to_dict()
    data["threshold"] = 9.0
    mutate(data)
    _upload(harness, data, material="sand")
    status = harness.net.messages("detector_status")[-1]
    assert "calibration upload 1 from test rejected" in status.upload and why in status.upload, status.upload
    assert status.armed and harness.svc.heartbeat().ready
    assert harness.svc.core.calibration.threshold == 6.0 and harness.net.messages("calibration")[-1].threshold == 6.0
    assert (cal_dir / "sand.json").read_bytes() == before
    assert harness.svc.counters["uploads_rejected"] == 1


def test_an_upload_for_another_material_is_rejected(harness):
    _upload(harness, small_calibration("soybean").to_dict(), material="soybean")
    assert "this detector senses 'sand'" in harness.net.messages("detector_status")[-1].upload
    assert harness.svc.core.calibration.material == "sand"
