"""The limits the safety layer enforces, as validated data with units and margins.

Every per-joint field is a read-only float64 array of shape (7,) in ARM_JOINT_NAMES order (a
scalar is broadcast to all 7 joints). Construction fails closed: a NaN, inf, zero or negative
limit raises SafetyError naming the field and the joint; it never means "no limit". The only
infinite values allowed are the position limits of continuous joints (lower = -inf together
with upper = +inf).

Default numbers and why:

- torque_rate_limit_nm_per_s = 100 (shoulder pan, shoulder lift, upper-arm roll, elbow flex)
  and 30 (forearm roll, wrist flex, wrist roll): 10 N·m and 3 N·m per 0.1 s period, so the
  URDF effort (30 and 10 N·m) is reached from zero in about 0.3 s and a full reversal takes
  about 0.6 s. The forearm roll goes with the wrist: its effective inertia (about 0.01 kg·m²)
  is the wrist's order, not the shoulder's (0.5 to 0.8 kg·m²).
- velocity_damping_nm_s_per_rad = limit_damping_nm_s_per_rad =
  (2.0, 3.0, 0.1, 0.4, 0.04, 0.06, 0.03): a damping torque -b·qd is held for a whole 0.1 s
  period, which overshoots (reverses the motion) once b·T/I > 1 and is unstable once > 2. The
  smallest effective joint inertias of the PR2 arm over its range (Pinocchio, 2,000 random
  configurations) are (0.52, 0.78, 0.028, 0.092, 0.010, 0.015, 0.007) kg·m²; these gains are
  about half of I/T per joint, and the largest eigenvalue of T·M⁻¹·B over the range is 0.88 < 1,
  so the hold slows every mode monotonically, without reversing it, in sample-and-hold at 10 Hz.
  A held object only adds inertia, which keeps this true.
- position_margin_rad = 0.05 rad (2.9°), watchdog_periods = 2, control_period_s = 0.1 s.
- state_timeout_s = None: a command may be built only from a state younger than
  DEFAULT_STATE_AGE_PERIODS = 3 control periods (0.3 s at 10 Hz); an older one gets zero torque
  (a hold, not a latch: the next fresh state is used again). The CAN driver checks each
  joint's frame age against the calibration's tighter bus.state_timeout_s when it reads.
- torque_mismatch: a measured joint torque outside the envelope of the last three commands
  sent (the state may predate the newest commands' arrival at the drive) by more than
  torque_mismatch_nm = 10 % of torque_limit_nm + 0.25 N·m (+ two torque quantization steps
  of the CAN protocol with a calibration: gear_ratio * 2 mN·m) in torque_mismatch_periods = 3
  consecutive new readings latches a fault: a drive applies a torque that we did not command.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from robot_app.errors import SafetyError
from robot_app.robot.urdf import arm_joint_limits
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS

if TYPE_CHECKING:
    from robot_app.calibration import Calibration
    from robot_app.tasks import Task

DEFAULT_POSITION_MARGIN_RAD = 0.05
DEFAULT_TORQUE_RATE_LIMIT_NM_PER_S = (100.0, 100.0, 100.0, 100.0, 30.0, 30.0, 30.0)
DEFAULT_DAMPING_NM_S_PER_RAD = (2.0, 3.0, 0.1, 0.4, 0.04, 0.06, 0.03)
DEFAULT_WATCHDOG_PERIODS = 2
DEFAULT_CONTROL_PERIOD_S = 0.1
DEFAULT_STATE_AGE_PERIODS = 3  # control periods
DEFAULT_TORQUE_MISMATCH_FRACTION = 0.1  # of torque_limit_nm
DEFAULT_TORQUE_MISMATCH_FLOOR_NM = 0.25  # N·m
DEFAULT_TORQUE_MISMATCH_PERIODS = 3  # consecutive readings
# Motor N·m per step of JointCommand.torque and JointState.torque in models/pr2/pr2_arm.dbc
# (a test checks it against robot_app.hal.can.frames; safety/ does not import the HAL).
CAN_TORQUE_STEP_MOTOR_NM = 0.001

_HINT = ("a NaN, inf, zero or negative limit is a config error, never 'no limit'; fix the task, "
         "the calibration or the override that gave it")


def _joint_array(name: str, value: Any) -> np.ndarray:
    """`value` as a read-only float64 (7,) array (a scalar is broadcast); SafetyError if not."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SafetyError(f"SafetyLimits.{name}: not an array of numbers ({exc})") from None
    if arr.ndim == 0:
        arr = np.full(N_JOINTS, float(arr))
    if arr.shape != (N_JOINTS,):
        raise SafetyError(f"SafetyLimits.{name} must be a number or {N_JOINTS} numbers in "
                          f"ARM_JOINT_NAMES order ({', '.join(ARM_JOINT_NAMES)}), got shape "
                          f"{arr.shape}")
    arr.flags.writeable = False
    return arr


def _refuse(name: str, arr: np.ndarray, bad: np.ndarray, unit: str, rule: str) -> None:
    if bad.any():
        joints = ", ".join(f"{ARM_JOINT_NAMES[i]} = {arr[i]!r} {unit}" for i in np.flatnonzero(bad))
        raise SafetyError(f"SafetyLimits.{name} is invalid for {joints}: {rule}; {_HINT}")


