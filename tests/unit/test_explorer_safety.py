"""Safety rule: no penetration where an object is likely, rakes clipped before likely regions."""
import math

import numpy as np

from services.explorer import Explorer, ExplorerConfig, MapConfig, PresenceMap, Rake, RakeOutcome, SafetyPolicy
from services.explorer.oracle import OracleWorld, square

BOUNDS = ((0.0, 0.40), (0.0, 0.40))


def map_with_object(center=(0.2, 0.2), radius=0.03) -> PresenceMap:
    """Zeros everywhere except near `center`; 7s on a ring of proximity points around it."""
    m = PresenceMap(BOUNDS, MapConfig(max_zero_obs=300))
    g = np.stack(np.meshgrid(np.arange(0.0, 0.41, 0.02), np.arange(0.0, 0.41, 0.02)), -1).reshape(-1, 2)
    m.add_absence(g[np.hypot(*(g - center).T) > radius + 0.03])
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        m.add_presence((center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)))
    m.update()
    return m


def policy(m: PresenceMap, **kw) -> SafetyPolicy:
    s = SafetyPolicy(**kw)
    s.refresh(m)
    return s


def test_penetration_denied_where_object_likely_and_allowed_far_away():
    m = map_with_object()
    s = policy(m)
    assert m.mean_at((0.2, 0.2))[0] > s.likely_fraction * 7 or s.likely_mask[m.grid.index_of((0.2, 0.2))][0]
    for p in [(0.2, 0.2), (0.23, 0.2), (0.2, 0.17), (0.25, 0.25)]:
        v = s.check_penetration(p)
        assert not v.ok and v.reason
    assert s.check_penetration((0.05, 0.05)).ok
    assert s.check_penetration((0.35, 0.2)).ok
    assert not s.check_penetration((0.5, 0.2)).ok      # outside the search area


def test_penetration_denied_within_sensing_radius_of_likely_cells():
    m = map_with_object()
    s = policy(m)
    likely = s.likely_mask
    pts = m.grid.points()[likely.ravel()]
    edge_x = pts[:, 0].max()
    just_outside = (edge_x + 0.5 * s.sensing_radius, 0.2)
    assert not s.check_penetration(just_outside).ok
    assert s.check_penetration((edge_x + s.sensing_radius + 2 * m.grid.dx, 0.2)).ok


def test_shadow_denies_unexplored_points_ahead_of_an_alarm_only():
    m = PresenceMap(BOUNDS, MapConfig())
    m.add_presence((0.1, 0.2))
    m.update()
    s = policy(m, shadow_length=0.12)
    s.add_shadow((0.1, 0.2), (1.0, 0.0))
    assert not s.check_penetration((0.18, 0.2)).ok      # 8 cm ahead, unexplored
    assert "shadow" in s.check_penetration((0.18, 0.21)).reason
    assert s.check_penetration((0.3, 0.2)).ok          # beyond the shadow
    assert s.check_penetration((0.02, 0.2)).ok         # behind the alarm
    # once raked (zeros there), the shadow no longer applies
    m.add_absence([(x, y) for x in np.arange(0.16, 0.21, 0.01) for y in np.arange(0.17, 0.24, 0.01)])
    m.update()
    s.refresh(m)
    assert s.check_penetration((0.18, 0.2)).ok


def test_rake_clipped_before_a_likely_region_and_denied_when_heading_into_it():
    m = map_with_object()
    s = policy(m)
    goal = s.clip_rake((0.02, 0.2), (0.38, 0.2), "linear")
    assert goal is not None and goal[0] < 0.2
    axis, hit = s.swept_likely((0.02, 0.2), goal, "linear", 0.02)
    assert not hit.any()
    spiral_goal = s.clip_rake((0.02, 0.18), (0.38, 0.18), "spiral", 0.02)
    assert spiral_goal is not None and spiral_goal[0] <= goal[0] + 1e-9
    assert not s.swept_likely((0.02, 0.18), spiral_goal, "spiral", 0.02)[1].any()
    # a clear path is untouched
    assert s.clip_rake((0.02, 0.02), (0.38, 0.02), "linear") == (0.38, 0.02)
    # starting at the likely edge: leaving is allowed, heading in is denied
    likely_pts = m.grid.points()[s.likely_mask.ravel()]
    edge = tuple(likely_pts[np.argmax(likely_pts[:, 0])])
    assert s.clip_rake(edge, (0.38, edge[1]), "linear") is not None
    assert s.clip_rake(edge, (0.02, edge[1]), "linear") is None


