#!/usr/bin/env bash
# Set up if needed, then run the whole test suite (unit, integration, replay, smoke).
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
export OPENBLAS_NUM_THREADS=1
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
