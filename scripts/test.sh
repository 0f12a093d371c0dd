#!/usr/bin/env bash
# Lint, type-check and run the test suite.
#   scripts/test.sh            everything (what CI runs)
#   scripts/test.sh --fast     the fast lane: lint, types and the tests not marked slow or browser (a few minutes)
#   scripts/test.sh ARGS...    lint, types, then pytest ARGS (e.g. scripts/test.sh tests/core -k transforms)
# The whole run uses both cores: the browser tests (a studio with four simulated sensors and chromium, mostly
# waiting on them) and the batch test (a Dask cluster) run beside the core tests (pure computation, one core),
# then the rest of the app's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
fast=0
args=()
for a in "$@"; do
  if [ "$a" = "--fast" ]; then fast=1; else args+=("$a"); fi
done
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
pytest_rc() { if [ "$1" = 5 ]; then echo "test.sh: no tests were collected" >&2; echo 1; else echo "$1"; fi; }

set +e
if [ "$fast" = 1 ] || [ "${#args[@]}" -gt 0 ]; then
  [ "$fast" = 1 ] && args=(-m "not slow and not browser" "${args[@]}")
  .venv/bin/python -m pytest "${args[@]}"
  exit "$(pytest_rc $?)"
fi
browser=(tests/app/studio/test_browser.py tests/app/viewer/test_browser.py tests/app/test_batch.py)
log=$(mktemp)
.venv/bin/python -m pytest -p no:cacheprovider "${browser[@]}" >"$log" 2>&1 &
pid=$!
.venv/bin/python -m pytest tests/core
core=$(pytest_rc $?)
wait "$pid"
web=$(pytest_rc $?)
echo "---- browser and batch tests (run beside tests/core) ----"
cat "$log"
rm -f "$log"
.venv/bin/python -m pytest tests/app "${browser[@]/#/--ignore=}"
app=$(pytest_rc $?)
set -e
echo "test.sh: tests/core exit $core, browser and batch tests exit $web, the rest of tests/app exit $app" >&2
[ "$core" = 0 ] && [ "$web" = 0 ] && [ "$app" = 0 ]
