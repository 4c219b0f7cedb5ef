"""Task definitions (tasks/*.toml) as validated data.

A task names its scene (which fixture the scene builder adds), the held object and its three
points, the target, the initial configuration and reset noise, the control rate and horizon,
per-joint torque limits, the reward weights and the success threshold. Load with `load_task`.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BeforeValidator,
    Field,
    Strict,
    ValidationError,
    ValidatorFunctionWrapHandler,
    WrapValidator,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from robot_app.config import FiniteFloat, FrozenModel, PositiveFloat, load_toml_model
from robot_app.errors import ConfigError
from robot_app.paths import tasks_dir
from robot_app.rewards import RewardWeights
from robot_app.robot.urdf import arm_joint_limits, link_names
from robot_app.types import ARM_JOINT_NAMES

# TOML values are typed, so a number must be written as a number: Strict refuses `true` (which
# lax validation reads as 1.0) and quoted numbers such as "10". Ints are accepted as floats.
Finite = Annotated[FiniteFloat, Strict()]
Positive = Annotated[PositiveFloat, Strict()]
SCENE_KINDS = ("reach", "shape_matching", "lego_stacking")


# --- errors with a field path ---------------------------------------------------------------
# Raising a ValidationError inside a validator nests its locations under the field's, so each
# problem below is reported at its own dotted path (control.torque_limits_nm.l_wrist_roll_joint).


def _problem(loc: tuple[str | int, ...], kind: str, message: str, given: Any) -> InitErrorDetails:
    return InitErrorDetails(type=PydanticCustomError(kind, "{message}", {"message": message}),
                            loc=loc, input=given)


def _rewrapped(exc: ValidationError, strip_first: Any = None) -> list[InitErrorDetails]:
    """The problems of `exc` as they are (optionally without a leading location part)."""
    problems = []
    for error in exc.errors():
        loc = tuple(error["loc"])
        if loc and strip_first is not None and loc[0] == strip_first:
            loc = loc[1:]
        problems.append(_problem(loc, error["type"], error["msg"], error.get("input")))
    return problems


def _raise(problems: list[InitErrorDetails]) -> None:
    if problems:
        raise ValidationError.from_exception_data("task", problems)


def _three(what: str):
    """Refuse anything but a list of exactly 3 items, saying what the 3 items are."""

    def check(value: Any) -> Any:
        if not isinstance(value, (list, tuple)):
            raise PydanticCustomError("three_items", f"must be a list of 3 {what}")
        if len(value) != 3:
            raise PydanticCustomError("three_items", f"must be a list of 3 {what}, got "
                                      f"{len(value)} item(s)")
        return value

    return BeforeValidator(check)


def _numbers_only(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    """Refuse booleans and strings in a table of numbers (such as [reward]), reporting every
    such field together with the table's own problems."""
    if not isinstance(value, dict):
        return handler(value)
    bad = {k: v for k, v in value.items() if isinstance(v, (bool, str))}
    problems = [_problem((k,), "float_type", "Input should be a valid number", v)
                for k, v in bad.items()]
    try:
        result = handler({k: v for k, v in value.items() if k not in bad})
    except ValidationError as exc:
        problems += _rewrapped(exc)
    _raise(problems)
    return result


Vec3 = Annotated[tuple[Finite, Finite, Finite], _three("numbers [x, y, z]")]
_ARM_JOINTS = ", ".join(ARM_JOINT_NAMES)


