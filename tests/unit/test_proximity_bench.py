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
