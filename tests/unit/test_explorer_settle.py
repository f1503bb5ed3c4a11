"""The BPES explorer never plans a rake that the arm's runner would refuse (runner.check_safe clips
the goal it is sent again). A clipped goal need not survive its own clip: the shorter rake samples
its swept band at other points (a demo's exploration failed on it). Here the safety's clip is a
scripted stand-in, so each rule is exercised exactly."""
import math

from services.explorer import Done, Rake
from services.explorer.runner import check_safe
from tests.unit.test_explorer_workflow import make, reached


class ShorterOnce:
    """The real clip, except that a rake ending within `band` of `spot` stops `cut` short of it."""

    def __init__(self, safety, spot, band=0.02, cut=0.03):
        self.real, self.spot, self.band, self.cut = safety.clip_rake, spot, band, cut

    def __call__(self, start, goal, kind="spiral", cr=0.02, blind_rule=True):
        g = self.real(start, goal, kind, cr, blind_rule)
        if g is None or math.dist(g, self.spot) > self.band:
            return g
        d = math.dist(start, g)
        f = max(0.0, (d - self.cut) / d)
        return (start[0] + (g[0] - start[0]) * f, start[1] + (g[1] - start[1]) * f)


def test_a_goal_its_clip_keeps_is_sent_as_planned():
    ex = make()
    a = ex.next_action()
    assert isinstance(a, Rake) and check_safe(ex, a) == ""


def test_a_goal_its_clip_shortens_is_settled_where_the_clip_stays():
    ex = make()
    first = ex.next_action()
    ex.report(reached(first))
    planned = ex._pending
    assert isinstance(planned, Rake)
    ex.safety.clip_rake = ShorterOnce(ex.safety, planned.goal)
    ex._pending = ex._settle(planned)
    sent = ex.next_action()
    assert isinstance(sent, Rake) and sent.start == planned.start
    assert math.dist(sent.goal, planned.goal) > 0.02          # shortened by the scripted cut
    assert check_safe(ex, sent) == ""


def test_a_rake_the_re_check_denies_becomes_a_restart_or_done():
    ex = make()
    first = ex.next_action()
    ex.report(reached(first))
    planned = ex._pending
    real = ex.safety.clip_rake
    denied = planned.goal
    ex.safety.clip_rake = lambda s, g, *a, **k: None if math.dist(g, denied) < 1e-9 else real(s, g, *a, **k)
    out = ex._settle(planned)
    assert isinstance(out, Done) or (isinstance(out, Rake) and out.goal != denied and check_safe(ex, out) == "")
