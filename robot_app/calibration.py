"""Per-robot calibration: versioned, validated TOML data (one file per robot in calibration/).

A calibration maps the URDF joint space of the 7 left-arm joints to the motor side of each
drive, and holds the CAN bus settings and the per-joint limits the safety layer enforces.
Every limit fails closed: NaN, inf, zero, negative or above-URDF values are a `ConfigError`.

Conventions, per joint (q: joint angle in rad, URDF frame and zero; d: direction, +1 or -1;
G: gear_ratio, motor rad per joint rad; z: zero_offset_rad, motor rad; Kt: N·m per A)::

    motor position (motor rad)    = d * G * q + z
    motor velocity (motor rad/s)  = d * G * qd
    motor torque   (motor N·m)    = d * tau / G       (ideal gearbox: no friction, 100 % efficient)
    motor current  (A)            = motor torque / Kt

so `z` is the motor encoder reading when the joint sits at its URDF zero. Each conversion has
an exact (algebraic) inverse on the same object.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any

import can.interfaces
import numpy as np
from pydantic import (AfterValidator, BeforeValidator, Field, Strict, ValidationInfo, create_model,
                      field_validator, model_validator)
from pydantic_core import PydanticCustomError

from robot_app.config import FiniteFloat, FrozenModel, PositiveFloat, load_toml_model
from robot_app.errors import ConfigError, ShapeError
from robot_app.paths import calibration_dir
from robot_app.robot.urdf import JointLimits, arm_joint_limits
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS

SCHEMA_VERSION = 1
CAN_BITRATES: tuple[int, ...] = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
CAN_INTERFACES: tuple[str, ...] = tuple(sorted(can.interfaces.VALID_INTERFACES))


def _int_in(allowed: tuple[int, ...]) -> BeforeValidator:
    """An int field (bools and floats refused) that must be one of `allowed`."""

    def check(value: Any) -> int:
        if type(value) is not int or value not in allowed:
            raise ValueError(f"must be one of {', '.join(map(str, allowed))}, got {value!r}")
        return value

    return BeforeValidator(check)


def _schema_version(value: Any) -> int:
    if type(value) is not int or value != SCHEMA_VERSION:
        raise ValueError(
            f"unsupported schema_version {value!r}; this robot_app reads only schema_version = "
            f"{SCHEMA_VERSION} (migrate the file or use a matching robot_app)"
        )
    return value


def _node_id(value: Any) -> int:
    if type(value) is not int or not 1 <= value <= 0x7F:
        raise ValueError(f"must be a CAN node id, an int in 1..0x7F (1..127), got {value!r}")
    return value


def _interface(value: Any) -> str:
    if value not in CAN_INTERFACES:
        raise ValueError(f"unknown python-can interface {value!r}; allowed: {', '.join(CAN_INTERFACES)}")
    return value


NonEmptyStr = Annotated[str, Field(min_length=1, pattern=r"\S")]


# s. A joint whose newest state is older than the state timeout is a fault; above a few 10 Hz
# control periods the arm would move blind for that long before the driver noticed.
MAX_STATE_TIMEOUT_S = 0.3
MAX_HEARTBEAT_PERIOD_S = 1.0  # s
# Plausible drive parameters (a typo of a few orders of magnitude, e.g. 1e300, is refused).
GEAR_RATIO_RANGE = (0.01, 1000.0)  # motor rad per joint rad
TORQUE_CONSTANT_RANGE_NM_PER_A = (1e-3, 100.0)  # motor N·m per A

# Numbers must be written as numbers: Strict refuses `true` and "0.05" (pydantic would otherwise
# turn them into 1.0 and 0.05 without a word); ints are fine for floats.
StrictPositive = Annotated[PositiveFloat, Strict()]
StrictFinite = Annotated[FiniteFloat, Strict()]


def _in_range(low: float, high: float, unit: str) -> Any:
    return Annotated[float, Strict(), AfterValidator(_range_check(low, high, unit))]


def _range_check(low: float, high: float, unit: str):
    def check(value: float) -> float:
        if not (math.isfinite(value) and low <= value <= high):
            raise ValueError(f"must be a number in {low:g}..{high:g} {unit}, got {value!r}")
        return value

    return check


class BusConfig(FrozenModel):
    """How to reach the drives: a python-can bus plus the state-freshness rules."""

    interface: Annotated[str, BeforeValidator(_interface)]  # python-can interface name
    channel: NonEmptyStr  # e.g. "can0" (socketcan) or "robot_app_sim" (virtual)
    bitrate: Annotated[int, _int_in(CAN_BITRATES)]  # bit/s
    # s; a joint whose newest state is older is a fault (0 < it <= MAX_STATE_TIMEOUT_S)
    state_timeout_s: _in_range(1e-4, MAX_STATE_TIMEOUT_S, "s") = 0.05
    heartbeat_period_s: _in_range(1e-3, MAX_HEARTBEAT_PERIOD_S, "s") = 0.1  # host-to-drive
    # s; the drives' own command watchdog (set in their firmware): without a command or a
    # heartbeat for this long an enabled drive trips to zero torque. The heartbeat must beat
    # faster, or a healthy host would trip its drives.
    drive_watchdog_s: _in_range(1e-3, 5.0, "s") = 0.25

    @model_validator(mode="after")
    def _heartbeat_faster_than_the_drive_watchdog(self) -> BusConfig:
        if not self.heartbeat_period_s < self.drive_watchdog_s:
            raise PydanticCustomError(
                "heartbeat_too_slow",
                "heartbeat_period_s = {hb} s must be shorter than drive_watchdog_s = {wd} s "
                "(the drives trip when no heartbeat comes for drive_watchdog_s)",
                {"hb": self.heartbeat_period_s, "wd": self.drive_watchdog_s})
        return self


class JointCalibration(FrozenModel):
    """One joint's drive calibration and limits (see the module docstring for conventions)."""

    zero_offset_rad: StrictFinite  # motor rad: motor reading at the URDF zero
    direction: Annotated[int, _int_in((1, -1))]  # +1: motor and joint turn the same way
    gear_ratio: _in_range(*GEAR_RATIO_RANGE, "motor rad per joint rad")
    torque_constant_nm_per_a: _in_range(*TORQUE_CONSTANT_RANGE_NM_PER_A, "N·m/A")  # motor side
    can_node_id: Annotated[int, BeforeValidator(_node_id)]  # 1..0x7F, unique on the bus
    velocity_limit_rad_s: StrictPositive  # joint rad/s, <= URDF velocity
    torque_limit_nm: StrictPositive  # joint N·m, <= URDF effort


