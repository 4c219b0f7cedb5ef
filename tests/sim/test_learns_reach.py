"""The product's promise, end to end: `robot-app run reach` learns the skill to the reliable
criterion and delivers a policy that does it on fresh episodes (issue 16). Slow (about 5 min of
real time, the arm in real time as the main job runs it): `.venv/bin/pytest -m slow`.

Seed 2 passed on every measured set of seeds 0-9 (docs/results.md, section 0; at 98.6 s of
robot time with the task file's points from the joints, 0.17); the grid
(`robot-app experiments grid`) and benchmarks report the times, this test only the outcome."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SEED = 2
BUDGET_S = 450  # scripts/run.sh's default


# The suite's 300 s pytest-timeout (pyproject.toml) is shorter than the run itself (450 s of
# robot time in real time, then 50 episodes of evaluation): the subprocesses' own timeouts bound
# this test, and the outer one only catches a hang beyond them.
@pytest.mark.slow
@pytest.mark.timeout(BUDGET_S * 4 + 600 + 120)
def test_robot_app_run_reach_passes_and_its_delivered_policy_succeeds_on_fresh_episodes(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "robot_app.cli", "run", "reach", "--budget-s", str(BUDGET_S),
         "--seed", str(SEED), "--runs-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=BUDGET_S * 4, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "evaluation success" in run.stdout, run.stdout[-2000:]
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    status = json.loads((run_dir / "status.json").read_text())
    assert status["state"] == "completed" and status["limit"] == "success", status["reason"]
    assert status["delivered_policy"] == "checkpoints/success.pt"
    assert status["success_robot_time_s"] <= BUDGET_S

    evaluated = subprocess.run(
        [sys.executable, "-m", "robot_app.cli", "eval", str(run_dir), "--episodes", "50",
         "--no-video", "--no-plot", "--json"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    report = json.loads(evaluated.stdout)
    assert report["checkpoint"].endswith("success.pt")
    assert report["success_rate"] >= 0.9, report["final_distances_m"]
