"""Fuzz: commands that pass the bus's schema check but carry hostile values (NaN, infinities, huge or
tiny numbers, points outside the bed): the arm driver's rake validation (services/arm_driver/core.py
validate) must refuse them with a reason or accept a path that stays inside the workspace and the
depth limit, all of it finite; never raise."""
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.arm_driver.core import Limits, validate
from shared.messages import RakeCommand
from tests.fuzzing import NASTY_FLOATS, examples

LIMITS = Limits()
X0, X1, Y0, Y1 = LIMITS.workspace
NUMBER = st.floats(allow_nan=True, allow_infinity=True) | NASTY_FLOATS | st.floats(-0.1, 0.6)
COORD = st.floats(X0 - 0.05, X1 + 0.05) | NUMBER


@examples(300)
@given(start=st.tuples(COORD, COORD), goal=st.tuples(COORD, COORD), kind=st.sampled_from(["spiral", "linear"]),
       cr=NUMBER | st.floats(0.0, 0.06), av=NUMBER | st.floats(0.0, 0.06), mv=NUMBER | st.floats(0.0, 1.1),
       depth=NUMBER | st.floats(0.0, 0.1))
def test_rake_validation_refuses_or_accepts_a_safe_finite_path(start, goal, kind, cr, av, mv, depth):
    cmd = RakeCommand(rake_id=1, start=start, goal=goal, kind=kind, cr=cr, av=av, mv=mv, depth=depth)
    cmd = RakeCommand.model_validate_json(cmd.model_dump_json())      # as the driver receives it
    why, wp = validate(cmd, LIMITS)
    if why is not None:
        assert wp is None and isinstance(why, str) and "\n" not in why
        return
    assert 0 < cmd.depth <= LIMITS.max_depth_m and math.isfinite(cmd.mv)
    for arr in (wp.x_m, wp.y_m, wp.s_m):
        assert np.all(np.isfinite(arr))
    assert X0 <= wp.x_m.min() and wp.x_m.max() <= X1 and Y0 <= wp.y_m.min() and wp.y_m.max() <= Y1
    assert wp.s_m[-1] <= LIMITS.max_path_m
