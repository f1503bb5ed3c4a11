"""`grains bench proximity` at its tiniest (1 trial, sand): it completes and reports every figure.
Behaviour only: the bench reports figures, it never asserts them."""
from __future__ import annotations

import argparse

import pytest

from services.tools.bench.proximity import METHODS, bench_proximity
from tests.helpers import REPO


@pytest.mark.timeout(900)      # a few minutes of rakes on a loaded 2-core machine
def test_tiny_proximity_bench_completes_with_all_fields(tmp_path):
    args = argparse.Namespace(trials=1, materials=["sand"], quick=False, plots=str(tmp_path),
                              calibration_dir=str(REPO / "deploy" / "calibration"), seed=1000, workers=1)
    out = bench_proximity(args)
    per = out["per_material"]["sand"]
    for method in METHODS:
        s = per[method]
        assert s["object_rakes"] == 1 and s["object_free_rakes"] == 1
        for key in ("stop_before_contact", "collisions", "rod_broken", "stops_without_precursor", "range_cm_median",
                    "range_cm_iqr", "false_alarm_rate", "mv", "threshold"):
            assert key in s
    for method in ("grains", "grains_nonopt", "grains_linear"):
        assert per[method]["observe_us_per_sample"] > 0 and per[method]["refit_ms_median"] > 0
    assert per["adaptive_ratio"] > 1.0
    assert (tmp_path / "proximity_sand.png").stat().st_size > 0
    assert set(out["targets"]["sand"]) == {"grains_stop_before_contact_ge_95pct", "grains_false_alarms_le_5pct",
                                          "fixed_collides_where_grains_does_not",
                                          "grains_warns_earlier_than_adaptive"}


def test_sweep_rows_are_the_same_rake_only_with_the_same_score_window_and_blind_stretch():
    # object-free rakes run open loop (threshold inf): a recalibrated row with a wider median (the
    # heavy-tail rule) or a warm start must not reuse the old rows' held scores
    from services.tools.bench.proximity_sweep import LEGACY_SCORE_WINDOW, _key

    row = {"material": "soybean", "mv": 0.2, "trial": 3, "with_object": False, "threshold": float("inf"),
           "cr": 0.01, "first_scored": 2500}
    legacy = _key(row)
    assert _key({**row, "score_window": LEGACY_SCORE_WINDOW}) == legacy      # rows before the field: median of 5
    assert _key({**row, "score_window": 17}) != legacy
    assert _key({**row, "first_scored": 220}) != legacy                       # a warm start's blind stretch
