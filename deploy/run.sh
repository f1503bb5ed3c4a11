#!/usr/bin/env bash
# Set up if needed, then run `grains ARGS...` from the project's environment.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
export OPENBLAS_NUM_THREADS=1
exec .venv/bin/grains "$@"