def test_a_clipped_rake_clips_to_itself():
    # the explorer service re-checks every rake with the same clip before it sends it (runner.check_safe)
    m = map_with_object()
    s = policy(m)
    rng = np.random.default_rng(0)
    for _ in range(200):
        start, goal = tuple(rng.uniform(0.0, 0.4, 2)), tuple(rng.uniform(0.0, 0.4, 2))
        for kind in ("linear", "spiral"):
            once = s.clip_rake(start, goal, kind, 0.02)
            if once is not None:
                again = s.clip_rake(start, once, kind, 0.02)
                assert again is not None and math.dist(again, once) <= s.axis_step_m + 1e-9


def test_explorer_never_commands_an_unsafe_penetration_or_rake():
    brick = square((0.2, 0.22), 0.10)
    world = OracleWorld([brick])
    ex = Explorer(ExplorerConfig(bounds=((0.03, 0.37), (0.03, 0.37)), x_init=(0.04, 0.04), max_slides=8, seed=1,
                                 map=MapConfig(max_zero_obs=200)))
    for _ in range(40):
        a = ex.next_action()
        if not isinstance(a, Rake):
            break
        if a.penetrate_at is not None and a.penetrate_at != ex.config.x_init:
            assert ex.safety.check_penetration(a.penetrate_at).ok
        safe_goal = ex.safety.clip_rake(a.start, a.goal, a.kind, ex.config.cr)
        assert safe_goal is not None and math.dist(safe_goal, a.goal) < 0.01   # already within the safe part
        if a.penetrate_at is not None and not world.penetrate(a.penetrate_at):
            ex.report(RakeOutcome(False, False, a.penetrate_at))
            continue
        ex.report(world.rake(a.start, a.goal, a.kind))
    assert world.collisions == 0 and ex.collisions == 0
    assert len(ex.map.presence_points) >= 1


def test_swap_candidate_inside_the_shadow_is_pushed_out_of_it():
    ex = Explorer(ExplorerConfig(bounds=((0.0, 0.45), (0.0, 0.45)), x_init=(0.02, 0.02), max_slides=5, seed=0))
    ex.next_action()
    start, goal = (0.02, 0.10), (0.30, 0.10)   # the swap rake back sweeps y 0.06..0.10: inside the area
    ex._pending = Rake(start, goal, "spiral", penetrate_at=start)
    ex.report(RakeOutcome(True, True, (0.22, 0.10), [(x, 0.10) for x in np.arange(0.02, 0.215, 0.01)]))
    b = ex.next_action()
    assert isinstance(b, Rake) and b.reason == "swap after alarm"
    assert math.dist(b.penetrate_at, (0.22, 0.10)) >= ex.safety.shadow_length
    assert ex.safety.check_penetration(b.penetrate_at).ok


def spiral_samples(start, goal, cr=0.02, av=0.01, spacing=0.01) -> list[tuple[float, float]]:
    """Rod positions every ~`spacing` of path of a spiral rake (shared.trajectory's trochoid:
    circle of radius cr, centred cr left of the axis, advancing av per turn), like SimWorld's."""
    s, g = np.asarray(start, float), np.asarray(goal, float)
    length = float(np.hypot(*(g - s)))
    u = (g - s) / length
    left = np.array([-u[1], u[0]])
    theta = np.arange(0.0, 2 * np.pi * length / av, spacing / cr)
    along = av / (2 * np.pi) * theta + cr * np.sin(theta)
    rod = s + np.outer(along, u) + np.outer(cr * (1 - np.cos(theta)), left)
    return [(float(x), float(y)) for x, y in rod]


