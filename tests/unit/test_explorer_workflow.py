"""Workflow rules of the BPES explorer (paper fig. S4 / text S8), driven by scripted outcomes."""
import math

import numpy as np
import pytest

from services.explorer import Done, Explorer, ExplorerConfig, MapConfig, Rake, RakeOutcome, SafetyPolicy

BOUNDS = ((0.05, 0.44), (0.05, 0.42))
X_INIT = (0.06, 0.06)


def make(max_slides=10, safety=None, **kw) -> Explorer:
    cfg = ExplorerConfig(bounds=BOUNDS, x_init=X_INIT, max_slides=max_slides, seed=3,
                         map=MapConfig(max_zero_obs=150), **kw)
    return Explorer(cfg, safety)


def samples(a, b, spacing=0.01):
    n = max(1, int(math.dist(a, b) / spacing))
    return [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(n + 1)]


def reached(action: Rake) -> RakeOutcome:
    return RakeOutcome(True, False, action.goal, samples(action.start, action.goal))


def alarm_at(action: Rake, fraction: float) -> tuple[RakeOutcome, tuple]:
    stop = tuple(np.add(action.start, fraction * np.subtract(action.goal, action.start)))
    return RakeOutcome(True, True, stop, samples(action.start, stop)), stop


def failed(action: Rake) -> RakeOutcome:
    return RakeOutcome(False, False, action.penetrate_at)


def along(p, a, b) -> float:
    """Signed position of p on the line a->b (0 at a, 1 at b) and its distance off the line."""
    d = np.subtract(b, a)
    t = float(np.dot(np.subtract(p, a), d) / np.dot(d, d))
    off = float(np.hypot(*(np.subtract(p, a) - t * d)))
    return t, off


def test_first_rake_penetrates_at_x_init_towards_a_random_goal():
    ex = make()
    a = ex.next_action()
    assert isinstance(a, Rake) and a.kind == "spiral"
    assert a.penetrate_at == X_INIT and a.start == X_INIT
    assert math.dist(a.start, a.goal) >= ex.config.min_first_goal_m - 1e-9
    assert ex.map.in_bounds(a.goal)
    assert ex.next_action() == a   # pure: asking twice does not advance the machine


def test_goal_reached_continues_from_current_position_without_penetration():
    ex = make()
    a = ex.next_action()
    ex.report(reached(a))
    b = ex.next_action()
    assert isinstance(b, Rake) and b.penetrate_at is None
    assert b.start == a.goal
    assert ex.slides_done == 1


def test_absence_every_cm_and_presence_at_alarm_stop():
    ex = make()
    a = ex.next_action()
    outcome, stop = alarm_at(a, 0.6)
    ex.report(outcome)
    pts, y = ex.map.observations()
    zeros, sevens = pts[y == 0], pts[y == 7]
    assert np.allclose(sevens, [stop])
    # one 0 per 1 cm cell of raking; nothing recorded as absent within 5 mm of the stop
    expected = len({(math.floor(x / 0.01), math.floor(yy / 0.01)) for x, yy in outcome.path_xy_samples
                    if math.dist((x, yy), stop) > 0.005})
    assert len(zeros) == expected >= 0.6 * math.dist(a.start, a.goal) / 0.01 * 0.7
    assert np.min(np.hypot(*(zeros - np.asarray(stop)).T)) > 0.005
    assert ex.map.mean_at(stop)[0] > ex.map.mean_at(a.start)[0] + 2.0


def test_alarm_swaps_start_and_goal_and_penetrates_beyond_the_shadow():
    ex = make()
    a = ex.next_action()
    outcome, stop = alarm_at(a, 0.5)
    ex.report(outcome)
    b = ex.next_action()
    assert isinstance(b, Rake) and b.penetrate_at == b.start
    assert ex.x_p == pytest.approx(stop)
    # x_e lies on the ray x_p -> previous goal, at least shadow+sensing beyond x_p (or at the area edge)
    t, off = along(b.start, stop, a.goal)
    assert off < 1e-6 and t >= 1.0 - 1e-6 or not ex.map.in_bounds(b.start, margin=-1e-6)
    assert math.dist(b.start, stop) >= min(ex.safety.shadow_length, math.dist(stop, a.goal)) - 1e-6
    # it rakes back towards the previous start, over the alarm point's side
    t_goal, off_goal = along(b.goal, b.start, a.start)
    assert off_goal < 1e-6 and 0 < t_goal <= 1.0 + 1e-9
    assert ex.safety.check_penetration(b.start).ok


