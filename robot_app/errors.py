"""The exception hierarchy of robot_app.

Every message says what was wrong and what to do about it. Catch `RobotAppError` at the
edges; the CLI prints its message and exits with `exit_code(exc)`:

    EXIT_BAD_INPUT (2)  BadInput: the caller's input was wrong (an option, a file, a name, a run
                        folder): change it and try again. Also any RobotAppError that is a
                        ValueError (the caller passed a wrong value), e.g. a gym env id.
    EXIT_FAILURE (1)    every other RobotAppError: the input was fine but something failed (a
                        worker crashed, a backend faulted, the bus is down, an asset is missing
                        from the installation); and any unexpected exception (a bug).

Which class is which (classes defined elsewhere named by module):

    bad input (2)   ConfigError, KinematicsError, ShapeError, SafetyError (limits from a task or
                    calibration), runs.RunError (+ RunInUse), learning.buffer.TransitionError and
                    learning.gym_learner.GymEnvError (ValueErrors)
    failure (1)     AssetError, BackendError (BackendStateError, BackendFault,
                    hal.can.frames.FrameError), control.loop.ControlLoopError,
                    learning.runtime.base.WorkerCrashed, learning.servers.ServerError,
                    learning.dynamics.DynamicsError, evaluation.video.RenderError,
                    panel.session.PanelError
"""

from __future__ import annotations

EXIT_FAILURE = 1  # the input was fine, the work failed (a crash, a fault, a bug)
EXIT_BAD_INPUT = 2  # the input was wrong: the message says what to change


class RobotAppError(Exception):
    """Base class of every error robot_app raises on purpose (a failure: exit code 1)."""


class BadInput(RobotAppError):
    """The caller's input is wrong: an option, a file, a name, a run folder (exit code 2)."""


class ConfigError(BadInput, ValueError):
    """A task, calibration or other config file (or value) is invalid.

    The message names the file, the field and what is allowed.
    """


class AssetError(RobotAppError):
    """A robot or scene asset is missing or does not compile (e.g. example-robot-data absent)."""


class KinematicsError(BadInput, ValueError):
    """Bad input to the kinematics (wrong shape, non-finite joint angles, unknown frame)."""


class ShapeError(BadInput, ValueError):
    """An array given to a batched function has the wrong trailing shape."""


class BackendError(RobotAppError):
    """A backend (MuJoCo or CAN) refused an operation or failed."""


class BackendStateError(BackendError):
    """An operation was called in the wrong lifecycle state (e.g. write() while INACTIVE)."""


class BackendFault(BackendError):
    """The backend is in its FAULT state (a drive fault, a stale joint, a lost bus)."""


class FaultLatched(BackendFault):
    """A fault of the arm is latched (a stale joint, a drive fault, a bus error): no episode
    starts until the operator resets it. An episode boundary never clears it."""


class RunStopped(RobotAppError):
    """The run was told to stop (Stop, Ctrl-C, the supervisor's death) in the middle of a
    move: the arm was left at zero torque and the move abandoned."""


class SafetyError(BadInput):
    """The safety layer refused to build (bad limits) or refused a command outright."""


def exit_code(exc: BaseException) -> int:
    """The CLI's exit code for exc: EXIT_BAD_INPUT for bad input, else EXIT_FAILURE."""
    if isinstance(exc, BadInput):
        return EXIT_BAD_INPUT
    if isinstance(exc, RobotAppError) and isinstance(exc, ValueError):  # a wrong value given
        return EXIT_BAD_INPUT
    return EXIT_FAILURE
