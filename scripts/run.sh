#!/usr/bin/env bash
# Set up robot_app and run the main job: a headless learning run on the MuJoCo backend.
# Default: asynchronous MB-MPO on the reach task, the simulated arm in real time, until an
# evaluation passes or 450 s of robot time are spent (about 8 minutes of wall time at most).
# 450 s, not 300: with the pass margin, 4 of seeds 0-9 passed at 331-431 s (docs/results.md,
# section 0.1), and with the faster reset move still 2 at 318-328 s (section 0.5); with reach's
# trust region 0.06 (tasks/reach.toml) all 10 passed, the slowest at 359 s (section 0.11), and
# with its model's points from the joints (also tasks/reach.toml) at 154 s (section 0.17). The
# budget stays at 450 s: a slower or busier machine learns less per robot second.
# Arguments replace the defaults, e.g.
#   scripts/run.sh shape_matching --budget-s 600
#   scripts/run.sh reach --mode sequential --algo metrpo
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if [[ $# -eq 0 ]]; then
  set -- reach --budget-s 450
fi
exec .venv/bin/robot-app run "$@"
