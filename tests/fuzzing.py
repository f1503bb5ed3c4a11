"""Hypothesis settings of the fuzz suite (tests/unit/test_fuzz_*.py), and the strategies they share.

Profiles (HYPOTHESIS_PROFILE): `ci` (default) runs each fuzz test's own bounded example count,
derandomized (the same examples on every run, so CI is deterministic), no deadline (a shared
2-core machine), no example database written; `long` multiplies every count by 20 (`nice -n 10`,
a few minutes): the figures in the issue's closing note come from it.
"""
from __future__ import annotations

import json
import os

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

settings.register_profile("ci", deadline=None, derandomize=True, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                 HealthCheck.filter_too_much])
settings.register_profile("long", parent=settings.get_profile("ci"))
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
settings.load_profile(PROFILE)
SCALE = 20 if PROFILE == "long" else 1


def examples(n: int) -> settings:
    """`@examples(100)`: this test's example count in CI (times SCALE in the long run)."""
    return settings(max_examples=n * SCALE)


# numbers a decoder must survive: NaN, infinities, huge and tiny magnitudes, big integers
NASTY_FLOATS = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 5e-324, -0.0, 0.0])
NASTY_INTS = st.sampled_from([0, -1, 2**31, 2**63, -(2**63) - 1, 2**64 + 1, 10**30])
JSON_SCALARS = (st.none() | st.booleans() | st.integers() | NASTY_INTS | st.floats(allow_nan=True)
                | NASTY_FLOATS | st.text(max_size=20))
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_json(draw, valid: dict, max_mutations: int = 3) -> bytes:
    """`valid` (a decoded JSON document) with a few mutations: a value replaced by any JSON value
    (NaN and huge numbers included), a key deleted, an unknown key added; then, sometimes, the
    encoded bytes truncated or a byte flipped."""
    doc = json.loads(json.dumps(valid))
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = [p for p in _paths(doc) if p]
        op = draw(st.sampled_from(["replace", "delete", "add"])) if paths else "add"
        if op == "add":
            containers = [p for p in _paths(doc) if isinstance(_get(doc, p), dict)]
            if not containers:
                continue
            target = _get(doc, draw(st.sampled_from(containers)))
            target[draw(st.text(max_size=8))] = draw(JSON_VALUES)
            continue
        path = draw(st.sampled_from(paths))
        parent = _get(doc, path[:-1])
        if op == "replace":
            parent[path[-1]] = draw(JSON_VALUES)
        elif isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent.pop(path[-1])
    data = json.dumps(doc, allow_nan=True).encode()
    cut = draw(st.sampled_from(["none", "none", "truncate", "flip"]))
    if cut == "truncate" and data:
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif cut == "flip" and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:]
    return data


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc
