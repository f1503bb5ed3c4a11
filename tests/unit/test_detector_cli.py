"""`grains calibrate` / `grains detect` in CSV mode: round trip, exact JSON, one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.tools.cli.main import main
from services.jamming_detector.csvio import ForceCsvError, read_force_csv, write_force_csv
from services.jamming_detector.synthetic import synthetic_trace
from shared.trajectory import period_prior_samples

CR = AV = 0.005
N, M = 300, 150
LENGTH = N // 4 + N + 4 * M
WINDOW_ARGS = ["--train-window", str(N), "--horizon", str(M)]


def write_trace(path, mv, seed, n=LENGTH, ramp_start=None, gain_jumps=False):
    tr = synthetic_trace(n, period_prior_samples(CR, AV, mv), seed=seed, ramp_start=ramp_start, ramp_gain=1.0)
    f = tr.f_xy
    if gain_jumps:
        gain = np.random.default_rng(seed).uniform(0.5, 1.5, n // 130 + 1)[np.arange(n) // 130]
        f = f + (gain - 1.0) * (tr.clean - 5.0)
    angle = np.linspace(0, 20 * np.pi, n)           # |F_xy| split over x and y
    write_force_csv(str(path), tr.t_s, f * np.cos(angle), f * np.sin(angle))
    return str(path)


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def cal_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    specs = [f"{write_trace(d / f'mv{mv}.csv', mv, seed=i, gain_jumps=(mv != 0.4))}:{mv}"
             for i, mv in enumerate((0.3, 0.4, 0.5))]
    out = d / "cal.json"
    assert main(["calibrate", "--csv", *specs, "--cr", str(CR), "--av", str(AV), *WINDOW_ARGS,
                 "--material", "synthetic", "--margin", "0.5", "--out", str(out)]) == 0
    return out


def test_calibrate_writes_file_and_prints_table(cal_file, tmp_path, capsys):
    cal = json.loads(cal_file.read_text())
    assert cal["mv_star"] == 0.4 and cal["material"] == "synthetic"
    assert (cal["train_window"], cal["horizon"]) == (N, M)
    spec = f"{write_trace(tmp_path / 'a.csv', 0.4, seed=1)}:0.4"
    code, out, err = run_cli(capsys, "calibrate", "--csv", spec, "--cr", str(CR), "--av", str(AV), *WINDOW_ARGS,
                             "--out", str(tmp_path / "c.json"))
    assert code == 0 and "MV* = 0.4" in out and "[calibrate]" in err
    code, out, _ = run_cli(capsys, "calibrate", "--csv", spec, "--cr", str(CR), "--av", str(AV), *WINDOW_ARGS,
                           "--out", str(tmp_path / "c.json"), "--json")
    assert code == 0 and json.loads(out)["mv_star"] == 0.4


def test_detect_round_trip(cal_file, tmp_path, capsys):
    base = ["detect", "--calibration", str(cal_file), "--cr", str(CR), "--av", str(AV), "--mv", "0.4", "--json"]
    # The calibration rake at MV* itself (margin 0.5 keeps it off the knife edge of max z).
    clean = write_trace(tmp_path / "clean.csv", 0.4, seed=1)
    code, out, _ = run_cli(capsys, *base, "--csv", clean)
    assert code == 0
    result = json.loads(out)
    assert list(result) == ["alarm", "alarm_index", "alarm_t_s", "max_z", "threshold"]
    threshold = json.loads(cal_file.read_text())["threshold"]
    assert result == {"alarm": False, "alarm_index": None, "alarm_t_s": None, "max_z": result["max_z"],
                      "threshold": threshold}

    jam = write_trace(tmp_path / "jam.csv", 0.4, seed=1, n=LENGTH + 400, ramp_start=LENGTH)
    code, out, _ = run_cli(capsys, *base, "--csv", jam)
    result = json.loads(out)
    assert code == 0 and result["alarm"] is True
    assert result["max_z"] > threshold
    trace = read_force_csv(jam)
    assert result["alarm_index"] >= LENGTH
    assert result["alarm_t_s"] == pytest.approx(trace.t_s[result["alarm_index"]])


def _assert_one_line_error(code, out, err, fragment):
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err


BAD_CSVS = {
    "empty": ("", "empty file"),
    "header_only": ("t_s,fx_N,fy_N\n", "no data rows"),
    "missing_column": ("t_s,fx_N,fz_N\n0,1,2\n", "missing column(s) fy_N"),
    "non_numeric": ("t_s,fx_N,fy_N\n0,1,2\n0.016,abc,2\n", "line 3: column fx_N: 'abc' is not a number"),
    "short_row": ("t_s,fx_N,fy_N\n0,1,2\n0.016,1\n", "line 3: 2 fields"),
    "too_short": ("t_s,fx_N,fy_N\n" + "".join(f"{i / 62.5},{5 + np.sin(i / 7)},0\n" for i in range(200)),
                  "200 valid samples, need at least 376"),
}


@pytest.mark.parametrize("name", sorted(BAD_CSVS))
def test_bad_csv_is_a_one_line_error(name, cal_file, tmp_path, capsys):
    text, fragment = BAD_CSVS[name]
    path = tmp_path / f"{name}.csv"
    path.write_text(text)
    code, out, err = run_cli(capsys, "detect", "--csv", str(path), "--calibration", str(cal_file), "--cr", str(CR),
                             "--av", str(AV), "--mv", "0.4", "--json")
    _assert_one_line_error(code, out, err, fragment)
    code, out, err = run_cli(capsys, "calibrate", "--csv", f"{path}:0.4", "--cr", str(CR), "--av", str(AV),
                             *WINDOW_ARGS, "--out", str(tmp_path / "x.json"))
    _assert_one_line_error(code, out, err, fragment)


def test_csv_reader_tolerates_nan_cells_and_extra_columns(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("t_s,fx_N,fy_N,fz_N\n0,3,4,9\n0.016,,4,9\n0.032,nan,4,9\n")
    tr = read_force_csv(str(path))
    assert tr.f_xy[0] == 5.0 and np.isnan(tr.f_xy[1:]).all() and tr.n_valid == 1
    with pytest.raises(ForceCsvError, match="cannot read"):
        read_force_csv(str(tmp_path / "missing.csv"))


@pytest.mark.parametrize("argv, fragment", [
    (["detect", "--csv", "x.csv", "--calibration", "/nonexistent/cal.json", "--cr", "0.01", "--av", "0.01",
      "--mv", "0.2"], "cannot read"),
    (["calibrate", "--csv", "nocolon.csv", "--cr", "0.01", "--av", "0.01", "--out", "x.json"], "expected PATH:MV"),
    (["calibrate", "--csv", "a.csv:fast", "--cr", "0.01", "--av", "0.01", "--out", "x.json"], "is not a number"),
    (["calibrate", "--csv", "a.csv:0.2"], "--cr and --av"),
    (["calibrate"], "give --csv PATH:MV"),
])
def test_argument_errors_are_one_line(argv, fragment, capsys):
    _assert_one_line_error(*run_cli(capsys, *argv), fragment)


def test_bad_calibration_file(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 1}')
    code, out, err = run_cli(capsys, "detect", "--csv", "x.csv", "--calibration", str(bad), "--cr", "0.01",
                             "--av", "0.01", "--mv", "0.2")
    _assert_one_line_error(code, out, err, "not a calibration file")


def test_sim_calibration_hook(capsys):
    try:
        import services.tools.worlds.sim_calibration  # noqa: F401
    except ImportError:
        _assert_one_line_error(*run_cli(capsys, "calibrate", "--material", "sand"), "sim calibration not available")
    else:
        pytest.skip("sim calibration exists; its own tests cover it")


def test_calibrate_reaches_the_papers_table_2_rules(tmp_path, capsys):
    spec = f"{write_trace(tmp_path / 'a.csv', 0.4, seed=1)}:0.4"
    out = tmp_path / "paper.json"
    code, _, _ = run_cli(capsys, "calibrate", "--csv", spec, "--cr", str(CR), "--av", str(AV), *WINDOW_ARGS,
                         "--out", str(out), "--threshold-rule", "paper", "--mv-rule", "paper", "--score-window", "1",
                         "--alpha", "0.01", "--min-consecutive", "1")
    cal = json.loads(out.read_text())
    assert code == 0 and (cal["threshold_rule"], cal["mv_rule"], cal["score_window"], cal["alpha"]) == \
        ("paper", "paper", 1, 0.01)
    assert cal["threshold"] == max(r["max_z_sustained"] for r in cal["rows"] if r["mv"] == cal["mv_star"])
    _assert_one_line_error(*run_cli(capsys, "calibrate", "--csv", spec, "--cr", "0.01", "--av", "0.01",
                                    "--out", str(out), "--alpha", "2"), "--alpha must be in (0, 1)")
