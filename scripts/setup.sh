#!/usr/bin/env bash
# Set up robot_app in ./.venv (idempotent): a virtual environment with every dependency pinned
# by constraints.txt (torch==2.13.0, the CPU build), robot_app installed in editable mode.
#   scripts/setup.sh           runtime dependencies
#   scripts/setup.sh --test    plus the test extra (pytest, hypothesis, playwright)
set -euo pipefail
cd "$(dirname "$0")/.."
extras=""
[[ "${1:-}" == "--test" ]] && extras="[test]"
python=${PYTHON:-python3}
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "robot_app needs Python >= 3.11 (found $("$python" --version 2>&1)); set PYTHON=..." >&2
  exit 2
fi
[[ -x .venv/bin/python ]] || "$python" -m venv .venv
# Installs are quiet unless they fail; the constraints file pins every package version.
.venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install --quiet --disable-pip-version-check \
  -c constraints.txt -e ".${extras}"
echo "robot_app is installed in .venv ($(.venv/bin/python -c 'import robot_app; print(robot_app.__version__)'))"