def _joint_table(check: Callable[[str, float], str | None]):
    """A table of exactly the 7 arm joints, each a finite number passing `check` (which returns
    a problem or None). Reports every missing, unknown, malformed and out-of-range joint."""

    def validate(values: Any, handler: ValidatorFunctionWrapHandler) -> dict[str, float]:
        problems = []
        if isinstance(values, dict):
            problems += [_problem((n,), "missing", "required field is missing", None)
                         for n in ARM_JOINT_NAMES if n not in values]
            problems += [_problem((n,), "unknown_joint",
                                  f"not a PR2 left-arm joint (the arm joints are {_ARM_JOINTS})",
                                  values[n])
                         for n in values if n not in ARM_JOINT_NAMES]
        result = None
        try:
            result = handler(values)
        except ValidationError as exc:
            problems += _rewrapped(exc)
        if isinstance(values, dict):  # check the well-formed values even if others are not
            for name, value in values.items():
                usable = name in ARM_JOINT_NAMES and _is_finite_number(value)
                message = check(name, value) if usable else None
                if message:
                    problems.append(_problem((name,), "joint_limit", message, value))
        _raise(problems)
        return result

    return WrapValidator(validate)


def _is_finite_number(value: Any) -> bool:
    if type(value) not in (int, float):  # bool and str are refused by the strict schema
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def _within_range(name: str, value: float) -> str | None:
    lim = arm_joint_limits()[name]
    if lim.lower <= value <= lim.upper:
        return None
    return f"outside the URDF range [{lim.lower}, {lim.upper}] rad"


def _within_effort(name: str, value: float) -> str | None:
    effort = arm_joint_limits()[name].effort
    if 0.0 < value <= effort:
        return None
    return f"must be > 0 and <= the URDF effort {effort} N·m"


JointPositions = Annotated[dict[str, Finite], _joint_table(_within_range)]  # rad
TorqueLimits = Annotated[dict[str, Finite], _joint_table(_within_effort)]  # N·m


class ReachScene(FrozenModel):
    """No fixture: the held object is the gripper itself."""

    kind: Literal["reach"]


class ShapeMatchingScene(FrozenModel):
    """A box on a table with a plus-shaped hole; the matching plus-shaped peg is held."""

    kind: Literal["shape_matching"]
    arm_width_m: Positive = 0.02  # width of each bar of the plus-shaped peg
    arm_span_m: Positive = 0.06  # tip-to-tip length of each bar
    peg_length_m: Positive = 0.08
    # per side, peg to hole wall
    clearance_m: Annotated[float, Strict(), Field(gt=0.0, le=0.005)] = 0.003
    hole_depth_m: Positive = 0.04
    box_width_m: Positive = 0.16
    box_floor_m: Positive = 0.02  # thickness under the hole

    @model_validator(mode="after")
    def _fits(self):
        problems = []
        if self.arm_width_m >= self.arm_span_m:
            problems.append(_problem(("arm_width_m",), "geometry",
                                     f"must be smaller than arm_span_m = {self.arm_span_m} m",
                                     self.arm_width_m))
        if self.arm_span_m + 2 * self.clearance_m >= self.box_width_m:
            problems.append(_problem(("box_width_m",), "geometry",
                                     "must be larger than the hole (arm_span_m + 2 clearance_m = "
                                     f"{self.arm_span_m + 2 * self.clearance_m} m)",
                                     self.box_width_m))
        _raise(problems)
        return self


class LegoStackingScene(FrozenModel):
    """A 2x2 base brick with studs on a table; a hollow 2x2 brick held, to seat over the studs."""

    kind: Literal["lego_stacking"]
    stud_pitch_m: Positive = 0.016
    stud_radius_m: Positive = 0.0048
    stud_height_m: Positive = 0.0034
    brick_height_m: Positive = 0.0192
    wall_thickness_m: Positive = 0.002
    # studs to the inner walls of the held brick
    clearance_m: Annotated[float, Strict(), Field(gt=0.0, le=0.002)] = 0.001

    @property
    def brick_half_width_m(self) -> float:
        inner = self.stud_pitch_m / 2 + self.stud_radius_m + self.clearance_m
        return inner + self.wall_thickness_m


Scene = Annotated[ReachScene | ShapeMatchingScene | LegoStackingScene, Field(discriminator="kind")]


