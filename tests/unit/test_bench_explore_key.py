"""`grains bench explore --rows`: a finished run is skipped only when it is the same run. The key of a
job with the default longest rake stays what it was (the committed rows keep counting); a job with
`--max-rake-m` is another run."""
from services.tools.bench.explore import _job_key


def _job(**kw):
    return {"seed": 1, "scene": "sandbox_square", "planner": "bpes", "checkpoints": [10, 20],
            "calibration_dir": "deploy/calibration", "mv": 0.2, **kw}


def test_the_default_longest_rake_keeps_the_old_key():
    assert _job_key(_job()) == [1, "sandbox_square", "bpes", 20, "deploy/calibration", 0.2]


def test_another_longest_rake_is_another_run():
    assert _job_key(_job(max_rake_m=0.12)) != _job_key(_job())
    assert _job_key(_job(max_rake_m=0.12)) != _job_key(_job(max_rake_m=0.15))
