"""The full demo's calibration plan (services/tools/harness/mission.py): CI runs the quick demo, which
uploads the deployed file, so this is the only check of the plan the README's main command rakes."""
from services.tools.harness.mission import EXPLORER_MV_FILLS, calibration_plan, calibration_sizes, registry_explorer_mv
from services.tools.worlds import sim_calibration as sc


def test_the_explorers_mv_is_calibrated_on_several_fills_and_every_mv_gets_its_samples():
    needed, overhead = calibration_sizes()
    explorer_mv = registry_explorer_mv()
    plan = calibration_plan(explorer_mv)
    assert explorer_mv in sc.CALIBRATION_MVS
    for mv in sc.CALIBRATION_MVS:
        passes = [p for p in plan if p.mv == mv]
        fills = {p.fill for p in passes}
        assert len(fills) == (EXPLORER_MV_FILLS if mv == explorer_mv else 1)
        assert [p.pass_no for p in passes] == list(range(1, len(passes) + 1))
        scored = sum(sc.rake_samples(p.length_m, mv) - overhead for p in passes)
        assert scored >= needed * len(fills)
        # fill by fill, the world switched once per fill (lane 0 first), lanes inside the container
        seen = []
        for p in passes:
            if p.lane == 0:
                assert p.fill not in seen
                seen.append(p.fill)
            assert seen[-1] == p.fill and p.lane < sc.MAX_LANES
            assert sc.LANE_X0_M + p.length_m <= sc.LANE_X0_M + sc.MAX_LANE_M


def test_without_an_explorer_mv_every_mv_has_one_fill():
    assert {p.fill for p in calibration_plan(None)} == {0}