class HeldObject(FrozenModel):
    parent_frame: str = "l_gripper_tool_frame"  # URDF link the object is rigidly attached to
    offset_xyz: Vec3 = (0.0, 0.0, 0.0)  # m, object frame origin in the parent frame
    offset_rpy: Vec3 = (0.0, 0.0, 0.0)  # rad, object frame orientation in the parent frame
    points: Annotated[tuple[Vec3, Vec3, Vec3], _three("points [x, y, z]")]  # m, object frame

    @field_validator("parent_frame")
    @classmethod
    def _known_link(cls, value: str) -> str:
        if value not in link_names():
            raise ValueError(f"{value!r} is not a link of pr2.urdf; the held object hangs on a "
                             "left-arm link, usually l_gripper_tool_frame")
        return value


class Target(FrozenModel):
    """Exactly one of: a joint configuration whose FK gives the target points, or the goal pose
    of the object frame in the base frame (the fixture is placed at it)."""

    joint_positions: JointPositions | None = None  # rad
    object_xyz: Vec3 | None = None  # m, base frame
    object_rpy: Vec3 | None = None  # rad, base frame

    @model_validator(mode="after")
    def _exactly_one(self):
        by_pose = self.object_xyz is not None
        if self.joint_positions is not None and by_pose:
            _raise([_problem((), "target_kind", "give either joint_positions or object_xyz "
                             "(+ object_rpy), not both", {})])
        if self.joint_positions is None and not by_pose:
            _raise([_problem((), "target_kind", "give the target as joint_positions (a table of "
                             "the 7 arm joints) or as object_xyz (+ object_rpy), the goal pose "
                             "of the object", {})])
        if self.object_rpy is not None and not by_pose:
            _raise([_problem(("object_rpy",), "target_kind",
                             "object_rpy needs object_xyz (it is the goal pose's orientation)",
                             self.object_rpy)])
        return self


class Initial(FrozenModel):
    joint_positions: JointPositions  # rad
    # Uniform ± per joint (rad) at every reset: the starts the run is evaluated on (in-run,
    # `robot-app eval`, the panel's replay) and, unless the next field says otherwise, trained on.
    noise_rad: Annotated[float, Strict(), Field(ge=0.0, le=0.5)] = 0.0
    # Optional: the training arm's reset noise (rad, uniform ± per joint), wider than noise_rad
    # so that training sees more of the starts far off the goal that the evaluation's noise draws
    # only now and then. Evaluation keeps noise_rad, so the criterion is not touched. None (the
    # default): the training arm resets with noise_rad.
    training_noise_rad: Annotated[float | None, Strict(), Field(ge=0.0, le=0.5)] = None

    @property
    def training_noise(self) -> float:
        """The training arm's reset noise (rad, uniform ± per joint)."""
        return self.noise_rad if self.training_noise_rad is None else self.training_noise_rad


class Control(FrozenModel):
    # Hz. Limits and watchdogs scale with the period: at 0.01 Hz the per-step torque rate
    # limit would be 10,000 N·m and the watchdog 200 s, so the rate must be a real control rate.
    rate_hz: Annotated[float, Strict(), Field(ge=1.0, le=1000.0)] = 10.0
    horizon_steps: Annotated[int, Strict(), Field(gt=0, le=10_000)]
    torque_limits_nm: TorqueLimits  # N·m, per joint, never above the URDF effort


