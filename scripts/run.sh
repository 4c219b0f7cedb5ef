#!/usr/bin/env bash
# Set up robot_app and run the main job: a headless learning run on the MuJoCo backend.
# Default: sequential MB-MPO on the reach task (about 5 min of robot time, a few minutes of
# wall time on 2 cores). Arguments replace the defaults, e.g.
#   scripts/run.sh shape_matching --mode sequential --algo metrpo --budget-s 300
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if [[ $# -eq 0 ]]; then
  set -- reach --mode sequential --algo mbmpo
fi
exec .venv/bin/robot-app run "$@"
