#!/usr/bin/env bash
# Set up if needed, then run the whole test suite (unit, integration, replay, smoke, browser).
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
# The browser tests (tests/browser) drive Debian's chromium; install it when missing and we can
# (root with apt, as in CI). Already installed: nothing is asked of apt. Otherwise they skip.
if ! command -v chromium >/dev/null 2>&1 && [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
  echo "installing chromium for the browser tests ..." >&2
  (apt-get install -y -qq chromium >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium; }) \
    || echo "chromium could not be installed: the browser tests will skip" >&2
fi
export OPENBLAS_NUM_THREADS=1
# Two workers (pytest-xdist): most tests wait on the processes they start, so two at once fit 2 cores;
# GRAINS_TEST_WORKERS=0 runs everything in one process.
exec .venv/bin/python -m pytest -q -p no:cacheprovider -n "${GRAINS_TEST_WORKERS:-2}" --dist loadgroup "$@"
