"""Onboard services never read the simulator's ground truth (sim/... keys).

Enforced in code: run_service turns on `Bus.enforce_ground_truth_rule` for every service that is
not in topics.GROUND_TRUTH_READERS (the sim, the logger), and such a bus refuses any subscription
that could match a sim/ key. This file checks the rule, and scans the onboard services' sources so
a violation is caught before it ever runs.
"""
import re
from pathlib import Path

import pytest

from shared import topics as T
from shared.bus import FakeNetwork
from shared.process_registry import load_registry

REPO = Path(__file__).resolve().parents[2]
ONBOARD_DIRS = ("ft_reader", "arm_driver", "jamming_detector", "explorer", "summariser", "space_link")
SIM_TOPICS = [t.name for t in T.TOPICS.values() if t.segment == "sim"]


def test_an_onboard_bus_refuses_ground_truth():
    bus = FakeNetwork().bus("arm_driver")
    bus.enforce_ground_truth_rule = True
    for name in SIM_TOPICS:
        with pytest.raises(PermissionError):
            bus.subscribe(name, lambda *_: None)
    for pattern in ("sim/**", "**", "*/truth/probe"):
        with pytest.raises(PermissionError):
            bus.subscribe_raw(pattern, lambda *_: None)
    bus.subscribe("wrench", lambda *_: None)          # rover keys are fine
    bus.subscribe_raw("rover/**", lambda *_: None)


def test_only_the_sim_and_the_logger_read_ground_truth():
    assert T.GROUND_TRUTH_READERS == {"sim", "logger"}
    reg = load_registry()
    onboard = {p.name for p in reg.processes if "onboard" in p.profiles}
    assert {"ft_reader", "arm_driver"} <= onboard
    assert "sim" not in onboard


def test_onboard_sources_name_no_sim_topic():
    names = "|".join(SIM_TOPICS)
    sub_sim = re.compile(rf"""subscribe\w*\(\s*["'](?:{names})["']""")
    sim_key = re.compile(r"""["']sim/""")
    offenders = []
    for d in ONBOARD_DIRS:
        for path in sorted((REPO / "services" / d).glob("*.py")):
            text = path.read_text(encoding="utf-8")
            for pattern in (sub_sim, sim_key):
                for m in pattern.finditer(text):
                    offenders.append(f"{path.relative_to(REPO)}: {m.group(0)}")
    assert not offenders, offenders
