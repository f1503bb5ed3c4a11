"""The routers' access control and the per-role credentials, without a network: the rules follow
from shared/topics.py, the shipped router configs are the generator's output, every role has a
mode-0600 file, and every process the supervisor starts presents its own role's file."""
import json
import stat

import pytest

from shared import acl, credentials
from shared import topics as T
from shared.process_registry import load_registry
from shared.zenoh_config import router_config, to_zenoh
from services.supervisor.core import Supervisor


def _putters(key: str, segment: str = "rover") -> set[str]:
    return {r for r in T.ROLES if any(T.key_matches(k, key) or k == key for k in T.put_keys(r, segment))}


def test_every_topic_names_known_publishers():
    for t in T.TOPICS.values():
        assert t.publishers, f"{t.name}: nobody may publish it"
        assert t.publishers == T.EVERY_ROLE or set(t.publishers) <= set(T.ROLES), t.name


def test_the_issue_rules_follow_from_the_registry():
    arm_cmd = {r for r in T.ROLES for k in T.put_keys(r, "rover") if T.key_matches("rover/arm/cmd/**", k)}
    assert arm_cmd == {"jamming_detector", "explorer", "operator", "supervisor"}
    assert _putters("rover/hw/arm/cmd") == {"arm_driver"}
    assert _putters("rover/clock") == {"sim"}
    sim_keys = {r for r in T.ROLES for k in T.put_keys(r, "rover") if k.startswith("sim/")}
    # ground truth comes only from the sim; the one command *to* the sim is the operator's world switch
    assert sim_keys == {"sim", "operator"}
    assert {r for r in T.ROLES for k in T.put_keys(r, "rover") if k.startswith("sim/truth/")} == {"sim"}
    assert _putters("ground/downlink/ack", "ground") == {"ground_station"}
    assert _putters(T.topic("calibration_cmd").key()) == {"operator"}
    # the ground segment has no rule at all on the rover router: only the link crosses
    assert T.put_keys("ground_station", "rover") == []
    assert "ground_station" not in acl.roles_on("rover")


def test_templated_keys_only_on_the_roles_own_instance():
    assert "rover/health/explorer" in T.put_keys("explorer", "rover")
    assert not any(k.startswith("rover/health/") and k != "rover/health/explorer" for k in T.put_keys("explorer", "rover"))
    assert T.put_keys("logger", "rover") == ["rover/flow/logger", "rover/health/logger"]


def test_policy_is_deny_by_default_with_a_subject_per_role():
    for seg in acl.SEGMENTS:
        ac = acl.access_control(seg)
        assert ac["enabled"] is True and ac["default_permission"] == "deny"
        assert {s["id"] for s in ac["subjects"]} == set(acl.roles_on(seg))
        rule_ids = {r["id"] for r in ac["rules"]}
        assert all(set(p["rules"]) <= rule_ids for p in ac["policies"])
        assert not any("delete" in r["messages"] and "ingress" in r["flows"] for r in ac["rules"])
        ingress_puts = [r for r in ac["rules"] if "put" in r["messages"] and "ingress" in r["flows"]]
        assert all("**" not in r["key_exprs"] for r in ingress_puts)


@pytest.mark.parametrize("segment", acl.SEGMENTS)
def test_shipped_router_config_is_the_generated_one(segment):
    assert acl.shipped_path(segment).read_text(encoding="utf-8") == acl.router_file_text(segment), \
        "run `python -m shared.acl --write` after changing shared/topics.py"


@pytest.mark.parametrize("segment", acl.SEGMENTS)
def test_zenoh_accepts_the_generated_section(segment):
    z = to_zenoh(router_config(7447, access_control=acl.access_control(segment)))
    assert json.loads(z.get_json("access_control/default_permission")) == "deny"


def test_role_directory_files_are_private_and_rotation_changes_one(tmp_path):
    d = credentials.ensure_role_dir(tmp_path / "roles")
    for role in T.ROLES:
        f = credentials.role_file(d, role)
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
        assert credentials.load(f).user == role
    assert stat.S_IMODE((d / credentials.DICTIONARY).stat().st_mode) == 0o600
    assert credentials.check_role_dir(d) == d
    before = {r: credentials.load(credentials.role_file(d, r)) for r in T.ROLES}
    credentials.ensure_role_dir(d)                      # idempotent: existing passwords kept
    assert before == {r: credentials.load(credentials.role_file(d, r)) for r in T.ROLES}
    credentials.rotate(d, "explorer")
    after = {r: credentials.load(credentials.role_file(d, r)) for r in T.ROLES}
    assert [r for r in T.ROLES if after[r] != before[r]] == ["explorer"]
    lines = (d / credentials.DICTIONARY).read_text().split()
    assert sorted(lines) == sorted(f"{c.user}:{c.password}" for c in after.values())
    with pytest.raises(credentials.CredentialsError):
        credentials.rotate(d, "intruder")


def test_a_single_file_is_not_a_role_directory(tmp_path):
    single = credentials.create_dev_default(tmp_path)
    with pytest.raises(credentials.CredentialsError):
        credentials.check_role_dir(single)
    assert credentials.for_client(single).user == credentials.DEV_USER   # a tool still accepts it


def test_client_tools_present_the_operator(tmp_path):
    d = credentials.ensure_role_dir(tmp_path / "roles")
    assert credentials.for_client(d).user == "operator"


def test_every_supervised_process_presents_its_own_role(tmp_path):
    d = str(credentials.ensure_role_dir(tmp_path / "roles"))
    sup = Supervisor(load_registry(), "sim", rover_port=17447, ground_port=17448,
                     credentials={"rover": d, "ground": d}, run_dir=str(tmp_path))
    seen = set()
    for m in sup.children:
        argv = m.argv
        if m.is_router:
            assert "--acl" in argv and argv[argv.index("--dictionary-file") + 1].endswith("/dictionary")
            continue
        presented = {argv[i + 1] for i, a in enumerate(argv) if a in ("--credentials", "--ground-credentials")}
        assert presented == {f"{d}/{m.name}"}, (m.name, presented)
        seen.add(m.name)
    assert seen == {p.name for p in load_registry().for_profile("sim")}
