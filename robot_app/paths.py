"""Where the project's data folders live (tasks/, calibration/, models/).

They sit beside the package in a source checkout (the supported install is `pip install -e .`).
Set ROBOT_APP_ROOT to use another folder holding the same layout.
"""

from __future__ import annotations

import os
from pathlib import Path


def project_root() -> Path:
    """The folder that holds tasks/, calibration/ and models/."""
    env = os.environ.get("ROBOT_APP_ROOT")
    return Path(env).resolve() if env else Path(__file__).resolve().parent.parent


def tasks_dir() -> Path:
    return project_root() / "tasks"


def calibration_dir() -> Path:
    return project_root() / "calibration"


def models_dir() -> Path:
    return project_root() / "models" / "pr2"