class _JointsBase(FrozenModel):
    @model_validator(mode="before")
    @classmethod
    def _exactly_the_arm_joints(cls, data: Any) -> Any:
        if isinstance(data, dict):
            missing = [n for n in ARM_JOINT_NAMES if n not in data]
            unknown = [n for n in data if n not in ARM_JOINT_NAMES]
            if missing or unknown:
                raise PydanticCustomError(
                    "joint_names",
                    "missing joint table(s): {missing}; unknown joint table(s): {unknown}; "
                    "a calibration has exactly one [joints.<name>] table for each of: {allowed}",
                    {"missing": missing or "none", "unknown": unknown or "none", "allowed": ", ".join(ARM_JOINT_NAMES)},
                )
        return data

    @field_validator("*")
    @classmethod
    def _within_urdf(cls, joint: JointCalibration, info: ValidationInfo) -> JointCalibration:
        urdf: JointLimits = ((info.context or {}).get("urdf_limits") or arm_joint_limits())[info.field_name]
        for field, value, bound, what, unit in (
            ("velocity_limit_rad_s", joint.velocity_limit_rad_s, urdf.velocity, "velocity", "rad/s"),
            ("torque_limit_nm", joint.torque_limit_nm, urdf.effort, "effort", "N·m"),
        ):
            if value > bound:
                raise PydanticCustomError(
                    "above_urdf",
                    "{field} = {value} {unit} is above the URDF {what} limit {bound} {unit}; allowed: 0 < {field} <= {bound}",
                    {"field": field, "value": value, "unit": unit, "what": what, "bound": bound},
                )
        return joint

    @model_validator(mode="after")
    def _unique_node_ids(self) -> _JointsBase:
        seen: dict[int, str] = {}
        for name in ARM_JOINT_NAMES:
            node = getattr(self, name).can_node_id
            if node in seen:
                raise PydanticCustomError(
                    "duplicate_node_id",
                    "can_node_id {node} is used by both {first} and {second}; each joint needs its own node id",
                    {"node": hex(node), "first": seen[node], "second": name},
                )
            seen[node] = name
        return self


# One field per arm joint, in ARM_JOINT_NAMES order, so every error names the joint.
JointsTable = create_model("JointsTable", __base__=_JointsBase, **{n: (JointCalibration, ...) for n in ARM_JOINT_NAMES})


