#!/usr/bin/env bash
# Lint, type-check and run the test suite.
#   scripts/test.sh            everything (what CI runs)
#   scripts/test.sh --fast     the fast lane: lint, types and the tests not marked slow or browser (a few minutes)
# Other arguments go to pytest (e.g. scripts/test.sh tests/core -k transforms).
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
[ "$fast" = 1 ] && args=(-m "not slow and not browser" "${args[@]}")
set +e
.venv/bin/python -m pytest "${args[@]}"
rc=$?
set -e
# pytest exits 5 when it collected no test: that is a failure here, not a pass.
if [ "$rc" = 5 ]; then echo "test.sh: no tests were collected" >&2; exit 1; fi
exit "$rc"
