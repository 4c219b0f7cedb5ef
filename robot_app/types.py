"""Shared vocabulary of robot_app. SI units throughout: rad, rad/s, N·m, m, s."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The 7 actuated joints of the PR2 left arm, in the order used by every array in robot_app
# (q, qd, torques, calibration, limits). Names as in example-robot-data's pr2.urdf.
ARM_JOINT_NAMES: tuple[str, ...] = (
    "l_shoulder_pan_joint",
    "l_shoulder_lift_joint",
    "l_upper_arm_roll_joint",
    "l_elbow_flex_joint",
    "l_forearm_roll_joint",
    "l_wrist_flex_joint",
    "l_wrist_roll_joint",
)
N_JOINTS = len(ARM_JOINT_NAMES)

# Observation layout: 7 q (rad), 7 qd (rad/s), 9 object-point coordinates (m, base frame).
N_POINTS = 3
OBS_DIM = 2 * N_JOINTS + 3 * N_POINTS  # 23
Q_SLICE = slice(0, N_JOINTS)
QD_SLICE = slice(N_JOINTS, 2 * N_JOINTS)
POINTS_SLICE = slice(2 * N_JOINTS, OBS_DIM)


@dataclass(frozen=True)
class JointState:
    """One reading of the arm, in ARM_JOINT_NAMES order.

    q: (7,) rad, URDF frame and zero. qd: (7,) rad/s. tau: (7,) N·m, measured joint torque.
    stamp: s, time.monotonic() when the reading was taken. robot_time: s since the backend
    connected, on the robot's clock (simulated time for MuJoCo). faults: names of the problems
    the backend detected in this reading (a stale joint, a drive fault bit, a bad frame); a
    reading with faults must not be trusted, and the safety layer latches a fault on it.
    """

    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    stamp: float
    robot_time: float
    faults: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.faults


@dataclass(frozen=True)
class SafeCommand:
    """What the safety layer lets through to a backend: the only type `Backend.write` accepts.

    torques: (7,) N·m, finite and within every limit. stages: names of the pipeline stages that
    changed the command, in order. zero_reason: why the command is zero torque (e-stop, fault,
    ...), empty when it is not forced to zero. enable: False asks the drives to disable.
    """

    torques: np.ndarray
    stages: tuple[str, ...] = ()
    zero_reason: str = ""
    enable: bool = True
    _seal: object = field(default=None, repr=False, compare=False)

    @property
    def sealed(self) -> bool:
        """True only for commands built by the safety layer (see `seal_command`)."""
        return self._seal is _SAFETY_SEAL


# Backends accept only sealed commands. This guards against a command that skipped the safety
# layer by accident (a policy writing torques directly); only robot_app.safety calls it.
_SAFETY_SEAL = object()


def seal_command(torques: np.ndarray, stages: tuple[str, ...] = (), zero_reason: str = "",
                 enable: bool = True) -> SafeCommand:
    return SafeCommand(np.asarray(torques, dtype=float).copy(), tuple(stages), zero_reason,
                       enable, _SAFETY_SEAL)
