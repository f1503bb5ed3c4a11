"""The explorer's decisions, pinned: replays of explorations recorded against the SimWorld.

tests/data/explorer_golden/*.json hold every world call of a 20-slide BPES exploration (SimWorld,
`grains bench explore` settings; recorded with `python -m services.tools.bench.planning record
SCENE SEED`) and every decision the planner made. A replay answers the planner's calls from the
recording (no simulator) and fails at the first call that differs, so an optimisation of the
planner (safety.py, presence_map.py, workflow.py) must leave its decisions exactly as they were
(floats within 1e-9). The first slides of two recordings keep this test short; `grains bench
explore --planning-only` replays them all.
"""
import os

import pytest

from services.tools.bench import planning as pb

SLIDES = 6


@pytest.mark.parametrize("name", ["sandbox_square_seed0.json", "cassia_two_objects_seed0.json"])
def test_replay_makes_the_recorded_decisions(name):
    rec = pb.load(os.path.join(pb.GOLDEN_DIR, name))
    out = pb.replay(rec, max_slides=SLIDES)      # raises DecisionMismatch at a differing world call
    assert out["slides"] == SLIDES
    assert out["decisions"][-1] == {"done": "slide budget used"}
    assert pb.first_difference(rec["decisions"][:SLIDES], out["decisions"][:-1]) is None


def test_a_changed_decision_is_caught():
    rec = pb.load(os.path.join(pb.GOLDEN_DIR, "cassia_two_objects_seed0.json"))
    calls = [dict(c) for c in rec["calls"]]
    k = next(i for i, c in enumerate(calls) if c["call"] == "rake")
    calls[k] = {**calls[k], "goal": [calls[k]["goal"][0] + 1e-6, calls[k]["goal"][1]]}
    with pytest.raises(pb.DecisionMismatch):
        pb.replay({**rec, "calls": calls}, max_slides=2)
    assert pb.first_difference([{"goal": [0.1, 0.2]}], [{"goal": [0.1, 0.2 + 1e-12]}]) is None
    assert pb.first_difference([{"goal": [0.1, 0.2]}], [{"goal": [0.1, 0.2 + 1e-8]}]) is not None
