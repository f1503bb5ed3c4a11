"""Fuzz: MCAP flight recordings cut at arbitrary offsets, or with bytes overwritten, through
`grains bag recover` (shared/bag.py recover) and then `grains bag info`: no exception, no hang;
the recovered file is a finished MCAP whose messages are a prefix of what was recorded (nothing
invented, nothing reordered), and every CLI failure is one error line."""
import contextlib
import io
import tempfile
from pathlib import Path

import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from mcap.reader import make_reader

from services.tools.cli.main import main as grains
from shared import bag
from tests.fuzzing import SCALE, examples
from tests.unit.logger_examples import record_all

WORK = Path(tempfile.mkdtemp(prefix="grains-fuzz-bag-"))
_REC, RECORDS = record_all(WORK / "run", per_topic=12, chunk_bytes=2048, dt_ns=1000)
GOOD = _REC.paths[0].read_bytes()
PLAIN = record_all(WORK / "plain", per_topic=4, dt_ns=1000)[0].paths[0].read_bytes()   # default chunking


def _cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = grains(argv)
    return rc, out.getvalue(), err.getvalue()


def _recover_and_check(data: bytes, records) -> None:
    broken, fixed = WORK / "broken.mcap", WORK / "fixed.mcap"
    broken.write_bytes(data)
    fixed.unlink(missing_ok=True)
    rc, out, err = _cli(["bag", "recover", str(broken), "--out", str(fixed)])
    assert rc == 0, err                    # a salvage always produces a (possibly empty) file
    assert "recovered" in out and "\n" not in out.strip()
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, m.data) for _s, c, m in reader.iter_messages(log_time_order=False)]
    assert got == records[:len(got)]
    rc, _out, err = _cli(["bag", "info", str(fixed)])
    assert rc == 0, err
    rc, _out, err = _cli(["bag", "info", str(broken)])     # the broken one: info or one error line
    assert rc == 0 or (rc == 2 and len(err.splitlines()) == 1), err


@pytest.mark.timeout(300 * SCALE)
@examples(120)
@given(cut=st.integers(0, len(GOOD)))
@example(cut=8)          # the magic alone: `bag info` seeked before the start (found by the long run)
def test_recover_of_a_file_cut_anywhere(cut):
    _recover_and_check(GOOD[:cut], RECORDS)


@pytest.mark.timeout(300 * SCALE)
@examples(60)
@given(data=st.data())
def test_recover_of_a_file_with_bytes_overwritten(data):
    """Corruption that keeps the length: a CRC-checked chunk stops the salvage there; a corrupted
    length or opcode must neither crash the reader nor make it allocate or loop forever."""
    src = data.draw(st.sampled_from([GOOD, PLAIN]))
    buf = bytearray(src)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i:i + 8] = data.draw(st.binary(min_size=1, max_size=8))[:len(buf) - i]
    broken, fixed = WORK / "broken.mcap", WORK / "fixed.mcap"
    broken.write_bytes(bytes(buf[:len(src)]))
    rc, out, err = _cli(["bag", "recover", str(broken), "--out", str(fixed)])
    assert rc == 0 or (rc == 2 and len(err.splitlines()) == 1), err


@examples(60)
@given(data=st.binary(max_size=600))
def test_recover_and_info_of_arbitrary_bytes(data):
    broken, fixed = WORK / "junk.mcap", WORK / "junk.fixed.mcap"
    broken.write_bytes(data)
    for argv in (["bag", "recover", str(broken), "--out", str(fixed)], ["bag", "info", str(broken)]):
        rc, _out, err = _cli(argv)
        assert rc == 0 or (rc == 2 and len(err.splitlines()) == 1), err
    try:
        bag.info(fixed)
    except bag.BagError:
        pass