def test_failed_penetration_steps_x_e_towards_the_goal_then_returns_to_x_init():
    safety = SafetyPolicy(shadow_length=0.0)     # isolate the stepping rule from the shadow rule
    ex = make(safety=safety, restart="init", step_m=0.02, xp_range_m=0.04)
    ex.report(reached(ex.next_action()))         # leaves x_init area, no alarm yet
    a = ex.next_action()
    outcome, stop = alarm_at(a, 0.3)
    ex.report(outcome)
    b = ex.next_action()
    x_e0 = b.penetrate_at
    seen = [x_e0]
    for _ in range(200):
        ex.report(failed(b))
        b = ex.next_action()
        if b.penetrate_at is None or math.dist(b.penetrate_at, ex.config.x_init) < 1e-9:
            break
        step = math.dist(seen[-1], b.penetrate_at)
        assert step == pytest.approx(0.02, abs=1e-9) or step % 0.02 == pytest.approx(0, abs=1e-9)
        t_prev, _ = along(seen[-1], x_e0, a.start)
        t_new, off = along(b.penetrate_at, x_e0, a.start)
        assert t_new > t_prev and off < 1e-6    # moved towards the goal (old start), on the line
        seen.append(b.penetrate_at)
    assert b.penetrate_at == ex.config.x_init and b.reason.startswith("restart")
    assert len(seen) >= 2
    # every further step before x_p's range was skipped as unsafe (penetration or clipped rake)
    p = ex._step_towards_goal(seen[-1])
    while math.dist(p, stop) > 0.04:
        assert not (ex.safety.check_penetration(p).ok and ex.safety.clip_rake(p, a.start) is not None)
        p = ex._step_towards_goal(p)
    assert ex.slides_done == 2                                      # failed penetrations are no slides


def test_alarm_on_the_return_rake_restarts_from_a_safe_raked_point():
    ex = make()
    a = ex.next_action()
    outcome, _ = alarm_at(a, 0.5)
    ex.report(outcome)
    b = ex.next_action()
    outcome_b, _ = alarm_at(b, 0.3)
    ex.report(outcome_b)
    c = ex.next_action()
    assert isinstance(c, Rake) and c.reason.startswith("restart")
    assert c.penetrate_at == c.start and ex.safety.check_penetration(c.start).ok
    raked = [X_INIT] + [p for path in ex.paths for p in path]
    assert min(math.dist(c.start, p) for p in raked) < 1e-9       # a physically visited point
    assert ex.phase == "explore"


def test_slide_budget_counts_penetrated_rakes_only():
    ex = make(max_slides=3)
    for _ in range(3):
        a = ex.next_action()
        assert isinstance(a, Rake)
        ex.report(reached(a))
    assert isinstance(ex.next_action(), Done) and ex.slides_done == 3


def test_action_budget_bounds_endless_penetration_failures():
    ex = make(max_slides=2, max_actions_per_slide=3)
    for _ in range(100):
        a = ex.next_action()
        if isinstance(a, Done):
            break
        ex.report(failed(a) if a.penetrate_at is not None else reached(a))
    assert isinstance(ex.next_action(), Done)
    assert ex.actions_done <= 6


def test_report_without_pending_rake_is_an_error():
    ex = make(max_slides=1)
    ex.report(reached(ex.next_action()))
    assert isinstance(ex.next_action(), Done)
    with pytest.raises(RuntimeError):
        ex.report(RakeOutcome(True, False, (0.1, 0.1)))


def test_an_alarm_just_past_raked_ground_is_a_wake_alarm_with_less_confidence():
    ex = make()
    first = ex.next_action()
    out, _ = alarm_at(first, 0.5)
    ex.report(out)
    assert ex.wake_alarm == [False] and ex.map.presence_confidence == [1.0]
    # a rake whose rod ran along the first band in its last 3 cm: wake; one on fresh ground: not
    along_band = Rake(first.start, first.goal)
    stop = tuple(np.add(first.start, 0.3 * np.subtract(first.goal, first.start)))
    assert ex.left_raked_ground(along_band, RakeOutcome(True, True, stop, samples(first.start, stop)))
    fresh = Rake((0.40, 0.40), (0.40, 0.30))
    assert not ex.left_raked_ground(fresh, RakeOutcome(True, True, (0.40, 0.32), samples((0.40, 0.40), (0.40, 0.32))))
    w = ex.config.wake_confidence
    assert ex.alarm_confidence(RakeOutcome(True, True, (0.25, 0.25)), wake=True) == pytest.approx(w)