def test_blind_stretch_free_on_a_raked_band_even_beside_a_likely_region_not_beside_the_band():
    m = PresenceMap(BOUNDS, MapConfig(max_zero_obs=400))
    band = spiral_samples((0.05, 0.10), (0.30, 0.10))     # band y 0.10..0.14
    m.add_absence(band)
    m.add_raked_path(band)
    m.add_presence((0.20, 0.175))                                 # an object just above the band
    m.update()
    s = policy(m, blind_m=0.10)
    assert s.check_penetration((0.05, 0.10)).ok
    # re-raking the band: explored and free along its blind stretch, though within sensing range
    # of the likely region (the rod only occupies its band)
    assert s.blind_stretch_free((0.05, 0.10), (0.30, 0.10), "spiral", 0.02)
    # reversed along the same band: its loops fall between the old ones, where the old rod's discs
    # (loops 1 cm apart, rod 1 cm wide) leave slivers unswept: not known free under the disc rule
    assert not s.blind_stretch_free((0.30, 0.14), (0.05, 0.14), "spiral", 0.02)
    # beside the band: the GP variance is low there, but the rod has never been there
    assert not s.blind_stretch_free((0.05, 0.135), (0.30, 0.135), "spiral", 0.02)
    assert not s.blind_stretch_free((0.05, 0.08), (0.30, 0.08), "spiral", 0.02)


def test_after_a_first_rake_alarm_the_explorer_rakes_again_along_the_explored_first_band():
    """cassia stall: the swap candidates all begin on unexplored ground, so the restart must find
    the rake whose blind stretch lies on the first rake's band."""
    x_init, goal = (0.02, 0.05), (0.38, 0.05)
    ex = Explorer(ExplorerConfig(bounds=BOUNDS, x_init=x_init, seed=3, map=MapConfig(max_zero_obs=300)),
                  SafetyPolicy(blind_m=0.06))
    first = ex.next_action()
    stop = (0.25, 0.05)
    samples = spiral_samples(x_init, stop)
    ex._pending = Rake(x_init, goal, "spiral", penetrate_at=x_init, reason="first goal (test)")
    ex.report(RakeOutcome(penetrated=True, alarm=True, stop_xy=stop, path_xy_samples=samples, heading=(1.0, 0.0)))
    assert isinstance(first, Rake)
    for _ in range(10):          # failed swap penetrations would step; none may end the run
        action = ex.next_action()
        assert isinstance(action, Rake), action
        if ex.safety.blind_stretch_free(action.start, action.goal, action.kind, ex.config.cr):
            break
        ex.report(RakeOutcome(penetrated=False, alarm=False, stop_xy=action.penetrate_at))
    else:
        raise AssertionError("no rake with its blind stretch on explored ground")
    assert ex.safety.check_penetration(action.penetrate_at).ok
    assert ex.safety.clip_rake(action.start, action.goal, action.kind, ex.config.cr) is not None
    assert math.hypot(action.start[1] - x_init[1], 0) < 0.04      # starts on the first band


# -- the free margin (ground between the search area and the container walls) ---------------------
AREA = ((0.09, 0.40), (0.09, 0.38))
FRAME = ((0.01, 0.48), (0.01, 0.46))      # a 49 x 47 cm container, 1 cm wall clearance


def test_free_margin_admits_penetration_and_a_blind_run_up_outside_the_search_area_only():
    m = PresenceMap(AREA, MapConfig(max_zero_obs=300))
    m.update()
    blind = 0.035
    s = policy(m, blind_m=blind, free_frame=FRAME)
    without = policy(m, blind_m=blind)
    assert s.check_penetration((0.03, 0.20)).ok and not without.check_penetration((0.03, 0.20)).ok
    assert not s.check_penetration((0.005, 0.20)).ok           # beyond the wall clearance
    # 6 cm of run-up in the margin covers the blind stretch (3.5 cm of advance, the rod's loops
    # reaching CR = 2 cm further): the rake is scored when the rod enters the area
    goal = s.clip_rake((0.03, 0.20), (0.35, 0.20), "spiral", 0.02)
    assert goal is not None and math.dist(goal, (0.35, 0.20)) < 0.006
    assert without.clip_rake((0.03, 0.20), (0.35, 0.20), "spiral", 0.02) is None
    # a run-up shorter than the blind stretch is denied: the detector would be blind in the area
    assert s.clip_rake((0.05, 0.20), (0.35, 0.20), "spiral", 0.02) is None


