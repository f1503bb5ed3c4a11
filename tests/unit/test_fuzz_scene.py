"""Fuzz: scene files (services/sim/scene.py load_scene, what `grains sim-trace --scene FILE` and the
sim's world switch read): arbitrary bytes and mutated shipped scenes. Loading gives a Scene or one of
the errors its callers catch (ValueError, FileNotFoundError, KeyError); a scene that loads can be
raked (a 1 cm rake through `grains sim-trace`): exit 0 or one error line, no traceback, no hang."""
import contextlib
import io
import json
import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.tools.cli.main import main as grains
from services.sim.scene import SCENES_DIR, load_scene
from tests.fuzzing import SCALE, examples, mutated_json

WORK = Path(tempfile.mkdtemp(prefix="grains-fuzz-scene-"))
SHIPPED = {p.stem: json.loads(p.read_text()) for p in sorted(SCENES_DIR.glob("*.json"))}
CALLER_ERRORS = (ValueError, FileNotFoundError, KeyError)   # what cmd_sim_trace and the sim catch


def _write(data: bytes) -> Path:
    path = WORK / "scene.json"
    path.write_bytes(data)
    return path


def _load_or_clean_error(path: Path):
    try:
        return load_scene(path)
    except CALLER_ERRORS as exc:
        assert "\n" not in str(exc), str(exc)
        return None


@examples(150)
@given(data=st.binary(max_size=400))
def test_arbitrary_bytes(data):
    assert _load_or_clean_error(_write(data)) is None


@pytest.mark.timeout(300 * SCALE)
@examples(60)
@given(name=st.sampled_from(sorted(SHIPPED)), data=st.data())
def test_mutated_shipped_scenes_load_or_fail_cleanly_and_rake(name, data):
    path = _write(data.draw(mutated_json(SHIPPED[name], max_mutations=2)))
    scene = _load_or_clean_error(path)
    if scene is None:
        return
    b = SHIPPED[name]["bed"]
    x, y = (b["x_min"] + b["x_max"]) / 2, (b["y_min"] + b["y_max"]) / 2
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = grains(["sim-trace", "--scene", str(path), "--trajectory", "linear", "--mv", "1.0",
                     "--start", f"{x},{y}", "--goal", f"{x + 0.01},{y}", "--csv", str(WORK / "trace.csv")])
    assert rc == 0 or (rc == 2 and len(err.getvalue().splitlines()) == 1), err.getvalue()
