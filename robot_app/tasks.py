"""Task definitions (tasks/*.toml) as validated data.

A task names its scene (which fixture the scene builder adds), the held object and its three
points, the target, the initial configuration and reset noise, the control rate and horizon,
per-joint torque limits, the reward weights and the success threshold. Load with `load_task`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator

from robot_app.config import FiniteFloat, FrozenModel, PositiveFloat, load_toml_model
from robot_app.errors import ConfigError
from robot_app.paths import tasks_dir
from robot_app.rewards import RewardWeights
from robot_app.types import ARM_JOINT_NAMES
from robot_app.urdf import arm_joint_limits

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
JointValues = dict[str, FiniteFloat]


def _check_joint_keys(values: dict[str, float], what: str) -> dict[str, float]:
    missing = [n for n in ARM_JOINT_NAMES if n not in values]
    unknown = [n for n in values if n not in ARM_JOINT_NAMES]
    if missing or unknown:
        raise ValueError(
            f"{what} must give exactly the 7 arm joints {list(ARM_JOINT_NAMES)}; "
            f"missing {missing}, unknown {unknown}"
        )
    return values


def _check_within_limits(values: dict[str, float], what: str) -> dict[str, float]:
    limits = arm_joint_limits()
    for name, value in values.items():
        lim = limits[name]
        if not lim.lower <= value <= lim.upper:
            raise ValueError(f"{what}.{name} = {value} rad is outside the URDF range "
                             f"[{lim.lower}, {lim.upper}] rad")
    return values


class ReachScene(FrozenModel):
    """No fixture: the held object is the gripper itself."""

    kind: Literal["reach"]


class ShapeMatchingScene(FrozenModel):
    """A box on a table with a plus-shaped hole; the matching plus-shaped peg is held."""

    kind: Literal["shape_matching"]
    arm_width_m: PositiveFloat = 0.02  # width of each bar of the plus-shaped peg
    arm_span_m: PositiveFloat = 0.06  # tip-to-tip length of each bar
    peg_length_m: PositiveFloat = 0.08
    clearance_m: Annotated[float, Field(gt=0.0, le=0.005)] = 0.003  # per side, peg to hole wall
    hole_depth_m: PositiveFloat = 0.04
    box_width_m: PositiveFloat = 0.16
    box_floor_m: PositiveFloat = 0.02  # thickness under the hole

    @model_validator(mode="after")
    def _fits(self):
        if self.arm_width_m >= self.arm_span_m:
            raise ValueError("arm_width_m must be smaller than arm_span_m")
        if self.arm_span_m + 2 * self.clearance_m >= self.box_width_m:
            raise ValueError("the hole (arm_span_m + 2 clearance_m) must fit inside box_width_m")
        return self


class LegoStackingScene(FrozenModel):
    """A 2x2 base brick with studs on a table; a hollow 2x2 brick held, to seat over the studs."""

    kind: Literal["lego_stacking"]
    stud_pitch_m: PositiveFloat = 0.016
    stud_radius_m: PositiveFloat = 0.0048
    stud_height_m: PositiveFloat = 0.0034
    brick_height_m: PositiveFloat = 0.0192
    wall_thickness_m: PositiveFloat = 0.002
    clearance_m: Annotated[float, Field(gt=0.0, le=0.002)] = 0.001  # studs to inner walls

    @property
    def brick_half_width_m(self) -> float:
        inner = self.stud_pitch_m / 2 + self.stud_radius_m + self.clearance_m
        return inner + self.wall_thickness_m


Scene = Annotated[ReachScene | ShapeMatchingScene | LegoStackingScene, Field(discriminator="kind")]


class HeldObject(FrozenModel):
    parent_frame: str = "l_gripper_tool_frame"  # URDF link the object is rigidly attached to
    offset_xyz: Vec3 = (0.0, 0.0, 0.0)  # m, object frame origin in the parent frame
    offset_rpy: Vec3 = (0.0, 0.0, 0.0)  # rad, object frame orientation in the parent frame
    points: tuple[Vec3, Vec3, Vec3]  # m, object frame


class Target(FrozenModel):
    """Exactly one of: a joint configuration whose FK gives the target points, or the goal pose
    of the object frame in the base frame (the fixture is placed at it)."""

    joint_positions: JointValues | None = None  # rad
    object_xyz: Vec3 | None = None  # m, base frame
    object_rpy: Vec3 | None = None  # rad, base frame

    @model_validator(mode="after")
    def _exactly_one(self):
        by_pose = self.object_xyz is not None
        if (self.joint_positions is not None) == by_pose:
            raise ValueError("give either joint_positions or object_xyz (+ object_rpy), not both")
        if self.object_rpy is not None and not by_pose:
            raise ValueError("object_rpy needs object_xyz")
        if self.joint_positions is not None:
            _check_joint_keys(self.joint_positions, "target.joint_positions")
            _check_within_limits(self.joint_positions, "target.joint_positions")
        return self


class Initial(FrozenModel):
    joint_positions: JointValues  # rad
    noise_rad: Annotated[float, Field(ge=0.0, le=0.5)] = 0.0  # uniform ± per joint at reset

    @field_validator("joint_positions")
    @classmethod
    def _joints(cls, values):
        return _check_within_limits(_check_joint_keys(values, "initial.joint_positions"),
                                    "initial.joint_positions")


class Control(FrozenModel):
    rate_hz: PositiveFloat = 10.0
    horizon_steps: Annotated[int, Field(gt=0, le=10_000)]
    torque_limits_nm: JointValues  # N·m, per joint, never above the URDF effort

    @field_validator("torque_limits_nm")
    @classmethod
    def _limits(cls, values):
        _check_joint_keys(values, "control.torque_limits_nm")
        efforts = arm_joint_limits()
        for name, value in values.items():
            if not 0.0 < value <= efforts[name].effort:
                raise ValueError(f"control.torque_limits_nm.{name} = {value} N·m must be > 0 and "
                                 f"<= the URDF effort {efforts[name].effort} N·m")
        return values


class Task(FrozenModel):
    """A validated task file. Arrays in ARM_JOINT_NAMES order come from the helpers below."""

    schema_version: Literal[1] = 1
    name: str = Field(min_length=1)
    description: str = ""
    scene: Scene
    object: HeldObject
    target: Target
    initial: Initial
    control: Control
    reward: RewardWeights = RewardWeights()
    success_threshold_m: PositiveFloat

    source: Path | None = Field(default=None, exclude=True)  # set by load_task

    @property
    def joint_names(self) -> tuple[str, ...]:
        return ARM_JOINT_NAMES

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control.rate_hz

    @property
    def initial_q(self) -> np.ndarray:
        return np.array([self.initial.joint_positions[n] for n in ARM_JOINT_NAMES])

    @property
    def torque_limits(self) -> np.ndarray:
        return np.array([self.control.torque_limits_nm[n] for n in ARM_JOINT_NAMES])

    @property
    def target_q(self) -> np.ndarray | None:
        jp = self.target.joint_positions
        return None if jp is None else np.array([jp[n] for n in ARM_JOINT_NAMES])

    @functools.cached_property
    def target_points(self) -> np.ndarray:
        """(3, 3) m, base frame: row i is the target of object point i."""
        from robot_app.kinematics import ArmKinematics, se3_from_xyz_rpy

        if self.target_q is not None:
            return ArmKinematics.from_task(self).fk_points(self.target_q).reshape(3, 3)
        goal = se3_from_xyz_rpy(self.target.object_xyz, self.target.object_rpy or (0, 0, 0))
        return np.array([goal.act(np.asarray(p, float)) for p in self.object.points])

    @property
    def scene_path(self) -> Path:
        """The task's MJCF scene, exported (and cached) by robot_app.scenes."""
        from robot_app.scenes import export_scene

        return export_scene(self)


def available_tasks() -> list[str]:
    return sorted(p.stem for p in tasks_dir().glob("*.toml"))


def load_task(name_or_path: str | Path) -> Task:
    """Load a task by name (a file in tasks/) or by path. Raises ConfigError on any problem."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        path = tasks_dir() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown task {str(name_or_path)!r}: available tasks are "
                              f"{available_tasks()} (files in {tasks_dir()}), or give a path")
    task = load_toml_model(Task, path)
    return task.model_copy(update={"source": path.resolve()})
