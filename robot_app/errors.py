"""The exception hierarchy of robot_app.

Every message says what was wrong and what to do about it. Catch `RobotAppError` at the
edges (the CLI prints its message and exits with code 2).
"""

from __future__ import annotations


class RobotAppError(Exception):
    """Base class of every error robot_app raises on purpose."""


class ConfigError(RobotAppError, ValueError):
    """A task, calibration or other config file (or value) is invalid.

    The message names the file, the field and what is allowed.
    """


class AssetError(RobotAppError):
    """A robot or scene asset is missing or does not compile (e.g. example-robot-data absent)."""


class KinematicsError(RobotAppError, ValueError):
    """Bad input to the kinematics (wrong shape, non-finite joint angles, unknown frame)."""


class ShapeError(RobotAppError, ValueError):
    """An array given to a batched function has the wrong trailing shape."""


class BackendError(RobotAppError):
    """A backend (MuJoCo or CAN) refused an operation or failed."""


class BackendStateError(BackendError):
    """An operation was called in the wrong lifecycle state (e.g. write() while INACTIVE)."""


class BackendFault(BackendError):
    """The backend is in its FAULT state (a drive fault, a stale joint, a lost bus)."""


class SafetyError(RobotAppError):
    """The safety layer refused to build (bad limits) or refused a command outright."""