class Task(FrozenModel):
    """A validated task file. Arrays in ARM_JOINT_NAMES order come from the helpers below."""

    schema_version: Literal[1]
    name: str  # TASK_NAME: it names files (scenes, run folders), so never a path
    description: str = ""
    scene: Scene
    object: HeldObject
    target: Target
    initial: Initial
    control: Control
    reward: Annotated[RewardWeights, WrapValidator(_numbers_only)] = RewardWeights()
    success_threshold_m: Positive
    # The fraction of an in-run evaluation's episodes, in each of its two sets, that must end
    # below the pass distance (learning.telemetry). At least 0.9, issue 16's reliable criterion;
    # a task whose episodes either succeed or fail outright (an insertion that jams) may ask for
    # more: the confirmation set of 20 (the one not selected on) passes at 18 of 20 for 36 % of
    # the policies that truly do 84 %, at 19 of 20 for 15 % (docs/results.md 0.9).
    # `robot-app run --pass-rate` overrides it.
    pass_rate: Annotated[float, Strict(), Field(ge=0.9, le=1.0)] = 0.9
    # The guard band of that pass, a fraction of success_threshold_m: an episode counts towards
    # the pass below threshold x (1 - pass_margin) (learning.telemetry.pass_distance). None: the
    # learner's default, telemetry.PASS_MARGIN (0.2). It keeps a policy that ends just under the
    # threshold from passing on one set and missing on fresh episodes; a task whose successes
    # end well inside the threshold, or whose seated ends spread across it for geometric
    # reasons (lego's 1 mm clearance), may set less. `robot-app run --pass-margin` overrides it.
    pass_margin: Annotated[float, Strict(), Field(ge=0.0, lt=1.0)] | None = None
    # The size of an in-run evaluation's first set (None: the learner's default, 20), at
    # least 20 (issue 16). The pass counts whole episodes, so the first set sets how fine
    # pass_rate can be: at 20 a rate above 0.95 asks for all 20, where 25 lets 0.96 pass at
    # 24 of 25 (docs/results.md 0.28). `robot-app run --eval-episodes` overrides it.
    eval_episodes: Annotated[int, Strict(), Field(ge=20, le=1000)] | None = None
    # The size of the confirmation set, the fresh episodes run only after the first set
    # passed (None: as many as the first set). More separates a policy that truly does the
    # task from one that passed by luck: at pass_rate 0.94, 19 of 20 then 47 of 50 passes a
    # policy that truly does 88 % in 4 % of its evaluations and one at 96 % in 70 %; 19 + 19
    # of 20 in 8 % and 66 % (docs/results.md 0.12 item 6). An integer, at least 20.
    # `robot-app run --confirm-episodes` overrides it.
    confirm_episodes: Annotated[int, Strict(), Field(ge=20, le=1000)] | None = None
    # MB-MPO's trust region on this task: the mean KL one policy step may reach (None: the
    # improver's default, 0.03). Async and sequential MB-MPO use it; ME-TRPO and ME-PPO do
    # not; `robot-app run --max-kl` overrides it. Reach sets 0.06, measured on seeds 0-9
    # (docs/results.md 0.11); the insertion tasks keep the default.
    mbmpo_max_kl: Annotated[float, Strict(), Field(gt=0.0, le=1.0)] | None = None
    # Where the learner's dynamics model gets the next state's object points on this task:
    # "learned", predicted with the joints (23 outputs), or "joints", the forward kinematics
    # of its predicted joint angles, as on the arm (DynamicsConfig.points_from_joints). Async
    # and sequential runs use it; `robot-app run --model-points` overrides it. Lego stacking
    # and reach set "joints", measured on seeds 0-9 (docs/results.md 0.16, 0.17); shape matching
    # keeps "learned" (0.17: fewer passes with "joints").
    model_points: Literal["learned", "joints"] = "learned"
    # What the policy's observation normaliser is fitted to, once, on this task
    # (robot_app.learning.normaliser): "first_data", "start_to_target", or "target_log", the
    # object's points centred on their targets on a log scale (1 mm off is 0.41 apart near the
    # goal). None: the learner's default, "first_data". Async and sequential runs use it;
    # `robot-app run --obs-normalizer` overrides it.
    obs_normalizer: Literal["first_data", "start_to_target", "target_log"] | None = None
    # The fixture as a hard constraint on imagination (robot_app.learning.fixture): the
    # object's first point may pass below the fixture's entry (shape matching: the hole's mouth,
    # hole_depth_m above its target; lego stacking: the studs' top) only within this distance
    # (m) of its target's axis (base z); an imagined step that crosses farther off is blocked,
    # the arm stopped on the face, as on the arm. None (default): the learned ensemble alone.
    # Why: the ensemble puts every real jam of shape matching inside the hole (docs/results.md
    # 0.24). The arm and the evaluation are not touched. Not for reach (no fixture).
    imagined_entry_tolerance_m: Annotated[float, Strict(), Field(gt=0.0, le=0.05)] | None = None

    source: Path | None = Field(default=None, exclude=True)  # set by load_task

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version(cls, value):
        if type(value) is not int or value != 1:
            raise PydanticCustomError("schema_version", "unsupported schema_version: this version "
                                      "of robot_app reads only schema_version = 1")
        return value

    @field_validator("name", mode="before")
    @classmethod
    def _name(cls, value):
        if not isinstance(value, str) or not TASK_NAME.fullmatch(value):
            raise PydanticCustomError("task_name", "must be a name, not a path: a letter, then "
                                      "at most 63 letters, digits, '_' or '-' (it names the "
                                      "scene file and the run folders)")
        return value

    @field_validator("scene", mode="wrap")
    @classmethod
    def _scene(cls, value, handler: ValidatorFunctionWrapHandler):
        # Report scene problems at the fields as written (scene.clearance_m), without the
        # union's tag (scene.shape_matching.clearance_m), and a bad kind at scene.kind.
        kinds = ", ".join(repr(k) for k in SCENE_KINDS)
        if isinstance(value, dict):
            if "kind" not in value:
                _raise([_problem(("kind",), "scene_kind", f"required field is missing: one of "
                                 f"{kinds}", value)])
            if not isinstance(value["kind"], str) or value["kind"] not in SCENE_KINDS:
                _raise([_problem(("kind",), "scene_kind", f"must be one of {kinds}",
                                 value["kind"])])
        try:
            return handler(value)
        except ValidationError as exc:
            _raise(_rewrapped(exc, strip_first=value.get("kind") if isinstance(value, dict)
                              else None))
            raise

    @model_validator(mode="after")
    def _a_fixture_to_enter(self):
        if self.imagined_entry_tolerance_m is not None and self.scene.kind == "reach":
            _raise([_problem(("imagined_entry_tolerance_m",), "no_fixture",
                             "a reach task has no fixture to enter; remove this field (it is "
                             "for shape_matching and lego_stacking scenes)",
                             self.imagined_entry_tolerance_m)])
        return self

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