def test_a_rake_that_entered_the_search_area_may_not_leave_it_into_the_margin():
    m = PresenceMap(AREA, MapConfig(max_zero_obs=300))
    m.update()
    s = policy(m, free_frame=FRAME)
    goal = s.clip_rake((0.20, 0.20), (0.20, 0.45), "spiral", 0.02)   # heading for the wall
    assert goal is not None and goal[1] <= AREA[1][1] + 1e-9


def test_explorer_restarts_from_the_free_margin_towards_unexplored_ground():
    cfg = ExplorerConfig(bounds=AREA, x_init=(0.10, 0.10), max_slides=6, seed=1,
                         container=((0.0, 0.49), (0.0, 0.47)), map=MapConfig(max_zero_obs=300))
    ex = Explorer(cfg, SafetyPolicy(blind_m=0.035))
    assert np.allclose(ex.safety.free_frame, ((0.01, 0.48), (0.01, 0.46)))
    first = ex.next_action()
    ex.report(RakeOutcome(penetrated=True, alarm=True, stop_xy=_towards(first.start, first.goal, 0.08),
                          path_xy_samples=[_towards(first.start, first.goal, d) for d in np.arange(0.0, 0.08, 0.01)]))
    starts = []
    for _ in range(6):
        a = ex.next_action()
        if not isinstance(a, Rake):
            break
        starts.append(a.penetrate_at or a.start)
        assert ex.safety.check_penetration(a.penetrate_at).ok if a.penetrate_at else True
        ex.report(RakeOutcome(penetrated=True, alarm=False, stop_xy=a.goal,
                              path_xy_samples=[_towards(a.start, a.goal, d)
                                               for d in np.arange(0.0, math.dist(a.start, a.goal), 0.01)]))
    assert any(not (AREA[0][0] <= p[0] <= AREA[0][1] and AREA[1][0] <= p[1] <= AREA[1][1]) for p in starts)
    # no rake is planned twice
    ends = [(tuple(np.round(p[0], 3)), tuple(np.round(p[-1], 3))) for p in ex.paths]
    assert len(set(ends)) == len(ends)


def _towards(a, b, d):
    u = np.subtract(b, a) / math.dist(a, b)
    return (float(a[0] + d * u[0]), float(a[1] + d * u[1]))


def test_an_alarm_keeps_its_stop_to_presence_segment_likely_for_rakes_whatever_the_mean():
    # a map whose mean is low at the stop (here: zeros only, as the rake's own zeros and others' can
    # make it); the capsule alone must keep the stop -> presence segment out of every rake's band
    m = PresenceMap(BOUNDS, MapConfig(max_zero_obs=300))
    g = np.stack(np.meshgrid(np.arange(0.0, 0.41, 0.02), np.arange(0.0, 0.41, 0.02)), -1).reshape(-1, 2)
    m.add_absence(g)
    m.update()
    s = policy(m)
    j, i = m.grid.index_of((0.2, 0.2))
    assert not s.likely_mask[j[0], i[0]]                 # the mean alone: the stop looks free
    crossing = s.clip_rake((0.2, 0.02), (0.2, 0.38), "linear")
    assert crossing == (0.2, 0.38)                        # a rake straight across the stop passes
    s.add_capsule((0.2, 0.2), (0.224, 0.2))
    s.refresh(m)
    assert s.likely_mask[j[0], i[0]]
    assert s.likely_mask[m.grid.index_of((0.212, 0.208))][0]   # within 1 cm of the segment
    assert not s.likely_mask[m.grid.index_of((0.212, 0.215))][0]
    clipped = s.clip_rake((0.2, 0.02), (0.2, 0.38), "linear")
    assert clipped is not None and clipped[1] < 0.2 - s.alarm_capsule_m + 1e-9
    off = policy(m, alarm_capsule_m=0.0)
    off.capsules.append(((0.2, 0.2), (0.224, 0.2)))
    off.refresh(m)
    assert off.clip_rake((0.2, 0.02), (0.2, 0.38), "linear") == (0.2, 0.38)