def _as_joint_array(x: Any, what: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape[-1:] != (N_JOINTS,):
        raise ShapeError(f"{what} must have trailing shape ({N_JOINTS},) in ARM_JOINT_NAMES order, got {arr.shape}")
    return arr


def _column(field: str, doc: str) -> cached_property:
    """A cached, read-only float64 array of one JointCalibration field in ARM_JOINT_NAMES order."""

    def get(self: Calibration) -> np.ndarray:
        arr = np.array([getattr(self.joint(n), field) for n in ARM_JOINT_NAMES], dtype=np.float64)
        arr.flags.writeable = False
        return arr

    get.__doc__ = doc
    return cached_property(get)


class Calibration(FrozenModel):
    """A robot's calibration. Arrays are float64, shape (7,), in ARM_JOINT_NAMES order, read-only.

    Conversion methods accept any shape (..., 7) and return float64 arrays of the same shape;
    they raise ShapeError on a wrong trailing shape.
    """

    schema_version: Annotated[int, BeforeValidator(_schema_version)]
    robot_id: NonEmptyStr
    description: str = ""
    bus: BusConfig
    joints: JointsTable  # type: ignore[valid-type]

    def joint(self, name: str) -> JointCalibration:
        """The calibration of joint `name`; ConfigError if it is not an arm joint."""
        if name not in ARM_JOINT_NAMES:
            raise ConfigError(f"unknown joint {name!r}; allowed: {', '.join(ARM_JOINT_NAMES)}")
        return getattr(self.joints, name)

    zero_offsets = _column("zero_offset_rad", "Motor rad at each joint's URDF zero, shape (7,).")
    directions = _column("direction", "+1.0 or -1.0 per joint, shape (7,).")
    gear_ratios = _column("gear_ratio", "Motor rad per joint rad, shape (7,).")
    torque_constants = _column("torque_constant_nm_per_a", "Motor N·m per A, shape (7,).")
    velocity_limits = _column("velocity_limit_rad_s", "Joint velocity limits, rad/s, shape (7,).")
    torque_limits = _column("torque_limit_nm", "Joint torque limits, N·m, shape (7,).")

    @property
    def node_ids(self) -> tuple[int, ...]:
        """CAN node id of each joint's drive, in ARM_JOINT_NAMES order."""
        return tuple(self.joint(n).can_node_id for n in ARM_JOINT_NAMES)

    def joint_to_motor_position(self, q: Any) -> np.ndarray:
        """Joint angles q (rad, URDF) -> motor positions (motor rad) = d * G * q + z."""
        return self.directions * self.gear_ratios * _as_joint_array(q, "q") + self.zero_offsets

    def motor_to_joint_position(self, motor_pos: Any) -> np.ndarray:
        """Motor positions (motor rad) -> joint angles (rad, URDF) = d * (motor_pos - z) / G."""
        return self.directions * (_as_joint_array(motor_pos, "motor_pos") - self.zero_offsets) / self.gear_ratios

    def joint_to_motor_velocity(self, qd: Any) -> np.ndarray:
        """Joint velocities (rad/s) -> motor velocities (motor rad/s) = d * G * qd."""
        return self.directions * self.gear_ratios * _as_joint_array(qd, "qd")

    def motor_to_joint_velocity(self, motor_vel: Any) -> np.ndarray:
        """Motor velocities (motor rad/s) -> joint velocities (rad/s) = d * motor_vel / G."""
        return self.directions * _as_joint_array(motor_vel, "motor_vel") / self.gear_ratios

    def joint_to_motor_torque(self, tau: Any) -> np.ndarray:
        """Joint torques (N·m) -> motor torques (motor N·m) = d * tau / G (ideal gearbox)."""
        return self.directions * _as_joint_array(tau, "tau") / self.gear_ratios

    def motor_to_joint_torque(self, motor_tau: Any) -> np.ndarray:
        """Motor torques (motor N·m) -> joint torques (N·m) = d * G * motor_tau (ideal gearbox)."""
        return self.directions * self.gear_ratios * _as_joint_array(motor_tau, "motor_tau")

    def joint_torque_to_motor_current(self, tau: Any) -> np.ndarray:
        """Joint torques (N·m) -> motor currents (A) = d * tau / (G * Kt)."""
        return self.joint_to_motor_torque(tau) / self.torque_constants

    def motor_current_to_joint_torque(self, current: Any) -> np.ndarray:
        """Motor currents (A) -> joint torques (N·m) = d * G * Kt * current."""
        return self.motor_to_joint_torque(_as_joint_array(current, "current") * self.torque_constants)


def available_calibrations() -> tuple[str, ...]:
    """Names accepted by `load_calibration`: the stems of calibration_dir()/*.toml, sorted."""
    folder = calibration_dir()
    return tuple(sorted(p.name[: -len(".toml")] for p in folder.glob("*.toml"))) if folder.is_dir() else ()


def load_calibration(name_or_path: str | Path, urdf_limits: Mapping[str, JointLimits] | None = None) -> Calibration:
    """Load and validate a calibration.

    A bare name (a str without a path separator or ".toml", e.g. "sim") means
    calibration_dir()/"<name>.toml"; anything else is a file path. `urdf_limits` (joint name ->
    JointLimits) replaces the installed URDF's limits as the bound for the per-joint limits.

    Raises ConfigError (naming the file, the field and what is allowed) on an unknown name, a
    missing or unreadable file, bad TOML, or any invalid field.
    """
    text = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in text and "\\" not in text and not text.endswith(".toml"):
        path = calibration_dir() / f"{text}.toml"
        if not path.is_file():
            names = ", ".join(available_calibrations()) or "none"
            raise ConfigError(
                f"unknown calibration {text!r}: no file {path}; available names: {names} "
                "(or pass a path to a .toml file)"
            )
        name_or_path = path
    return load_toml_model(Calibration, name_or_path, urdf_limits=urdf_limits)
