#!/usr/bin/env bash
# Set up robot_app with its test extra (and Debian's chromium for the panel's browser tests) and
# run the default test suite (no slow or hardware tests).
# Extra arguments go to pytest. "No tests collected" (pytest exit 5) counts as a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --test || exit $?
scripts/browser.sh || exit $?   # Debian's chromium for tests/browser (the panel)
.venv/bin/python -m pytest -m "not slow and not hardware" "$@"
rc=$?
if [[ $rc -eq 5 ]]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit $rc
