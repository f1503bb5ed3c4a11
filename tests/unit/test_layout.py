"""The house rules of the tree, read from the import statements (AST, every .py file, function-local
imports included) and the string constants, so a breach fails here rather than at run time:

  1. shared/ never imports services/ (it is the contract every process builds on);
  2. a process (a folder of services/ other than tools/) imports shared/ and its own modules only:
     never another process, never services.tools;
  3. the pure cores never import zenoh, directly or through anything they import (shared.bus included);
  4. only the ground-truth readers (topics.GROUND_TRUTH_READERS: the sim, the logger), tools and tests
     name a sim/... topic (the run-time half of this rule is shared/bus.py's enforce_ground_truth_rule);
  5. every folder of services/ is a registered process (deploy/processes.toml, the routers, the
     supervisor) or tools/.
Plus: every module of services/ and shared/ imports, so a broken bench or tool cannot go unnoticed.
"""
from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

from shared import topics as T
from shared.process_registry import load_registry

REPO = Path(__file__).resolve().parents[2]
TOOLS = "tools"
# Processes that are not in the registry's [[process]] list: the routers (`grains router`, started by
# the supervisor) and the supervisor itself (`grains up`).
EXTRA_PROCESSES = {"router", "supervisor"}
PURE_CORES = {
    "services.sim.physics", "services.sim.scene", "services.sim.materials", "services.sim.noise",
    "services.sim.ft_model",
    "services.jamming_detector.core", "services.jamming_detector.engines",
    "services.jamming_detector.calibration", "services.jamming_detector.replay",
    "services.explorer.workflow", "services.explorer.presence_map", "services.explorer.safety",
    "services.explorer.outline", "services.explorer.oracle",
    "services.explorer.actions", "services.explorer.config", "services.explorer.planner",
    "services.explorer.bpes", "services.explorer.raster",
    # the service cores their shells wire to the bus
    "services.jamming_detector.service_core", "services.explorer.runner", "services.sim.core",
}
FORBIDDEN_IN_CORES = ("zenoh", "shared.bus")
SIM_TOPIC_NAMES = frozenset(t.name for t in T.TOPICS.values() if t.key_template.startswith("sim/"))
_SIM_KEY = re.compile(r"^sim/[\w/*$]*$")


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def repo_sources(root: Path = REPO) -> dict[str, str]:
    """module name -> source of every .py under services/ and shared/."""
    out = {}
    for top in ("services", "shared"):
        for path in sorted((root / top).rglob("*.py")):
            out[module_name(path, root)] = path.read_text()
    return out


def _is_package(name: str, sources: dict[str, str]) -> bool:
    return any(m.startswith(name + ".") for m in sources)


def imports_of(name: str, source: str, sources: dict[str, str]) -> set[str]:
    """Every module `name` imports (absolute names; `from X import y` also yields X.y when that is a module)."""
    pkg = name if _is_package(name, sources) else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod == "__future__":
                continue
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in sources)
    return found


def owner(name: str) -> str:
    """'shared', 'tools', a process name, or '' (the services package itself)."""
    parts = name.split(".")
    if parts[0] == "shared":
        return "shared"
    return parts[1] if len(parts) > 1 else ""


def _with_parents(mod: str) -> list[str]:
    parts = mod.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def _closure(start: str, graph: dict[str, set[str]]) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for dep in graph.get(m, ()):
            for d in _with_parents(dep):
                if d not in seen:
                    seen.add(d)
                    if d in graph:
                        todo.append(d)
    return seen


def _sim_topic_constants(source: str) -> list[str]:
    hits = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value in SIM_TOPIC_NAMES or _SIM_KEY.match(node.value):
                hits.append(node.value)
    return hits