def test_agreeing_alarms_confirm_by_their_combined_confidence_and_weigh_it_in_the_outline():
    ex = make(container=((0.0, 0.49), (0.0, 0.47)))
    c = ex.config
    # two alarms 90 degrees apart, 3 cm apart: sure ones confirm at full weight
    for k, (stop, u) in enumerate((((0.19, 0.25), (1.0, 0.0)), ((0.25, 0.19), (0.0, 1.0)))):
        ex.map.add_presence(tuple(np.add(stop, np.multiply(u, 0.03))))
        ex.alarm_stops.append(stop)
        ex.alarm_headings.append(u)
        ex.wake_alarm.append(False)
    assert ex.outline_support() == {0: 1.0, 1: 1.0}
    strong = ex.estimate_mean().max()
    # two wake alarms: 1 - (1 - w)^2, a weaker blob
    w = c.wake_confidence
    ex.map._confidence[:] = [w, w]
    both = 1 - (1 - w) ** 2
    assert both >= c.confirm_support
    assert ex.outline_support() == {0: pytest.approx(both), 1: pytest.approx(both)}
    assert ex.estimate_mean().max() == pytest.approx(both * strong, rel=1e-6)
    # a wake alarm and a sure one: full weight; two barely-above-threshold wall alarms: nothing
    ex.map._confidence[:] = [w, 1.0]
    assert ex.outline_support() == {0: 1.0, 1: 1.0}
    ex.map._confidence[:] = [0.4, 0.4]
    assert ex.confirmed_presence() == []
    # one alarm alone is never confirmed, however sure
    one = make()
    one.map.add_presence((0.22, 0.25))
    one.alarm_stops.append((0.19, 0.25))
    one.alarm_headings.append((1.0, 0.0))
    one.wake_alarm.append(False)
    assert one.confirmed_presence() == []


def test_alarm_confidence_from_the_detector_margin_the_wake_and_the_wall():
    ex = make(container=((0.0, 0.49), (0.0, 0.47)), margin_floor=0.6)
    c = ex.config
    assert make().alarm_confidence(RakeOutcome(True, True, (0.25, 0.25), alarm_margin=1.0), False) == 1.0
    mid = (0.25, 0.25)
    conf = lambda xy, margin=None, wake=False: ex.alarm_confidence(RakeOutcome(True, True, xy, alarm_margin=margin), wake)
    assert conf(mid) == 1.0 and conf(mid, margin=c.full_margin) == 1.0 and conf(mid, margin=3.0) == 1.0
    assert conf(mid, margin=1.0) == pytest.approx(c.margin_floor)
    assert c.margin_floor < conf(mid, margin=(1 + c.full_margin) / 2) < 1.0
    # the wall: full beyond wall_influence_m, the wake's confidence within half of it
    assert conf((0.25, c.wall_influence_m + 0.001)) == 1.0
    assert conf((0.25, c.wall_influence_m / 2)) == pytest.approx(c.wake_confidence)
    assert c.wake_confidence < conf((0.25, 0.75 * c.wall_influence_m)) < 1.0
    assert conf((0.25, 0.01), margin=1.0, wake=True) == pytest.approx(c.margin_floor * c.wake_confidence ** 2)


