"""Every `grains bench NAME` runs in its short mode and prints one JSON object with its keys.

A bench no test runs can break unnoticed (`grains bench stop` did): this runs each one as a user
would, in a subprocess, and checks the figures' shape, never their values (benches report, tests
assert behaviour).
"""
import json
import subprocess

import pytest

from services.tools.cli.cmd_bench import BENCHES
from tests.helpers import REPO, env, grains_cmd

pytestmark = pytest.mark.smoke

# bench -> (its short-mode arguments, keys its JSON must have)
SHORT = {
    "sensor": (["--quick"], {"rates"}),
    "stop": (["--quick"], {"stops_measured", "stop_to_halted_seen_by_bench", "exit_codes"}),
    "bus": (["--quick"], {"rtt_p50_ms", "rtt_p99_ms", "stream_loss_pct"}),
    "gp": (["--quick"], {"fast_full_fit", "sklearn_full_fit", "comparison_identical_hyper",
                        "observe_us_per_sample_median_score"}),
    "logger": (["--quick"], {"proc_sustained_zero_loss_msgs_per_s", "proc_logger_dropped"}),
    "link": (["--quick"], {"simulated"}),
    "explore": (["--quick", "--slides", "1", "--workers", "1"],
                {"checkpoints", "collisions_total", "runs"}),
    "proximity": (["--quick", "--trials", "1", "--workers", "1"], {"per_material", "targets", "trials"}),
    "graph": (["--quick"], {"runs", "idle_cores_max", "rake_sim_per_wall_max", "lost_during_rake_max",
                            "startup_cpu_total_s_max", "rake_per_startup_cpu_max"}),
    # one round (tests/integration/test_faults.py covers the faults' outcomes)
    "faults": (["--quick", "--faults", "kill:jamming_detector", "--no-link"], {"rounds", "summaries", "figures_vs_targets"}),
    "falsealarm": (["--quick"], {"live", "inprocess", "comparison", "threshold"}),
}


def test_every_bench_has_a_short_mode_here():
    assert set(BENCHES) <= set(SHORT), f"add a short mode for {sorted(set(BENCHES) - set(SHORT))}"


@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", sorted(SHORT))
def test_bench_prints_its_figures_as_json(name, tmp_path):
    if name not in BENCHES:
        pytest.skip(f"{name} is not a bench of this tree")
    argv, keys = SHORT[name]
    # the graph benches keep their logs and bags in a temporary folder for the user to read: here
    # that is the test's own, which pytest cleans up (they were left in /tmp, a few MB per suite run)
    res = subprocess.run(grains_cmd("bench", name, *argv, "--json"), cwd=str(REPO), env=env(TMPDIR=str(tmp_path)),
                         stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=540)
    assert res.returncode == 0, res.stderr[-3000:]
    figures = json.loads(res.stdout)
    assert isinstance(figures, dict) and figures
    assert keys <= set(figures), f"missing {sorted(keys - set(figures))} in {sorted(figures)}"
