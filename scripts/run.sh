#!/usr/bin/env bash
# Set up robot_app and run the main job: a headless learning run on the MuJoCo backend.
# Default: asynchronous MB-MPO on the reach task, the simulated arm in real time, until an
# evaluation succeeds or 300 s of robot time are spent (about 5 minutes of wall time at most).
# Arguments replace the defaults, e.g.
#   scripts/run.sh shape_matching --budget-s 600
#   scripts/run.sh reach --mode sequential --algo metrpo
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if [[ $# -eq 0 ]]; then
  set -- reach --budget-s 300
fi
exec .venv/bin/robot-app run "$@"