def _positive(name: str, arr: np.ndarray, unit: str) -> None:
    _refuse(name, arr, ~(np.isfinite(arr) & (arr > 0.0)), unit, "must be a finite number > 0")


def _positive_scalar(name: str, value: Any, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SafetyError(f"SafetyLimits.{name} must be a number ({unit}), got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise SafetyError(f"SafetyLimits.{name} = {value!r} {unit}: must be a finite number > 0; "
                          f"{_HINT}")
    return float(value)


def _box(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise SafetyError(f"SafetyLimits.{name} must be 3 finite numbers (x, y, z) in m, base "
                          f"frame, got {value!r}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class SafetyLimits:
    """Per-joint limits, in ARM_JOINT_NAMES order, and the gains of the safety guards.

    Raises SafetyError on any invalid value, naming the field and the joint.
    """

    torque_limit_nm: np.ndarray  # N·m, |tau| <= this
    velocity_limit_rad_s: np.ndarray  # rad/s, above it the velocity guard acts
    position_lower_rad: np.ndarray  # rad, -inf for continuous joints
    position_upper_rad: np.ndarray  # rad, +inf for continuous joints
    position_margin_rad: np.ndarray = DEFAULT_POSITION_MARGIN_RAD  # rad, guard zone inside a limit
    torque_rate_limit_nm_per_s: np.ndarray = DEFAULT_TORQUE_RATE_LIMIT_NM_PER_S  # N·m/s
    limit_damping_nm_s_per_rad: np.ndarray = DEFAULT_DAMPING_NM_S_PER_RAD  # joint-limit guard
    velocity_damping_nm_s_per_rad: np.ndarray = DEFAULT_DAMPING_NM_S_PER_RAD  # overspeed, holds
    watchdog_periods: float = DEFAULT_WATCHDOG_PERIODS  # control periods without a fresh command
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S  # s
    workspace_lower_m: np.ndarray | None = None  # (3,) m, base frame; None: no workspace box
    workspace_upper_m: np.ndarray | None = None  # (3,) m, base frame
    state_timeout_s: float | None = None  # s, oldest state for a command; None: 3 periods
    torque_mismatch_nm: np.ndarray | None = None  # N·m, measured vs commanded; None: the default
    torque_mismatch_periods: int = DEFAULT_TORQUE_MISMATCH_PERIODS  # consecutive readings

    # Derived once here so that the hot path only compares and clips.
    upper_guard_rad: np.ndarray = field(init=False, repr=False)  # upper - margin
    lower_guard_rad: np.ndarray = field(init=False, repr=False)  # lower + margin
    max_step_nm: np.ndarray = field(init=False, repr=False)  # rate limit * period
    limit_damping_saturation_rad_s: np.ndarray = field(init=False, repr=False)
    velocity_damping_saturation_rad_s: np.ndarray = field(init=False, repr=False)
    watchdog_s: float = field(init=False, repr=False)
    max_state_age_s: float = field(init=False, repr=False)  # s, state_timeout_s or 3 periods
    torque_tolerance_nm: np.ndarray = field(init=False, repr=False)  # (7,) N·m, mismatch limit

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        for name, unit in (("torque_limit_nm", "N·m"), ("velocity_limit_rad_s", "rad/s"),
                           ("position_margin_rad", "rad"), ("torque_rate_limit_nm_per_s", "N·m/s"),
                           ("limit_damping_nm_s_per_rad", "N·m·s/rad"),
                           ("velocity_damping_nm_s_per_rad", "N·m·s/rad")):
            put(name, _joint_array(name, getattr(self, name)))
            _positive(name, getattr(self, name), unit)
        lower = _joint_array("position_lower_rad", self.position_lower_rad)
        upper = _joint_array("position_upper_rad", self.position_upper_rad)
        put("position_lower_rad", lower)
        put("position_upper_rad", upper)
        continuous = (lower == -np.inf) & (upper == np.inf)
        rule = "must be finite (or -inf together with upper = +inf for a continuous joint)"
        _refuse("position_lower_rad", lower, ~(np.isfinite(lower) | continuous), "rad", rule)
        rule = "must be finite (or +inf together with lower = -inf for a continuous joint)"
        _refuse("position_upper_rad", upper, ~(np.isfinite(upper) | continuous), "rad", rule)
        margin = self.position_margin_rad
        narrow = ~continuous & ~(upper - lower > 2.0 * margin)
        _refuse("position_upper_rad", upper, narrow, "rad",
                "must exceed position_lower_rad by more than 2 * position_margin_rad")
        put("watchdog_periods", _positive_scalar("watchdog_periods", self.watchdog_periods,
                                                 "control periods"))
        put("control_period_s", _positive_scalar("control_period_s", self.control_period_s, "s"))
        if (self.workspace_lower_m is None) != (self.workspace_upper_m is None):
            raise SafetyError("SafetyLimits.workspace_lower_m and workspace_upper_m: give both "
                              "(a box, m, base frame) or neither (no workspace check)")
        if self.workspace_lower_m is not None:
            box_lo = _box("workspace_lower_m", self.workspace_lower_m)
            box_hi = _box("workspace_upper_m", self.workspace_upper_m)
            if not (box_lo < box_hi).all():
                raise SafetyError(f"SafetyLimits.workspace_upper_m {box_hi} must be above "
                                  f"workspace_lower_m {box_lo} on every axis (m)")
            put("workspace_lower_m", box_lo)
            put("workspace_upper_m", box_hi)

        def frozen(arr: np.ndarray) -> np.ndarray:
            arr.flags.writeable = False
            return arr

        put("upper_guard_rad", frozen(upper - margin))
        put("lower_guard_rad", frozen(lower + margin))
        put("max_step_nm", frozen(self.torque_rate_limit_nm_per_s * self.control_period_s))
        put("limit_damping_saturation_rad_s",
            frozen(self.torque_limit_nm / self.limit_damping_nm_s_per_rad))
        put("velocity_damping_saturation_rad_s",
            frozen(self.torque_limit_nm / self.velocity_damping_nm_s_per_rad))
        put("watchdog_s", self.watchdog_periods * self.control_period_s)
        # None stays None in the field (so replace() derives it again from the new limits);
        # the values the layer uses are the derived max_state_age_s and torque_tolerance_nm.
        timeout = (DEFAULT_STATE_AGE_PERIODS * self.control_period_s
                   if self.state_timeout_s is None else self.state_timeout_s)
        put("max_state_age_s", _positive_scalar("state_timeout_s", timeout, "s"))
        if self.torque_mismatch_nm is None:
            mismatch = frozen(DEFAULT_TORQUE_MISMATCH_FRACTION * self.torque_limit_nm
                              + DEFAULT_TORQUE_MISMATCH_FLOOR_NM)
        else:
            mismatch = _joint_array("torque_mismatch_nm", self.torque_mismatch_nm)
            put("torque_mismatch_nm", mismatch)
        _positive("torque_mismatch_nm", mismatch, "N·m")
        put("torque_tolerance_nm", mismatch)
        periods = self.torque_mismatch_periods
        if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) or periods < 1:
            raise SafetyError(f"SafetyLimits.torque_mismatch_periods must be a whole number >= 1 "
                              f"(consecutive readings), got {periods!r}")
        put("torque_mismatch_periods", int(periods))

    @property
    def has_workspace(self) -> bool:
        return self.workspace_lower_m is not None

    def replace(self, **changes: Any) -> SafetyLimits:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_task(cls, task: Task, calibration: Calibration | None = None,
                  **overrides: Any) -> SafetyLimits:
        """The limits for running `task` on a robot with `calibration` (None: URDF only).

        torque_limit_nm = min(task, calibration, URDF effort); velocity_limit_rad_s =
        min(calibration, URDF velocity); positions from the URDF; control_period_s from the task.
        Overrides of those limits can only tighten them (elementwise min, or max for
        position_lower_rad); any other field is replaced. With a calibration the default
        torque_mismatch_nm also allows the CAN protocol's quantization (see the module doc).
        Raises SafetyError on an unknown override or an invalid value.
        """
        allowed = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(overrides) - allowed)
        if unknown:
            raise SafetyError(f"SafetyLimits.from_task: unknown field(s) {unknown}; allowed: "
                              f"{', '.join(sorted(allowed))}")
        urdf = arm_joint_limits()

        def column(attr: str) -> np.ndarray:
            return np.array([getattr(urdf[name], attr) for name in ARM_JOINT_NAMES])

        torque = np.minimum(np.asarray(task.torque_limits, dtype=float), column("effort"))
        velocity = column("velocity")
        if calibration is not None:
            torque = np.minimum(torque, calibration.torque_limits)
            velocity = np.minimum(velocity, calibration.velocity_limits)
        values: dict[str, Any] = {
            "torque_limit_nm": torque, "velocity_limit_rad_s": velocity,
            "position_lower_rad": column("lower"), "position_upper_rad": column("upper"),
            "control_period_s": task.control_period_s,
        }
        tighten = {"torque_limit_nm": np.minimum, "velocity_limit_rad_s": np.minimum,
                   "position_lower_rad": np.maximum, "position_upper_rad": np.minimum}
        for name, value in overrides.items():
            if name in tighten:  # NaN propagates through min/max and is refused below
                value = tighten[name](values[name], _joint_array(name, value))
            values[name] = value
        if calibration is not None and "torque_mismatch_nm" not in overrides:
            # + one quantization step for the command and one for the measured torque, in
            # joint N·m (a drive's torque step is gear_ratio times its motor step)
            values["torque_mismatch_nm"] = (
                DEFAULT_TORQUE_MISMATCH_FRACTION * np.asarray(values["torque_limit_nm"], float)
                + DEFAULT_TORQUE_MISMATCH_FLOOR_NM
                + 2 * CAN_TORQUE_STEP_MOTOR_NM * np.asarray(calibration.gear_ratios, float))
        return cls(**values)