def test_the_outline_moves_confirmed_7s_past_the_sensed_surface_and_the_map_keeps_them_there():
    from services.explorer.presence_map import half_level_radius

    ex = make(presence_offset_m=0.03)
    # an object at (0.25, 0.25) sensed from the left and from below, 3 cm before its surface
    for stop, u in (((0.19, 0.25), (1.0, 0.0)), ((0.25, 0.19), (0.0, 1.0))):
        start = tuple(np.subtract(stop, np.multiply(u, 0.10)))
        action = Rake(start, tuple(np.add(stop, np.multiply(u, 0.10))))
        ex._pending = action
        ex.report(RakeOutcome(True, True, stop, samples(start, stop), heading=u))
    assert ex.confirmed_presence() == [0, 1]
    r = half_level_radius(ex.config.map, 0.5)
    for p, q, u in zip(ex.map.presence_points, ex.outline_points(), ex.alarm_headings):
        assert np.allclose(np.subtract(q, p), np.multiply(u, r))
    assert np.allclose(ex.map.presence_points, [(0.22, 0.25), (0.25, 0.22)])   # EI and safety: the surface
    mask = ex.object_mask()
    j, i = ex.map.grid.index_of([(0.25, 0.25), (0.19, 0.25), (0.25, 0.19)])
    assert mask[j[0], i[0]] and not mask[j[1], i[1]] and not mask[j[2], i[2]]
    fixed = make(presence_offset_m=0.03, outline_extent_m=0.0)
    fixed.map, fixed.alarm_headings = ex.map, ex.alarm_headings
    assert np.allclose(fixed.outline_points(), ex.map.presence_points)


def test_outline_points_stop_half_way_to_ground_another_rake_has_raked():
    ex = make(presence_offset_m=0.03)
    # a small object bracketed from the left and from the right: the sensed surfaces coincide
    for stop, u in (((0.22, 0.25), (1.0, 0.0)), ((0.28, 0.25), (-1.0, 0.0))):
        start = tuple(np.subtract(stop, np.multiply(u, 0.10)))
        ex._pending = Rake(start, stop)
        ex.report(RakeOutcome(True, True, stop, samples(start, stop), heading=u))
    assert ex.confirmed_presence() == [0, 1]
    assert np.allclose(ex.map.presence_points, [(0.25, 0.25), (0.25, 0.25)])
    for (x, y) in ex.outline_points():       # not onto the other rake's path (the full 3.4 cm would)
        assert 0.225 < x < 0.275 and abs(y - 0.25) < 1e-9
    j, i = ex.map.grid.index_of((0.25, 0.25))
    assert ex.object_mask()[j[0], i[0]] and len(ex.outlines()) == 1


def test_alarms_meet_at_their_surfaces_or_where_they_put_the_object():
    ex = make(presence_offset_m=0.03)
    # the demo's pair: sensed surfaces 7 cm apart, headings diverging (outline points 12 cm apart)
    for stop, u in (((0.225, 0.172), (-0.49, 0.87)), ((0.184, 0.132), (0.995, -0.1))):
        n = math.hypot(*u)
        ex.map.add_presence(tuple(np.add(stop, np.multiply(u, 0.03 / n))))
        ex.alarm_stops.append(stop)
        ex.alarm_headings.append((u[0] / n, u[1] / n))
        ex.wake_alarm.append(False)
    surface, inner = ex.map.presence_points, ex.outline_points()
    assert math.dist(*surface) < 0.08 < math.dist(*inner)
    assert ex.confirmed_presence() == [0, 1]
    # from two sides of one object: surfaces 9 cm apart, outline points together
    two = make(presence_offset_m=0.03)
    for p, u in (((0.205, 0.25), (1.0, 0.0)), ((0.295, 0.25), (-1.0, 0.0))):
        two.map.add_presence(p)
        two.alarm_stops.append(tuple(np.subtract(p, np.multiply(u, 0.03))))
        two.alarm_headings.append(u)
        two.wake_alarm.append(False)
    assert math.dist(*two.map.presence_points) > 0.08 > math.dist(*two.outline_points())
    assert two.confirmed_presence() == [0, 1]


def test_until_outlines_ends_the_exploration_at_the_first_outline():
    """A "find it" mission: done as soon as the map holds an outline, not at the slide budget."""
    for until, expect_done in ((1, True), (0, False)):
        ex = make(presence_offset_m=0.03, until_outlines=until)
        for stop, u in (((0.22, 0.25), (1.0, 0.0)), ((0.28, 0.25), (-1.0, 0.0))):   # bracketed from two sides
            assert not isinstance(ex.next_action(), Done)
            start = tuple(np.subtract(stop, np.multiply(u, 0.10)))
            ex._pending = Rake(start, stop)
            ex.report(RakeOutcome(True, True, stop, samples(start, stop), heading=u))
        assert len(ex.outlines()) == 1 and ex.slides_done == 2 < ex.config.max_slides
        action = ex.next_action()
        assert isinstance(action, Done) == expect_done
        if expect_done:
            assert action.reason.startswith("outlined")
