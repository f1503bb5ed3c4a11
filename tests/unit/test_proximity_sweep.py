"""The per-material, per-MV proximity sweep's bookkeeping: Wilson intervals, cell figures, MV choice,
resumable rows. (tests/smoke/test_benches.py runs the sweep itself at its --quick size.)"""
from __future__ import annotations

import json
import math

import pytest

from services.jamming_detector.calibration import Calibration
from services.tools.bench.proximity_sweep import _key, _mvs_of, _read_rows, format_table, summarise_cell, wilson
from tests.helpers import REPO


def test_wilson_interval_known_values():
    lo, hi = wilson(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.0370, abs=2e-4)
    lo, hi = wilson(5, 100)
    assert lo == pytest.approx(0.0215, abs=2e-4) and hi == pytest.approx(0.1118, abs=2e-4)
    lo, hi = wilson(100, 100)
    assert hi == 1.0 and lo == pytest.approx(0.9630, abs=2e-4)
    assert wilson(0, 0) is None


def _row(with_object, stopped, contact=False, gap=None, jam=0.0, trial=0, held=2.0):
    return {"material": "sand", "mv": 0.4, "trial": trial, "with_object": with_object, "threshold": 4.5,
            "stopped": stopped, "contact": contact, "broken": False, "gap_at_end_m": gap, "jam_at_end": jam,
            "scored_samples": 1500, "max_held_score": held, "blind_cm": 11.0, "cpu_s": 1.0, "first_scored": 2500}


def test_cell_summary_counts_and_targets():
    rows = ([_row(True, True, gap=0.02, jam=0.3, trial=k) for k in range(8)]
            + [_row(True, True, gap=0.09, jam=0.0, trial=8),          # an early false alarm: stopped, no precursor
               _row(True, False, contact=True, gap=-0.001, jam=0.9, trial=9)]
            + [_row(False, k == 0, trial=k, held=5.0 if k == 0 else 2.0) for k in range(10)])
    c = summarise_cell(rows, "sand")
    assert c["object_rakes"] == 10 and c["stopped_before_contact"] == 9 and c["collisions"] == 1
    assert c["stops_without_precursor"] == 1
    assert c["gap_cm_median"] == pytest.approx(2.0) and c["paper_gap_cm_median"] == 4.2
    assert c["false_alarms"] == 1 and c["false_alarm_rate"] == pytest.approx(0.1)
    assert c["false_alarm_ci95"] == pytest.approx(wilson(1, 10))
    assert c["targets"] == {"stop_before_contact_ge_97pct": False, "false_alarms_le_5pct": False,
                            "median_gap_ge_paper": False}
    lines = format_table({"sand": {"0.4": c}})
    assert len(lines) == 3 and lines[1].startswith("sand")


def test_every_calibrated_mv_or_a_choice():
    cal = Calibration.load(REPO / "deploy" / "calibration" / "sand.json")
    assert _mvs_of(cal, None) == [r.mv for r in cal.rows]
    assert _mvs_of(cal, ["star"]) == [cal.mv_star]
    assert _mvs_of(cal, ["star", "0.2"]) == sorted({cal.mv_star, 0.2})
    with pytest.raises(ValueError):
        _mvs_of(cal, ["0.25"])


def test_rows_file_round_trip(tmp_path):
    path = tmp_path / "rows.jsonl"
    rows = [_row(True, True, gap=0.02, jam=0.3), _row(False, False)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    done = _read_rows(path)
    assert set(done) == {_key(r) for r in rows}
    key = next(iter(done))
    assert math.isclose(key[4], 4.5)                    # the threshold is part of a rake's identity
    assert math.isclose(key[5], 0.01)                   # and the spiral radius (rows without one: 1 cm)
    assert _key(dict(rows[0], cr=0.02)) != _key(rows[0])


def test_rows_are_the_same_rake_only_with_the_same_score_window_and_blind_stretch():
    # object-free rakes run open loop (threshold inf): a recalibrated row with a wider median (the
    # heavy-tail rule) or a warm start must not reuse the old rows' held scores
    from services.tools.bench.proximity_sweep import LEGACY_SCORE_WINDOW

    row = dict(_row(False, False), threshold=math.inf)
    legacy = _key(row)
    assert _key({**row, "score_window": LEGACY_SCORE_WINDOW}) == legacy      # rows before the field: median of 5
    assert _key({**row, "score_window": 17}) != legacy
    assert _key({**row, "first_scored": 220}) != legacy                       # a warm start's blind stretch


def test_open_loop_object_free_rows_and_the_evt_prediction():
    from services.jamming_detector.calibration import evt_threshold
    from services.jamming_detector.calibration import rake_alarm_probability
    from services.tools.bench.proximity_sweep import free_alarmed

    row = dict(_row(False, False, held=4.0), threshold=math.inf)
    assert free_alarmed(row, 3.9) and not free_alarmed(row, 4.0)
    cal = Calibration.load(REPO / "deploy" / "calibration" / "sand.json")
    tail = next(r.tail for r in cal.rows if r.mv == cal.mv_star)
    thr = evt_threshold(tail, 2000, 0.05)
    assert rake_alarm_probability(tail, thr, 2000) == pytest.approx(0.05, rel=1e-6)
    assert rake_alarm_probability(tail, thr, 4000) > 0.05


def test_each_object_free_rake_is_judged_at_its_own_commands_threshold():
    rows = [dict(_row(False, False, trial=k, held=4.8), threshold=math.inf) for k in range(4)]
    c = summarise_cell(rows, "sand", 4.5)
    assert c["false_alarms"] == 4
    c = summarise_cell(rows, "sand", 4.5, free_thresholds={0: 5.0, 1: 5.0})      # two longer commands
    assert c["false_alarms"] == 2 and c["rake_threshold_range"] == [4.5, 5.0]


def test_a_rake_runs_at_the_threshold_the_detector_service_sets_for_its_command():
    from services.tools.bench.proximity import ONLINE_CR, Task, service_threshold
    from services.tools.bench.proximity_sweep import cell_seed

    path = REPO / "deploy" / "calibration" / "sand.json"
    cal = Calibration.load(path)

    def thr(mv, with_object):
        t = Task("sand", "grains", 0, with_object, cell_seed(1000, "sand", mv, 0, with_object), mv, "spiral",
                 math.inf, str(path), cr=ONLINE_CR)
        return service_threshold(cal, t)
    # at MV 0.2 the commanded rake scores more than the file's rake_span: the per-rake rate needs more
    assert thr(0.2, True) > cal.threshold_for(0.2)
    # the object rake's command runs past the cylinder, longer than the object-free one's
    assert thr(0.2, True) >= thr(0.2, False) >= cal.threshold_for(0.2)
    # at MV 0.7 the rakes score fewer than rake_span samples: the row's own threshold
    assert thr(0.7, True) == pytest.approx(cal.threshold_for(0.7))
