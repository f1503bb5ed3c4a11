"""Fuzz: `grains calibrate --csv` and `grains detect --csv` inputs (services/jamming_detector/csvio.py
and the CLI around it): ragged rows, NaN, infinities, huge values, junk cells, odd headers, empty
and binary files. The command either succeeds (exit 0) or prints exactly one error line (exit 2):
no traceback, no hang. Small GP windows keep each run to a fraction of a second."""
import contextlib
import io
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.tools.cli.main import main as grains
from services.jamming_detector.csvio import ForceCsvError, read_force_csv
from tests.fuzzing import SCALE, NASTY_FLOATS, examples

REPO = Path(__file__).resolve().parents[2]
WORK = Path(tempfile.mkdtemp(prefix="grains-fuzz-csv-"))
SMALL = ["--train-window", "40", "--horizon", "20", "--refit-every", "10"]

CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), NASTY_FLOATS.map(repr),
                 st.just(""), st.text(max_size=6), st.sampled_from(["nan", "inf", "-inf", "1e999", "NaN", " 3 ", "0x10"]))
HEADERS = st.sampled_from([["t_s", "fx_N", "fy_N"], ["T_S", "FX_N", "FY_N"], ["fy_N", "t_s", "fx_N", "extra"],
                           ["t_s", "fx_N"], [], [""], ["t_s", "fx_N", "fy_N", "t_s"]]) | st.lists(st.text(max_size=5), max_size=4)


@st.composite
def csv_text(draw) -> bytes:
    """A mostly valid force trace (so the detector really runs), with rows mutated: cells replaced,
    rows cut short or made longer, junk lines; sometimes arbitrary bytes instead."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    header = draw(HEADERS)
    n = draw(st.integers(0, 160))
    rows = [[repr(i / 62.5), repr(math.sin(i / 5)), repr(math.cos(i / 5))] for i in range(n)]
    for _ in range(draw(st.integers(0, 6))):
        if not rows:
            break
        i = draw(st.integers(0, len(rows) - 1))
        op = draw(st.sampled_from(["cell", "cell", "short", "long", "junk"]))
        if op == "cell" and rows[i]:
            rows[i][draw(st.integers(0, len(rows[i]) - 1))] = draw(CELL)
        elif op == "short":
            rows[i] = rows[i][:draw(st.integers(0, 2))]
        elif op == "long":
            rows[i] = rows[i] + draw(st.lists(CELL, min_size=1, max_size=3))
        else:
            rows[i] = [draw(st.text(max_size=20))]
    text = "\n".join(",".join(r) for r in [header] + rows)
    return (("\ufeff" if draw(st.booleans()) else "") + text).encode("utf-8", "surrogatepass")


def _write(data: bytes, name: str) -> str:
    path = WORK / name
    path.write_bytes(data)
    return str(path)


def _run(argv) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = grains(argv)          # an exception here is the failure: a traceback for the user
    return rc, err.getvalue()


def _one_line_error_or_success(rc: int, err: str, command: str) -> None:
    errors = [line for line in err.splitlines() if not line.startswith("[calibrate]")]
    if rc == 0:
        assert not any("Traceback" in line for line in errors), err
        return
    assert rc == 2, (rc, err)
    assert len(errors) == 1 and errors[0].startswith(f"grains {command}: error: "), err


@examples(200)
@given(data=csv_text())
def test_reader_returns_a_trace_or_one_clear_error(data):
    try:
        trace = read_force_csv(_write(data, "trace.csv"))
    except ForceCsvError as exc:
        assert "\n" not in str(exc)
        return
    assert len(trace.t_s) == len(trace.f_xy) > 0


@pytest.mark.timeout(300 * SCALE)
@examples(40)
@given(data=csv_text())
def test_detect_csv_never_shows_a_traceback(data):
    rc, err = _run(["detect", "--csv", _write(data, "detect.csv"), "--calibration",
                    str(REPO / "deploy" / "calibration" / "sand.json"), "--cr", "0.02", "--av", "0.01",
                    "--mv", "0.2", "--json", *SMALL])
    _one_line_error_or_success(rc, err, "detect")


@pytest.mark.timeout(300 * SCALE)
@examples(25)
@given(a=csv_text(), b=csv_text())
def test_calibrate_csv_never_shows_a_traceback(a, b):
    rc, err = _run(["calibrate", "--csv", _write(a, "cal_a.csv") + ":0.2", _write(b, "cal_b.csv") + ":0.3",
                    "--cr", "0.02", "--av", "0.01", "--out", str(WORK / "cal.json"), "--json", *SMALL])
    _one_line_error_or_success(rc, err, "calibrate")
