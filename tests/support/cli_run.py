"""`robot-app run reach` in its own process group-less child, as a user starts it from a
terminal: realtime pacing, output captured, Ctrl-C (SIGINT) restored to its default so the test
can stop it the way a user does."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def start_cli_run(runs: Path, budget_s: float) -> subprocess.Popen:
    """The run, writing its folder under `runs`, stopping after `budget_s` s of robot time."""
    return subprocess.Popen(
        [sys.executable, "-m", "robot_app.cli", "run", "reach", "--budget-s", f"{budget_s:g}",
         "--pacing", "realtime", "--runs-dir", str(runs)], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
