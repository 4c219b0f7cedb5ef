#!/usr/bin/env bash
# Set up robot_app with its test extra (and Debian's chromium for the panel's browser tests) and
# run the default test suite (no slow or hardware tests).
#
#   scripts/test.sh [--under-load] [PYTEST ARGS...]
#
# --under-load: start one busy-loop process per CPU core before the suite and kill them when it
#   ends (also on Ctrl-C or an error), to check that no test depends on how fast the CPU is.
# Extra arguments go to pytest (after ours, so they win: `-n 0` runs the suite in one process).
# "No tests collected" (pytest exit 5) counts as a failure.
#
# Two pytest-xdist workers, whole files per worker (module fixtures such as test_delivery's
# learned run are built once): many tests wait on subprocesses, browsers and paced arms, so
# two workers keep both cores busy. Measured on a 2-core AMD EPYC: 549 s in one process, 402 s
# with two (three gave the same 402 s: the suite is then CPU-bound). ROBOT_APP_TEST_WORKERS
# sets the count.
set -uo pipefail
cd "$(dirname "$0")/.."

under_load=0
if [[ "${1:-}" == "--under-load" ]]; then
  under_load=1
  shift
fi

scripts/setup.sh --test || exit $?
scripts/browser.sh || exit $?   # Debian's chromium for tests/browser (the panel)

hogs=()
stop_hogs() {
  for pid in "${hogs[@]}"; do
    kill "$pid" 2>/dev/null
    wait "$pid" 2>/dev/null
  done
  hogs=()
}
if [[ $under_load -eq 1 ]]; then
  trap stop_hogs EXIT
  trap 'exit 130' INT TERM   # the EXIT trap then kills the busy loops
  cores=$(nproc)
  for ((i = 0; i < cores; i++)); do
    .venv/bin/python -c "while True: pass" &
    hogs+=("$!")
  done
  echo "under load: ${#hogs[@]} busy-loop processes (pids ${hogs[*]}), one per core" >&2
fi

.venv/bin/python -m pytest -m "not slow and not hardware" \
  -n "${ROBOT_APP_TEST_WORKERS:-2}" --dist loadfile "$@"
rc=$?
stop_hogs
if [[ $rc -eq 5 ]]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit $rc