# A task's name (its file's `name`, a name given for tasks/): it names the scene file and the
# run folders, so it is a plain word, never a path ("../x", "a/b") or a line break.
TASK_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")


def available_tasks() -> list[str]:
    return sorted(p.stem for p in tasks_dir().glob("*.toml"))


def is_task_path(name_or_path: str | Path) -> bool:
    """The rule for what a task argument means: a path when it contains a slash or ends in
    .toml (tasks/reach.toml, ./my_task.toml, /abs/task); otherwise a name of a file in tasks/.
    A bare word never means a file or folder of the working directory."""
    text = str(name_or_path)
    return "/" in text or os.sep in text or text.endswith(".toml")


def load_task(name_or_path: str | Path) -> Task:
    """Load a task by name (reach: tasks/reach.toml) or by path (see is_task_path). Raises
    ConfigError on any problem: an unknown or malformed name, a bad file."""
    if is_task_path(name_or_path):
        path = Path(name_or_path)
    else:
        name = str(name_or_path)
        path = tasks_dir() / f"{name}.toml"
        if not TASK_NAME.fullmatch(name) or not path.is_file():
            raise ConfigError(f"unknown task {name!r}: available tasks are "
                              f"{available_tasks()} (files in {tasks_dir()}), or give a path "
                              f"to a task file (with a slash or ending in .toml, e.g. "
                              f"./{name}.toml)")
    task = load_toml_model(Task, path)
    return task.model_copy(update={"source": path.resolve()})
