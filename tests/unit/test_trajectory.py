"""shared.trajectory: the eq. S2 prior (paper Table S2) and waypoint kinematics."""
import math

import numpy as np
import pytest

from shared.trajectory import (V0_M_S, TrajectorySpec, period_prior, period_prior_samples,
                               revolution_length_m, speed_m_s, waypoints)

TABLE_S2_PRIOR = {0.2: 439, 0.3: 293, 0.4: 220, 0.5: 176, 0.6: 146, 0.7: 125}


@pytest.mark.parametrize("mv,expected", sorted(TABLE_S2_PRIOR.items()))
def test_table_s2_prior_row(mv, expected):
    assert abs(period_prior_samples(0.02, 0.01, mv) - expected) <= 1.0
    assert abs(period_prior(0.02, 0.01, mv)["period_samples"] - expected) <= 1


def test_revolution_length_limits():
    # AV -> 0: a circle; the trochoid is always longer than the circle
    assert revolution_length_m(0.02, 1e-6) == pytest.approx(2 * math.pi * 0.02, rel=1e-4)
    assert revolution_length_m(0.02, 0.01) > 2 * math.pi * 0.02


@pytest.mark.parametrize("kind", ["spiral", "linear"])
@pytest.mark.parametrize("mv", [0.2, 0.7])
def test_waypoints_constant_speed_and_reach_goal(kind, mv):
    # 6 cm = a whole number of revolutions, so the spiral also ends on the goal
    spec = TrajectorySpec(kind=kind, start=(0.1, 0.2), goal=(0.148, 0.236), mv=mv)
    wp = waypoints(spec)
    v = speed_m_s(mv)
    assert v == pytest.approx(V0_M_S * mv)
    dt = np.diff(wp.t_s)
    step_speed = np.hypot(np.diff(wp.x_m), np.diff(wp.y_m)) / dt
    assert np.allclose(step_speed[:-1], v, rtol=0.01)
    assert np.allclose(np.hypot(wp.vx_m_s[:-1], wp.vy_m_s[:-1]), v, rtol=1e-3)
    assert wp.vx_m_s[-1] == 0.0 and wp.vy_m_s[-1] == 0.0
    assert math.dist((wp.x_m[-1], wp.y_m[-1]), spec.goal) < 1e-3
    assert wp.progress[-1] == pytest.approx(1.0, abs=1e-3)


def test_spiral_revolution_time_matches_prior():
    spec = TrajectorySpec(kind="spiral", start=(0.0, 0.0), goal=(0.05, 0.0), mv=0.4)
    wp = waypoints(spec)
    revolutions = 0.05 / 0.01
    assert wp.duration_s * 62.5 / revolutions == pytest.approx(period_prior_samples(0.02, 0.01, 0.4), rel=1e-3)
    # the spiral sweeps 2 CR to the left of the start->goal line, never to the right
    assert wp.y_m.max() == pytest.approx(0.04, abs=1e-4) and wp.y_m.min() > -1e-9