def violations(sources: dict[str, str], processes: set[str], pure_cores=PURE_CORES) -> list[str]:
    graph = {m: imports_of(m, s, sources) for m, s in sources.items()}
    out = []
    for m, deps in sorted(graph.items()):
        own = owner(m)
        for dep in sorted(deps):
            if not dep.startswith("services.") and dep != "services":
                continue
            dep_own = owner(dep)
            if own == "shared":
                out.append(f"shared imports services: {m} -> {dep}")
            elif own in processes and dep_own not in ("", own):
                kind = "tools" if dep_own == TOOLS else "another process"
                out.append(f"process {own} imports {kind}: {m} -> {dep}")
    for m in sorted(pure_cores & graph.keys()):
        bad = sorted(d for d in _closure(m, graph) if d in FORBIDDEN_IN_CORES)
        if bad:
            out.append(f"pure core imports {', '.join(bad)}: {m}")
    readers = set(T.GROUND_TRUTH_READERS) | {TOOLS}
    for m, s in sorted(sources.items()):
        own = owner(m)
        if own in processes and own not in readers:
            for hit in sorted(set(_sim_topic_constants(s))):
                out.append(f"process {own} names the ground-truth topic {hit!r}: {m}")
    for own in sorted({owner(m) for m in sources} - {"shared", "", TOOLS} - processes):
        out.append(f"services/{own}/ is neither a registered process nor tools/")
    return out


def registered_processes() -> set[str]:
    return {p.name for p in load_registry().processes} | EXTRA_PROCESSES


def test_the_tree_keeps_the_house_rules():
    assert violations(repo_sources(), registered_processes()) == []


def test_the_rules_catch_a_synthetic_breach():
    procs = {"sim", "explorer", "logger"}
    tree = {
        "shared.__init__": "", "shared": "", "shared.bus": "import zenoh\n",
        "shared.leaky": "from services.sim import physics\n",
        "services": "",
        "services.sim": "", "services.sim.physics": "import numpy\n",
        "services.sim.main": "from shared import bus\nbus.subscribe('truth')\n",
        "services.explorer": "",
        "services.explorer.workflow": "from . import helper\n",
        "services.explorer.helper": "from shared.bus import ZenohBus\n",
        "services.explorer.main": ("def f():\n    from services.sim.physics import X\n"
                                   "    from services.tools.bench import y\n"
                                   "    return T.topic('scene'), 'sim/truth/probe'\n"),
        "services.tools": "", "services.tools.bench": "from services.sim import physics\nimport services.explorer\n",
        "services.stray": "",
    }
    tree.pop("shared.__init__")
    found = violations(tree, procs, pure_cores={"services.sim.physics", "services.explorer.workflow"})
    expected = [
        "shared imports services: shared.leaky -> services.sim",
        "process explorer imports another process: services.explorer.main -> services.sim.physics",
        "process explorer imports tools: services.explorer.main -> services.tools.bench",
        "pure core imports shared.bus, zenoh: services.explorer.workflow",
        "process explorer names the ground-truth topic 'scene': services.explorer.main",
        "process explorer names the ground-truth topic 'sim/truth/probe': services.explorer.main",
        "services/stray/ is neither a registered process nor tools/",
    ]
    for e in expected:
        assert e in found, (e, found)
    # what is allowed: the sim names its own topics, tools import processes, a core imports numpy
    sources_of_breaches = {v.split(": ")[-1].split(" -> ")[0] for v in found}
    assert not sources_of_breaches & {"services.sim.main", "services.tools.bench", "services.sim.physics"}


def test_the_registry_and_the_tree_agree():
    dirs = {p.name for p in (REPO / "services").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert dirs - {TOOLS} == registered_processes()
    for d in dirs:
        assert (REPO / "services" / d / "__init__.py").exists()


@pytest.mark.parametrize("top", ["shared", "services"])
def test_every_module_imports(top):
    failed = []
    for name in sorted(m for m in repo_sources() if m.split(".")[0] == top):
        try:
            importlib.import_module(name)
        except Exception as exc:  # any import-time error is what this test reports
            failed.append(f"{name}: {type(exc).__name__}: {exc}")
    assert failed == []


def test_every_import_statement_names_something_that_exists():
    # Function-local imports run only when their code path does (a demo phase, a bench): check every
    # `from services.x import y` / `import services.x.y` of the tree resolves, whatever runs it.
    import importlib.util

    missing = []
    for name, source in repo_sources().items():
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                    and node.module.split(".")[0] in ("services", "shared"):
                try:
                    mod = importlib.import_module(node.module)
                except ImportError as exc:
                    missing.append(f"{name}: from {node.module}: {exc}")
                    continue
                for alias in node.names:
                    if alias.name != "*" and not hasattr(mod, alias.name) \
                            and importlib.util.find_spec(f"{node.module}.{alias.name}") is None:
                        missing.append(f"{name}: from {node.module} import {alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] in ("services", "shared") and importlib.util.find_spec(alias.name) is None:
                        missing.append(f"{name}: import {alias.name}")
    assert missing == []
