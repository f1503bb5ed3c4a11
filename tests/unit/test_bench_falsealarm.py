"""`grains bench falsealarm`'s bookkeeping: the rakes, metres, confidence intervals and the comparison."""
import pytest

from services.tools.bench import falsealarm as fa


def test_lanes_refill_the_container_every_six_rakes():
    rakes = fa.lanes(8, 0.25, seed=3)
    assert [r["bed_seed"] for r in rakes] == [3] * 6 + [4] * 2
    assert [r["new_fill"] for r in rakes] == [True] + [False] * 5 + [True, False]
    assert all(r["goal"][0] - r["start"][0] == pytest.approx(0.25) and r["goal"][1] == r["start"][1] for r in rakes)
    with pytest.raises(ValueError):
        fa.lanes(1, 0.5, seed=0)


def test_advance_is_one_av_per_revolution():
    from shared.trajectory import FS_FT_HZ, period_prior_samples

    rev_s = period_prior_samples(fa.CR, fa.AV, 0.2, FS_FT_HZ) / FS_FT_HZ
    assert fa.advance_m(3 * rev_s, 0.2) == pytest.approx(3 * fa.AV)


def test_rows_count_only_detector_stops_as_false_alarms():
    rake = fa.lanes(1, 0.25, seed=0)[0]
    done = fa._row(rake, "reached_goal", 0.0, 0.2, blind_m=0.05, threshold=7.8)
    assert (done["advance_m"], done["scored_m"], done["false_alarm"]) == (0.25, 0.2, False)
    from shared.trajectory import FS_FT_HZ, period_prior_samples

    rev_s = period_prior_samples(fa.CR, fa.AV, 0.2, FS_FT_HZ) / FS_FT_HZ
    alarm = fa._row(rake, "stopped_by_detector", 8 * rev_s, 0.2, blind_m=0.05, threshold=7.8)
    assert alarm["false_alarm"] and alarm["advance_m"] == pytest.approx(0.08) and alarm["scored_m"] == pytest.approx(0.03)
    behind = fa._row(rake, "detector_behind", 8 * rev_s, 0.2, blind_m=0.05, threshold=None)
    figs = fa.side_figures([done, alarm, behind])
    assert figs["false_alarms"] == 1 and figs["other_stops"] == ["detector_behind"]
    assert figs["metres_raked"] == pytest.approx(0.41) and figs["per_rake"] == pytest.approx(1 / 3, abs=1e-4)


def test_confidence_intervals():
    lo, hi = fa.poisson_ci(0, 2.0)
    assert lo == 0.0 and hi == pytest.approx(3.689 / 2.0, abs=1e-3)      # the exact 0-count upper bound
    lo, hi = fa.poisson_ci(10, 1.0)
    assert lo == pytest.approx(4.795, abs=1e-3) and hi == pytest.approx(18.39, abs=1e-2)
    lo, hi = fa.binomial_ci(1, 20)
    assert lo == pytest.approx(0.0013, abs=1e-4) and hi == pytest.approx(0.2487, abs=1e-4)
    assert fa.binomial_ci(0, 0) == (None, None)


def test_compare_same_and_different_rates():
    same = fa.compare({"false_alarms": 10, "metres_scored": 2.0}, {"false_alarms": 10, "metres_scored": 2.0})
    assert same["rate_ratio_live_over_inprocess"] == 1.0 and same["p_value_same_rate"] > 0.9
    diff = fa.compare({"false_alarms": 30, "metres_scored": 2.0}, {"false_alarms": 5, "metres_scored": 2.0})
    assert diff["p_value_same_rate"] < 0.001
    assert fa.compare({"false_alarms": 0, "metres_scored": 1.0}, {"false_alarms": 0, "metres_scored": 1.0}) == \
        {"rate_ratio_live_over_inprocess": None, "p_value_same_rate": 1.0}
