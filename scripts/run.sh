#!/usr/bin/env bash
# Set up robot_app and run the main job headless on the MuJoCo backend.
# Until the learner lands, the main job is one scripted episode of each task.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/robot-app demo "$@"
