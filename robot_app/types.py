"""Shared vocabulary of robot_app. SI units throughout: rad, rad/s, N·m, m, s."""

from __future__ import annotations

import hashlib
import hmac
import secrets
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

    torques: (7,) N·m, finite and within every limit; a read-only array over immutable bytes
    (it cannot be made writeable again). stages: names of the pipeline stages that changed the
    command, in order. zero_reason: why the command is zero torque (e-stop, fault, ...), empty
    when it is not forced to zero. enable: False asks the drives to disable. torque_limit_nm:
    (7,) N·m, the limits the safety layer checked the torques against; `Backend.write` checks
    them again.

    The seal is a keyed digest of every field, made by `seal_command` with a secret of this
    process: a command built any other way, edited with `dataclasses.replace`, or whose fields
    were swapped with object.__setattr__ is not `sealed`, and backends refuse it.
    """

    torques: np.ndarray
    stages: tuple[str, ...] = ()
    zero_reason: str = ""
    enable: bool = True
    torque_limit_nm: np.ndarray = field(default_factory=lambda: _frozen_array(np.full(N_JOINTS, np.inf)))
    _seal: bytes = field(default=b"", repr=False, compare=False)

    @property
    def sealed(self) -> bool:
        """True only for an unaltered command built by the safety layer (see `seal_command`)."""
        try:
            expected = _digest(self.torques, self.stages, self.zero_reason, self.enable,
                               self.torque_limit_nm)
        except (TypeError, ValueError, AttributeError):
            return False
        return isinstance(self._seal, bytes) and hmac.compare_digest(self._seal, expected)


# Backends accept only sealed commands. This guards against a command that skipped the safety
# layer (a policy writing torques directly) or was edited after it; only robot_app.safety calls
# seal_command. The key never leaves the process (a forked worker inherits it, which is fine:
# it runs the same safety layer).
_SEAL_KEY = secrets.token_bytes(32)


def _frozen_array(values) -> np.ndarray:
    """A float64 (7,) array over an immutable bytes buffer: flags.writeable cannot be set."""
    data = np.ascontiguousarray(values, dtype=np.float64).tobytes()
    return np.frombuffer(data, dtype=np.float64)


def _digest(torques, stages, zero_reason, enable, limits) -> bytes:
    torques = np.ascontiguousarray(torques, dtype=np.float64)
    limits = np.ascontiguousarray(limits, dtype=np.float64)
    if torques.shape != (N_JOINTS,) or limits.shape != (N_JOINTS,):
        raise ValueError("a SafeCommand holds 7 torques and 7 limits")
    text = repr((tuple(str(s) for s in stages), str(zero_reason), bool(enable))).encode()
    return hmac.new(_SEAL_KEY, torques.tobytes() + limits.tobytes() + text,
                    hashlib.sha256).digest()


def seal_command(torques: np.ndarray, stages: tuple[str, ...] = (), zero_reason: str = "",
                 enable: bool = True, torque_limit_nm=None) -> SafeCommand:
    """A sealed SafeCommand (robot_app.safety only). torque_limit_nm: (7,) N·m the torques were
    checked against (None: no limit recorded, inf; the safety layer always gives its own)."""
    tau = _frozen_array(torques)
    limits = _frozen_array(np.full(N_JOINTS, np.inf) if torque_limit_nm is None
                           else torque_limit_nm)
    stages, zero_reason, enable = tuple(stages), str(zero_reason), bool(enable)
    return SafeCommand(tau, stages, zero_reason, enable, limits,
                       _digest(tau, stages, zero_reason, enable, limits))
