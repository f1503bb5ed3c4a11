#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install the project into it.
# Idempotent: a second run only checks that everything is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.grains-installed
if [[ ! -f $stamp || pyproject.toml -nt $stamp ]]; then
  # uv (Astral's installer) puts the same wheels in place in ~10 s where pip takes ~50 s, most of the
  # suite's set-up on a fresh clone (issue 12); pip does it alone when uv cannot be had.
  # --compile-bytecode: uv writes no .pyc by default, and where PYTHONDONTWRITEBYTECODE is set (this
  # machine) Python never writes them either, so every process compiled numpy, scipy and sklearn from
  # source at each start: about half of a service's start-up CPU (docs/graph.md, "Startup").
  if .venv/bin/python -m pip install --quiet --disable-pip-version-check 'uv>=0.5' >/dev/null 2>&1 \
      && .venv/bin/uv pip install --quiet --native-tls --compile-bytecode --python .venv/bin/python -e '.[dev]'; then
    :
  else
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
  fi
  touch "$stamp"
fi
