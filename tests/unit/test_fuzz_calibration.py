"""Fuzz: calibration uploads (the detector's validate path: services/jamming_detector/
calibration_store.validate_calibration, then the service's upload handler on a FakeNetwork).
Mutated shipped calibrations: validation returns a usable Calibration or CalibrationRejected (one
line), never another exception; the service counts every upload as accepted or rejected, its
callback never raises, an accepted calibration builds a detector, and a detector restarted on what
an upload saved still starts."""
import argparse
import json
import tempfile
import threading
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.jamming_detector.calibration_store import CalibrationRejected, validate_calibration
from services.jamming_detector.main import JammingDetector
from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.messages import CalibrationUpload
from tests.fuzzing import SCALE, examples, mutated_json

REPO = Path(__file__).resolve().parents[2]
SHIPPED = {p.stem: json.loads(p.read_text()) for p in sorted((REPO / "deploy" / "calibration").glob("*.json"))}
WORK = Path(tempfile.mkdtemp(prefix="grains-fuzz-cal-"))


def _mutated(data, name):
    """A mutated calibration document (undecodable mutations are skipped: uploads are JSON objects)."""
    raw = data.draw(mutated_json(SHIPPED[name], max_mutations=3))
    try:
        return json.loads(raw)
    except ValueError:
        return None


@pytest.mark.timeout(300 * SCALE)
@examples(200)
@given(name=st.sampled_from(sorted(SHIPPED)), data=st.data())
def test_validation_accepts_a_usable_calibration_or_rejects_with_one_line(name, data):
    doc = _mutated(data, name)
    try:
        cal = validate_calibration(doc, name)
    except CalibrationRejected as exc:
        assert "\n" not in str(exc), str(exc)
        return
    cal.detector_config(cal.cr, cal.av, cal.mv_star)


def test_found_by_the_long_run_rows_must_be_what_the_detector_publishes():
    doc = json.loads(json.dumps(SHIPPED["sand"]))
    doc["rows"][0]["n_segments"] = {"refits": 3}      # accepted and saved before, then every start failed
    try:
        validate_calibration(doc, "sand")
    except CalibrationRejected as exc:
        assert "n_segments" in str(exc)
    else:
        raise AssertionError("a calibration the detector cannot publish was accepted")
    doc = json.loads(json.dumps(SHIPPED["sand"]))
    doc["rows"][0]["x\ny"] = 1                         # an unknown field with a newline in its name
    try:
        validate_calibration(doc, "sand")
    except CalibrationRejected as exc:
        assert "\n" not in str(exc)
    doc = json.loads(json.dumps(SHIPPED["sand"]))
    doc["engine"] = []                                  # unhashable: a TypeError escaped the validation
    with pytest.raises(CalibrationRejected, match="engine"):
        validate_calibration(doc, "sand")
    doc = json.loads(json.dumps(SHIPPED["sand"]))
    doc["rows"][0]["threshold_evt"] = []                # passed, then failed the detector's publish
    with pytest.raises(CalibrationRejected, match="threshold_evt"):
        validate_calibration(doc, "sand")
    doc = json.loads(json.dumps(SHIPPED["sand"]))
    doc["rows"][1]["tail"]["rate"] = "x"                # a row other than MV*'s scores rakes too
    with pytest.raises(CalibrationRejected, match="MV 0.3"):
        validate_calibration(doc, "sand")


class _Detector:
    def __init__(self, material: str):
        self.net = FakeNetwork()
        args = argparse.Namespace(material=material, calibration_dir=str(WORK / material), calibration=None,
                                  ack_every=8, hold_margin=30)
        self.svc = JammingDetector(self.net.bus("jamming_detector", ManualClock(1_000_000_000)),
                                   threading.Event(), args)
        self.svc.setup()
        self.pub = self.net.bus("operator").publisher("calibration_cmd")

    def close(self):
        self.svc.close()


@pytest.mark.timeout(300 * SCALE)
@examples(30)
@given(name=st.sampled_from(sorted(SHIPPED)), data=st.data())
def test_the_detector_counts_every_upload_and_never_raises(name, data):
    doc = _mutated(data, name)
    if not isinstance(doc, dict):
        doc = {"not": doc}
    det = _Detector(name)
    try:
        before = det.svc.counters.get("uploads_accepted", 0) + det.svc.counters.get("uploads_rejected", 0)
        det.pub.put(CalibrationUpload(upload_id=1, material=name, calibration=doc))
        after = det.svc.counters.get("uploads_accepted", 0) + det.svc.counters.get("uploads_rejected", 0)
        assert det.svc.bus.stats.callback_errors == 0
        assert after == before + 1
    finally:
        det.close()
    _Detector(name).close()      # whatever was saved, the detector still starts on it (no restart loop)
