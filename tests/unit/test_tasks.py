"""Task files: the shipped ones load with consistent arrays, and every bad file is one ConfigError
that starts with the file path and names each bad field by its dotted path."""

from __future__ import annotations

import copy
import itertools
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot_app.config import validate_model
from robot_app.errors import ConfigError
from robot_app.kinematics import target_points
from robot_app.paths import tasks_dir
from robot_app.robot.urdf import arm_joint_limits
from robot_app.tasks import Task, available_tasks, load_task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS

SHIPPED = ("reach", "shape_matching", "lego_stacking")
POSE_TASKS = ("shape_matching", "lego_stacking")  # targets given as object_xyz / object_rpy
JOINT_TABLES = ("initial.joint_positions", "control.torque_limits_nm")
LIMITED_JOINTS = tuple(n for n, lim in arm_joint_limits().items() if not lim.continuous)
CONTINUOUS_JOINTS = tuple(n for n, lim in arm_joint_limits().items() if lim.continuous)
REWARD_FIELDS = ("w", "v", "alpha", "velocity_weight", "torque_weight", "lateral_weight")
_counter = itertools.count()


# --- a tiny TOML writer (tomli_w is not installed) ------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+\Z")


def _toml_string(text: str) -> str:
    out = []
    for char in text:
        if char in '"\\':
            out.append("\\" + char)
        elif ord(char) < 0x20 or ord(char) == 0x7F:  # control characters must be escaped
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else _toml_string(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 'nan', 'inf', '-inf' are TOML literals too
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):  # only inside arrays: an inline table
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(data: dict[str, Any], prefix: tuple[str, ...] = ()) -> str:
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, table in ((k, v) for k, v in data.items() if isinstance(v, dict)):
        header = ".".join(_toml_key(part) for part in prefix + (key,))
        lines += ["", f"[{header}]", to_toml(table, prefix + (key,))]
    return "\n".join(lines)


# --- helpers ----------------------------------------------------------------------------------


def shipped_path(name: str) -> Path:
    return tasks_dir() / f"{name}.toml"


def task_data(name: str) -> dict[str, Any]:
    return tomllib.loads(shipped_path(name).read_text(encoding="utf-8"))


def write(folder: Path, data: dict[str, Any] | str) -> Path:
    path = folder / f"task_{next(_counter)}.toml"
    path.write_text(data if isinstance(data, str) else to_toml(data), encoding="utf-8")
    return path


def without(data: dict[str, Any], field: str) -> dict[str, Any]:
    data = copy.deepcopy(data)
    root = data
    *tables, key = field.split(".")
    for part in tables:
        data = data[part]
    del data[key]
    return root


def mutated(name: str, field: str, value: Any) -> dict[str, Any]:
    """Shipped task `name` with the dotted `field` set to `value` (a digit part indexes a list)."""
    data = task_data(name)
    table: Any = data
    *tables, key = field.split(".")
    for part in tables:
        table = table[int(part)] if isinstance(table, list) else table.setdefault(part, {})
    table[int(key) if isinstance(table, list) else key] = value
    return data


def config_error(path: Path | str, *fragments: str) -> str:
    """Load `path`, expect a ConfigError naming the file and each fragment; return the message."""
    with pytest.raises(ConfigError) as info:
        load_task(path)
    message = str(info.value)
    assert message.startswith(str(path)), f"message does not start with the path:\n{message}"
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in:\n{message}"
    return message


def problem_lines(message: str) -> list[str]:
    """The per-problem lines of a validation message, after checking its header."""
    header, *lines = message.splitlines()
    match = re.fullmatch(r".+: invalid configuration \((\d+) problem\(s\)\):", header)
    assert match, f"unexpected header: {header!r}"
    assert len(lines) == int(match.group(1)), message
    assert all(line.startswith("  - ") for line in lines), message
    return lines


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), written out independently of robot_app."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def pairwise_distances(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, float)
    return np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bad_tasks")


# --- the writer itself -------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_the_toml_writer_used_by_these_tests_round_trips_each_shipped_task(name: str) -> None:
    assert tomllib.loads(to_toml(task_data(name))) == task_data(name)


_keys = st.text("abcdefghijklmnopqrstuvwxyz_ ", min_size=1, max_size=6)
_scalars = (
    st.text(max_size=12)
    | st.booleans()
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=False)
)
_nested = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=3)
                       | st.dictionaries(_keys, inner, max_size=3), max_leaves=8)


@settings(max_examples=100, deadline=None)
@given(table=st.dictionaries(_keys, _nested, max_size=4))
def test_the_toml_writer_round_trips_junk_text_lists_and_nested_tables(table: dict) -> None:
    assert tomllib.loads(to_toml({"t": table})) == {"t": table}


# --- the shipped tasks -------------------------------------------------------------------------


def test_available_tasks_lists_exactly_the_toml_files_of_the_tasks_folder() -> None:
    names = available_tasks()
    assert set(SHIPPED) <= set(names)
    assert names == sorted(p.stem for p in tasks_dir().glob("*.toml"))


def test_the_shipped_tasks_are_exactly_the_three_of_the_product() -> None:
    # also the names of the conftest `task` fixture, which every per-task sim test runs over
    assert tuple(sorted(available_tasks())) == tuple(sorted(SHIPPED))


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_task_loads_the_same_by_name_and_by_path(name: str) -> None:
    by_name = load_task(name)
    assert by_name == load_task(shipped_path(name)) == load_task(str(shipped_path(name)))
    assert by_name.name == name and by_name.scene.kind == name
    assert by_name.source == shipped_path(name).resolve()
    assert by_name.joint_names == ARM_JOINT_NAMES


def test_an_unknown_task_name_is_a_config_error_listing_the_available_tasks() -> None:
    with pytest.raises(ConfigError) as info:
        load_task("no_such_task")
    message = str(info.value)
    assert "'no_such_task'" in message and str(tasks_dir()) in message
    for name in SHIPPED:
        assert repr(name) in message


@pytest.mark.parametrize("name", SHIPPED)
def test_joint_arrays_are_seven_floats_in_arm_joint_order(name: str) -> None:
    task, data = load_task(name), task_data(name)
    arrays = {"initial_q": ("initial", "joint_positions"), "torque_limits": ("control", "torque_limits_nm")}
    if "joint_positions" in data["target"]:
        arrays["target_q"] = ("target", "joint_positions")
    else:
        assert task.target_q is None
    for attr, (table, field) in arrays.items():
        array = getattr(task, attr)
        assert array.shape == (N_JOINTS,) and array.dtype == np.float64, attr
        np.testing.assert_array_equal(array, [data[table][field][j] for j in ARM_JOINT_NAMES])


def test_joint_arrays_follow_arm_joint_order_whatever_order_the_file_lists_the_joints(bad_dir: Path) -> None:
    data = task_data("reach")
    for table, field in (("initial", "joint_positions"), ("control", "torque_limits_nm"), ("target", "joint_positions")):
        data[table][field] = dict(reversed(list(data[table][field].items())))
    reordered, shipped = load_task(write(bad_dir, data)), load_task("reach")
    assert list(reordered.initial.joint_positions) == list(reversed(ARM_JOINT_NAMES))
    np.testing.assert_array_equal(reordered.initial_q, shipped.initial_q)
    np.testing.assert_array_equal(reordered.torque_limits, shipped.torque_limits)
    np.testing.assert_array_equal(reordered.target_q, shipped.target_q)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_torque_limits_are_positive_and_never_above_the_urdf_effort(name: str) -> None:
    efforts = np.array([arm_joint_limits()[j].effort for j in ARM_JOINT_NAMES])
    limits = load_task(name).torque_limits
    assert np.all(limits > 0) and np.all(limits <= efforts)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_initial_configuration_is_inside_the_urdf_range(name: str) -> None:
    urdf = arm_joint_limits()
    for joint, q in zip(ARM_JOINT_NAMES, load_task(name).initial_q):
        assert urdf[joint].lower <= q <= urdf[joint].upper, joint


@pytest.mark.parametrize("name", SHIPPED)
def test_control_period_is_the_inverse_of_the_control_rate(name: str) -> None:
    task = load_task(name)
    assert task.control_period_s == pytest.approx(1.0 / task_data(name)["control"]["rate_hz"])


@pytest.mark.parametrize("name", SHIPPED)
def test_target_points_are_a_finite_rigid_copy_of_the_object_points(name: str) -> None:
    task = load_task(name)
    points = target_points(task)
    assert points.shape == (3, 3) and np.all(np.isfinite(points))
    # Whether from FK (reach) or from the goal pose: a rigid motion keeps every distance.
    np.testing.assert_allclose(pairwise_distances(points), pairwise_distances(task.object.points), atol=1e-9)


@pytest.mark.parametrize("name", POSE_TASKS)
def test_pose_target_points_are_the_goal_pose_applied_to_the_object_points(name: str) -> None:
    task, target = load_task(name), task_data(name)["target"]
    rotation = rpy_matrix(*target.get("object_rpy", (0.0, 0.0, 0.0)))
    expected = np.asarray(task_data(name)["object"]["points"]) @ rotation.T + np.asarray(target["object_xyz"])
    np.testing.assert_allclose(target_points(task), expected, atol=1e-12)


_angle = st.floats(-math.pi, math.pi)
_coord = st.floats(-1.0, 1.0)
_vec = st.tuples(_coord, _coord, _coord)


@settings(max_examples=100, deadline=None)
@given(xyz=_vec, rpy=st.tuples(_angle, _angle, _angle), points=st.tuples(_vec, _vec, _vec))
def test_goal_pose_follows_the_urdf_rpy_convention_rz_ry_rx(xyz: tuple, rpy: tuple, points: tuple) -> None:
    data = task_data("shape_matching")
    data["target"] = {"object_xyz": list(xyz), "object_rpy": list(rpy)}
    data["object"]["points"] = [list(p) for p in points]
    task = validate_model(Task, data, "hypothesis")
    expected = np.asarray(points) @ rpy_matrix(*rpy).T + np.asarray(xyz)
    np.testing.assert_allclose(target_points(task), expected, atol=1e-12)


def test_object_rpy_defaults_to_no_rotation(bad_dir: Path) -> None:
    data = task_data("lego_stacking")
    data["target"] = {"object_xyz": [0.5, 0.1, 0.7]}
    task = load_task(write(bad_dir, data))
    np.testing.assert_allclose(target_points(task), np.asarray(data["object"]["points"]) + [0.5, 0.1, 0.7])


# --- malformed files: each is one ConfigError naming the file and the field -------------------


@pytest.mark.parametrize(
    "field",
    ["control.horizon_steps", "success_threshold_m", "name", "scene", "object", "object.points",
     "target", "initial", "initial.joint_positions", "control", "control.torque_limits_nm",
     "schema_version"],
)
def test_a_missing_required_field_is_named(bad_dir: Path, field: str) -> None:
    config_error(write(bad_dir, without(task_data("shape_matching"), field)), f"{field}: required field is missing")


def test_a_missing_scene_kind_is_named_with_the_allowed_kinds(bad_dir: Path) -> None:
    path = write(bad_dir, without(task_data("lego_stacking"), "scene.kind"))
    config_error(path, "scene.kind: required field is missing", "'reach', 'shape_matching', 'lego_stacking'")


@pytest.mark.parametrize("where", ["", "control", "scene", "object", "target", "initial", "reward"])
def test_an_unknown_field_is_named_wherever_it_is(bad_dir: Path, where: str) -> None:
    field = f"{where}.gain" if where else "gain"
    config_error(write(bad_dir, mutated("shape_matching", field, 1.0)), f"{field}: unknown field")


@pytest.mark.parametrize(
    ("name", "field"),
    [("reach", "clearance_m"), ("shape_matching", "stud_pitch_m"), ("lego_stacking", "box_width_m")],
)
def test_a_field_of_another_scene_kind_is_named_as_written_in_the_file(bad_dir: Path, name: str, field: str) -> None:
    message = config_error(write(bad_dir, mutated(name, f"scene.{field}", 0.01)), f"scene.{field}: unknown field")
    assert f"scene.{name}." not in message  # the union's tag is not part of the field path


@pytest.mark.parametrize("kind", ["lego", "Reach", "", 3, ["reach"], {"kind": "reach"}])
def test_a_wrong_scene_kind_is_refused_with_the_allowed_kinds(bad_dir: Path, kind: Any) -> None:
    config_error(write(bad_dir, mutated("shape_matching", "scene.kind", kind)),
                 "scene.kind: must be one of 'reach', 'shape_matching', 'lego_stacking'")


def test_a_scene_kind_that_does_not_match_the_scene_fields_names_those_fields(bad_dir: Path) -> None:
    message = config_error(write(bad_dir, mutated("shape_matching", "scene.kind", "lego_stacking")))
    lines = problem_lines(message)
    assert {line.split(":")[0].strip(" -") for line in lines} == {
        "scene.arm_width_m", "scene.arm_span_m", "scene.peg_length_m", "scene.hole_depth_m",
        "scene.box_width_m", "scene.box_floor_m",
        "scene.clearance_m"}  # 3 mm suits the peg, but is above the 2 mm allowed for a brick


@st.composite
def bad_torque_limits(draw: st.DrawFn) -> tuple[str, float, str]:
    """(joint, value, fragment of the expected message)."""
    joint = draw(st.sampled_from(ARM_JOINT_NAMES))
    effort = arm_joint_limits()[joint].effort
    non_finite = st.sampled_from([math.nan, math.inf, -math.inf]).map(lambda v: (v, "finite number"))
    non_positive = (st.sampled_from([0.0, -0.0]) | st.floats(max_value=-1e-300, allow_infinity=False)).map(
        lambda v: (v, "must be > 0"))
    above = st.floats(min_value=1e-9, max_value=1e6).map(lambda excess: (effort + excess, f"URDF effort {effort} N·m"))
    value, fragment = draw(non_finite | non_positive | above)
    return joint, value, fragment


@settings(max_examples=80, deadline=None)
@given(case=bad_torque_limits(), name=st.sampled_from(SHIPPED))
def test_a_nan_infinite_zero_negative_or_above_effort_torque_limit_is_refused(
    bad_dir: Path, case: tuple, name: str
) -> None:
    joint, value, fragment = case
    path = write(bad_dir, mutated(name, f"control.torque_limits_nm.{joint}", value))
    message = config_error(path, f"control.torque_limits_nm.{joint}: ", fragment)
    assert len(problem_lines(message)) == 1


@pytest.mark.parametrize("joint", ARM_JOINT_NAMES)
def test_a_torque_limit_equal_to_the_urdf_effort_is_allowed(bad_dir: Path, joint: str) -> None:
    effort = arm_joint_limits()[joint].effort
    task = load_task(write(bad_dir, mutated("reach", f"control.torque_limits_nm.{joint}", effort)))
    assert task.torque_limits[ARM_JOINT_NAMES.index(joint)] == effort


@pytest.mark.parametrize("table", JOINT_TABLES + ("target.joint_positions",))
@pytest.mark.parametrize("joint", [ARM_JOINT_NAMES[0], ARM_JOINT_NAMES[-1]])
def test_a_missing_joint_is_named(bad_dir: Path, table: str, joint: str) -> None:
    message = config_error(write(bad_dir, without(task_data("reach"), f"{table}.{joint}")),
                           f"{table}.{joint}: required field is missing")
    assert len(problem_lines(message)) == 1


@pytest.mark.parametrize("table", JOINT_TABLES + ("target.joint_positions",))
def test_an_unknown_joint_is_named_with_the_arm_joints(bad_dir: Path, table: str) -> None:
    path = write(bad_dir, mutated("reach", f"{table}.r_elbow_flex_joint", -1.0))
    config_error(path, f"{table}.r_elbow_flex_joint: not a PR2 left-arm joint", ", ".join(ARM_JOINT_NAMES))


def test_a_misspelt_joint_is_reported_as_both_missing_and_unknown(bad_dir: Path) -> None:
    data = task_data("lego_stacking")
    limits = data["control"]["torque_limits_nm"]
    limits["l_elbow_flex"] = limits.pop("l_elbow_flex_joint")
    message = config_error(write(bad_dir, data), "control.torque_limits_nm.l_elbow_flex_joint: required field is missing",
                           "control.torque_limits_nm.l_elbow_flex: not a PR2 left-arm joint")
    assert len(problem_lines(message)) == 2


def test_every_problem_of_a_joint_table_is_reported_at_once_each_at_its_own_joint(bad_dir: Path) -> None:
    data = task_data("shape_matching")
    limits = data["control"]["torque_limits_nm"]
    del limits["l_shoulder_pan_joint"]
    limits["r_shoulder_pan_joint"] = 1.0
    limits["l_elbow_flex_joint"] = math.nan
    limits["l_wrist_flex_joint"] = 99.0
    limits["l_wrist_roll_joint"] = "two"
    lines = problem_lines(config_error(write(bad_dir, data)))
    fields = sorted(line.split(": ")[0].removeprefix("  - ") for line in lines)
    assert fields == sorted(f"control.torque_limits_nm.{j}" for j in (
        "l_shoulder_pan_joint", "r_shoulder_pan_joint", "l_elbow_flex_joint", "l_wrist_flex_joint", "l_wrist_roll_joint"))


@pytest.mark.parametrize("joint", LIMITED_JOINTS)
@pytest.mark.parametrize("side", ["below", "above"])
def test_an_initial_joint_outside_the_urdf_range_is_refused_with_the_range(bad_dir: Path, joint: str, side: str) -> None:
    lim = arm_joint_limits()[joint]
    value = lim.lower - 1e-3 if side == "below" else lim.upper + 1e-3
    path = write(bad_dir, mutated("shape_matching", f"initial.joint_positions.{joint}", value))
    config_error(path, f"initial.joint_positions.{joint}: outside the URDF range [{lim.lower}, {lim.upper}] rad")


def test_a_target_joint_outside_the_urdf_range_is_refused(bad_dir: Path) -> None:
    path = write(bad_dir, mutated("reach", "target.joint_positions.l_wrist_flex_joint", 0.5))
    config_error(path, "target.joint_positions.l_wrist_flex_joint: outside the URDF range")


@pytest.mark.parametrize("joint", CONTINUOUS_JOINTS)
def test_a_continuous_joint_accepts_any_finite_angle(bad_dir: Path, joint: str) -> None:
    task = load_task(write(bad_dir, mutated("reach", f"initial.joint_positions.{joint}", 12.5)))
    assert task.initial_q[ARM_JOINT_NAMES.index(joint)] == 12.5


def test_a_target_with_both_joint_positions_and_object_xyz_is_refused(bad_dir: Path) -> None:
    data = mutated("shape_matching", "target.joint_positions", task_data("reach")["target"]["joint_positions"])
    config_error(write(bad_dir, data), "target: give either joint_positions or object_xyz", "not both")


def test_a_target_with_neither_joint_positions_nor_object_xyz_is_refused_saying_what_to_give(bad_dir: Path) -> None:
    data = without(without(task_data("shape_matching"), "target.object_xyz"), "target.object_rpy")
    message = config_error(write(bad_dir, data), "target: give the target as joint_positions", "object_xyz")
    assert "not both" not in message


def test_object_rpy_without_object_xyz_is_refused(bad_dir: Path) -> None:
    config_error(write(bad_dir, mutated("reach", "target.object_rpy", [0.0, 0.0, 0.0])),
                 "target.object_rpy: object_rpy needs object_xyz")


@pytest.mark.parametrize(("name", "maximum"), [("shape_matching", 0.005), ("lego_stacking", 0.002)])
def test_a_clearance_above_the_allowed_maximum_is_refused_with_the_maximum(
    bad_dir: Path, name: str, maximum: float
) -> None:
    config_error(write(bad_dir, mutated(name, "scene.clearance_m", maximum * 1.01)),
                 "scene.clearance_m: ", f"less than or equal to {maximum}")
    assert load_task(write(bad_dir, mutated(name, "scene.clearance_m", maximum))).scene.clearance_m == maximum


@pytest.mark.parametrize("name", POSE_TASKS)
@pytest.mark.parametrize("clearance", [0.0, -0.001, math.nan])
def test_a_zero_negative_or_nan_clearance_is_refused(bad_dir: Path, name: str, clearance: float) -> None:
    config_error(write(bad_dir, mutated(name, "scene.clearance_m", clearance)), "scene.clearance_m: ")


def test_a_peg_wider_than_its_span_or_a_hole_wider_than_the_box_is_refused(bad_dir: Path) -> None:
    config_error(write(bad_dir, mutated("shape_matching", "scene.arm_width_m", 0.07)),
                 "scene.arm_width_m: must be smaller than arm_span_m")
    config_error(write(bad_dir, mutated("shape_matching", "scene.box_width_m", 0.065)),
                 "scene.box_width_m: must be larger than the hole")


@pytest.mark.parametrize("noise", [-0.01, -1e-12, 0.51, math.nan, math.inf])
def test_a_negative_huge_or_non_finite_reset_noise_is_refused(bad_dir: Path, noise: float) -> None:
    config_error(write(bad_dir, mutated("reach", "initial.noise_rad", noise)), "initial.noise_rad: ")


def test_the_training_reset_noise_defaults_to_the_task_s_noise_and_can_be_wider(bad_dir: Path) -> None:
    lego = load_task(shipped_path("lego_stacking"))  # sets no training noise
    assert lego.initial.training_noise_rad is None
    assert lego.initial.training_noise == lego.initial.noise_rad == 0.02
    shape = load_task(shipped_path("shape_matching"))  # twice the spread (docs/results.md 0.25)
    assert shape.initial.training_noise == 0.04 and shape.initial.noise_rad == 0.02
    wider = load_task(write(bad_dir, mutated("shape_matching", "initial.training_noise_rad", 0.03)))
    assert wider.initial.training_noise == 0.03 and wider.initial.noise_rad == 0.02


@pytest.mark.parametrize("noise", [-0.01, 0.51, math.nan, math.inf, "0.03", True])
def test_a_bad_training_reset_noise_is_refused(bad_dir: Path, noise: Any) -> None:
    config_error(write(bad_dir, mutated("shape_matching", "initial.training_noise_rad", noise)),
                 "initial.training_noise_rad: ")


@pytest.mark.parametrize("horizon", [0, -1, 10_001, 10**30])
def test_a_horizon_outside_1_to_10000_steps_is_refused(bad_dir: Path, horizon: int) -> None:
    config_error(write(bad_dir, mutated("reach", "control.horizon_steps", horizon)), "control.horizon_steps: ")


@pytest.mark.parametrize("rate", [0.0, -10.0, math.nan, math.inf])
def test_a_zero_negative_or_non_finite_control_rate_is_refused(bad_dir: Path, rate: float) -> None:
    config_error(write(bad_dir, mutated("reach", "control.rate_hz", rate)), "control.rate_hz: ")


@pytest.mark.parametrize("threshold", [0.0, -0.01, math.nan, math.inf])
def test_a_zero_negative_or_non_finite_success_threshold_is_refused(bad_dir: Path, threshold: float) -> None:
    config_error(write(bad_dir, mutated("lego_stacking", "success_threshold_m", threshold)), "success_threshold_m: ")


def test_a_toml_syntax_error_names_the_file_and_the_line(bad_dir: Path) -> None:
    text = shipped_path("reach").read_text(encoding="utf-8")
    line = text.splitlines().index("horizon_steps = 30") + 1
    path = write(bad_dir, text.replace("horizon_steps = 30", "horizon_steps = = 30"))
    config_error(path, "not valid TOML", f"line {line}")


def test_a_missing_file_names_the_file(bad_dir: Path) -> None:
    config_error(bad_dir / "nowhere.toml", "file not found")


@pytest.mark.parametrize("version", [0, 2, "1", 1.0, True])
def test_a_schema_version_other_than_the_integer_1_is_refused(bad_dir: Path, version: Any) -> None:
    config_error(write(bad_dir, mutated("reach", "schema_version", version)),
                 "schema_version: unsupported schema_version", "reads only schema_version = 1")


@pytest.mark.parametrize("field", REWARD_FIELDS)
@pytest.mark.parametrize("weight", [-1.0, -1e-9, math.nan, math.inf, -math.inf])
def test_a_negative_or_non_finite_reward_weight_is_refused(bad_dir: Path, field: str, weight: float) -> None:
    config_error(write(bad_dir, mutated("shape_matching", f"reward.{field}", weight)), f"reward.{field}: ")


@pytest.mark.parametrize("field", REWARD_FIELDS)
def test_a_zero_reward_weight_is_refused_only_where_it_would_break_the_reward(bad_dir: Path, field: str) -> None:
    path = write(bad_dir, mutated("shape_matching", f"reward.{field}", 0.0))
    if field in ("velocity_weight", "torque_weight"):  # 0 switches a penalty off on purpose
        assert getattr(load_task(path).reward, field) == 0.0
    else:
        config_error(path, f"reward.{field}: ")


NUMERIC_FIELDS = (
    "control.rate_hz", "control.horizon_steps", "success_threshold_m", "initial.noise_rad",
    "scene.clearance_m", "scene.box_width_m", "reward.w", "reward.torque_weight",
    "control.torque_limits_nm.l_elbow_flex_joint", "initial.joint_positions.l_wrist_flex_joint",
)


@pytest.mark.parametrize("field", NUMERIC_FIELDS)
@pytest.mark.parametrize("text", ["ten", "", "1 N·m"])
def test_a_non_numeric_string_where_a_number_is_expected_is_named_with_the_value(
    bad_dir: Path, field: str, text: str
) -> None:
    expected = "valid integer" if field.endswith("horizon_steps") else "valid number"
    config_error(write(bad_dir, mutated("shape_matching", field, text)),
                 f"{field}: Input should be a {expected}", f"(given: {text!r})")


@pytest.mark.parametrize("field", NUMERIC_FIELDS)
@pytest.mark.parametrize("value", ["10", True, False])
def test_a_quoted_number_or_a_boolean_where_a_number_is_expected_is_refused(bad_dir: Path, field: str, value: Any) -> None:
    config_error(write(bad_dir, mutated("shape_matching", field, value)), f"{field}: Input should be a valid")


@pytest.mark.parametrize("field", ["object.offset_xyz", "object.points.1", "target.object_xyz", "target.object_rpy"])
@pytest.mark.parametrize("value", [[0.1, 0.2], [0.1, 0.2, 0.3, 0.4], "0.1, 0.2, 0.3"])
def test_a_vector_that_is_not_three_numbers_is_refused(bad_dir: Path, field: str, value: Any) -> None:
    config_error(write(bad_dir, mutated("shape_matching", field, value)), f"{field}: must be a list of 3 numbers [x, y, z]")


@pytest.mark.parametrize("points", [[[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]] * 4, [], 0.05])
def test_object_points_that_are_not_three_points_are_refused(bad_dir: Path, points: Any) -> None:
    config_error(write(bad_dir, mutated("reach", "object.points", points)), "object.points: must be a list of 3 points")


@pytest.mark.parametrize("value", [math.nan, math.inf, "x"])
def test_a_non_finite_object_point_coordinate_is_named_down_to_its_index(bad_dir: Path, value: Any) -> None:
    data = task_data("reach")
    data["object"]["points"][1][2] = value
    config_error(write(bad_dir, data), "object.points.1.2: ")


@pytest.mark.parametrize("name", ["", 7])
def test_an_empty_or_non_string_task_name_is_refused(bad_dir: Path, name: Any) -> None:
    config_error(write(bad_dir, mutated("reach", "name", name)), "name: ")


# --- the message format --------------------------------------------------------------------------


def test_one_message_lists_every_problem_each_on_its_own_line_with_its_field(bad_dir: Path) -> None:
    data = task_data("lego_stacking")
    data["control"]["horizon_steps"] = 0
    data["control"]["torque_limits_nm"]["l_wrist_roll_joint"] = math.nan
    data["scene"]["clearence_m"] = 0.001
    data["reward"]["alpha"] = -1.0
    del data["success_threshold_m"]
    path = write(bad_dir, data)
    message = config_error(path)
    assert message.startswith(f"{path}: invalid configuration (5 problem(s)):")
    fields = sorted(line.removeprefix("  - ").split(": ")[0] for line in problem_lines(message))
    assert fields == sorted(["control.horizon_steps", "control.torque_limits_nm.l_wrist_roll_joint",
                             "scene.clearence_m", "reward.alpha", "success_threshold_m"])


def test_a_joint_problem_names_only_that_joint_and_does_not_dump_the_table(bad_dir: Path) -> None:
    path = write(bad_dir, mutated("reach", "control.torque_limits_nm.l_wrist_flex_joint", 11.0))
    (line,) = problem_lines(config_error(path))
    assert line == ("  - control.torque_limits_nm.l_wrist_flex_joint: "
                    "must be > 0 and <= the URDF effort 10.0 N·m (given: 11.0)")


def test_a_bad_table_value_is_reported_without_dumping_it(bad_dir: Path) -> None:
    big = {f"k{i}": [float(i)] * 5 for i in range(20)}
    message = config_error(write(bad_dir, mutated("reach", "control.rate_hz", big)), "control.rate_hz: ")
    assert "k19" not in message and len(message) < 300


# --- property tests: junk anywhere is a ConfigError, never another exception ----------------------


def leaves_and_tables(data: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted path, value) of every field of `data`, tables included."""
    found = []
    for key, value in data.items():
        path = f"{prefix}{key}"
        found.append((path, value))
        if isinstance(value, dict):
            found += leaves_and_tables(value, f"{path}.")
    return found


FIELDS = {name: leaves_and_tables(task_data(name)) for name in SHIPPED}
STRING_FIELDS = {"name", "description", "scene.kind", "object.parent_frame"}

_text = st.text(max_size=20)
_huge = st.integers(min_value=2**1024, max_value=2**2000) | st.integers(min_value=-(2**2000), max_value=-(2**1024))
_junk_lists = st.lists(_text | st.booleans() | st.lists(_text, max_size=2), max_size=4)
_junk_dicts = st.dictionaries(st.text("abcxyz_", min_size=1, max_size=5), _text | st.integers() | st.floats(), max_size=3)


def wrong_kind_junk(path: str, value: Any) -> st.SearchStrategy:
    """Values that can never be valid where `value` stands."""
    if isinstance(value, dict):  # a table
        return _text | st.integers() | st.floats() | st.booleans() | _junk_lists
    if path in STRING_FIELDS:
        not_text = st.integers() | st.floats() | st.booleans() | _junk_lists.filter(bool) | _junk_dicts
        return not_text if path != "scene.kind" else not_text | _text.filter(lambda s: s not in SHIPPED)
    if isinstance(value, list):  # a vector or the list of points
        return _text | st.booleans() | st.floats() | _huge | _junk_dicts | st.lists(_text, min_size=1, max_size=4)
    return _text | st.booleans() | _huge | _junk_lists | _junk_dicts  # a number


@st.composite
def task_with_wrong_kind_junk(draw: st.DrawFn) -> tuple[str, str, Any, dict[str, Any]]:
    name = draw(st.sampled_from(SHIPPED))
    path, value = draw(st.sampled_from(FIELDS[name]))
    junk = draw(wrong_kind_junk(path, value))
    return name, path, junk, mutated(name, path, junk)


def load_expecting_only_config_errors(path: Path) -> Task | ConfigError:
    try:
        return load_task(path)
    except ConfigError as exc:
        return exc
    except Exception as exc:  # noqa: BLE001 - anything else is the bug this test looks for
        pytest.fail(f"load_task raised {type(exc).__name__} instead of ConfigError: {exc!r}")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=task_with_wrong_kind_junk())
def test_junk_of_the_wrong_type_in_any_field_is_a_config_error_naming_that_field(bad_dir: Path, case: tuple) -> None:
    _, field, junk, data = case
    path = write(bad_dir, data)
    outcome = load_expecting_only_config_errors(path)
    assert isinstance(outcome, ConfigError), f"{field} = {junk!r} was accepted"
    message = str(outcome)
    assert message.startswith(f"{path}: invalid configuration")
    assert any(line.startswith(f"  - {field}") for line in problem_lines(message)), message


_any_junk = (
    _text | st.booleans() | st.integers() | _huge | st.floats() | _junk_lists | _junk_dicts
    | st.lists(st.floats(), min_size=3, max_size=3)
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(SHIPPED), data=st.data())
def test_any_value_in_any_field_either_loads_a_sound_task_or_is_a_config_error(
    bad_dir: Path, name: str, data: st.DataObject
) -> None:
    field, _ = data.draw(st.sampled_from(FIELDS[name]), label="field")
    junk = data.draw(_any_junk, label="value")
    path = write(bad_dir, mutated(name, field, junk))
    outcome = load_expecting_only_config_errors(path)
    if isinstance(outcome, ConfigError):
        assert str(outcome).startswith(str(path)) and field.split(".")[0] in str(outcome)
        return
    efforts = np.array([arm_joint_limits()[j].effort for j in ARM_JOINT_NAMES])
    assert np.all(np.isfinite(outcome.initial_q)) and outcome.initial_q.shape == (N_JOINTS,)
    assert np.all(outcome.torque_limits > 0) and np.all(outcome.torque_limits <= efforts)
    assert 0 < outcome.control.horizon_steps <= 10_000 and math.isfinite(outcome.control_period_s)
    if outcome.target_q is None:  # the pose target is pure numpy; FK targets are covered above
        assert np.all(np.isfinite(target_points(outcome)))


@pytest.mark.parametrize("frame", ["l_gripper_tool_frme", "", "world"])
def test_an_unknown_parent_frame_of_the_held_object_is_refused_when_the_file_loads(
        bad_dir: Path, frame: str) -> None:
    path = write(bad_dir, mutated("reach", "object.parent_frame", frame))
    config_error(path, "object.parent_frame", "not a link of pr2.urdf")


# --- names and paths ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["folder", "file"])
def test_a_folder_or_file_named_like_a_task_in_the_working_directory_does_not_shadow_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str) -> None:
    monkeypatch.chdir(tmp_path)
    if kind == "folder":
        (tmp_path / "reach").mkdir()
    else:
        (tmp_path / "reach").write_text("not a task")
    assert load_task("reach").source == shipped_path("reach").resolve()


def test_a_task_argument_with_a_slash_or_ending_in_toml_is_a_path(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text(shipped_path("reach").read_text(encoding="utf-8"))
    assert load_task("mine.toml").source == load_task("./mine.toml").source \
        == (tmp_path / "mine.toml").resolve()
    with pytest.raises(ConfigError, match="unknown task 'mine'"):
        load_task("mine")  # a bare word is a name in tasks/ only
    with pytest.raises(ConfigError, match="file not found"):
        load_task("./reach")  # with a slash: a path, even where tasks/ has that name


@pytest.mark.parametrize("name", ["../outside", "a/b", "line\nbreak", "", "-reach", "re ach",
                                  "x" * 65])
def test_a_task_name_that_is_not_a_plain_word_is_refused_naming_the_field(
        bad_dir: Path, name: str) -> None:
    message = config_error(write(bad_dir, mutated("reach", "name", name)), "name: must be a name")
    assert len(problem_lines(message)) == 1


@pytest.mark.parametrize("name", ["reach_2", "Reach-B", "x" * 64])
def test_a_plain_word_is_a_valid_task_name(bad_dir: Path, name: str) -> None:
    assert load_task(write(bad_dir, mutated("reach", "name", name))).name == name


def test_lateral_fade_heights_load_from_a_task_file(bad_dir: Path) -> None:
    task = load_task(write(bad_dir, mutated("shape_matching", "reward.lateral_fade_heights_m",
                                            [0.03, 0.04])))
    assert task.reward.lateral_fade_heights_m == (0.03, 0.04)


@pytest.mark.parametrize("heights, fragment", [
    ([0.04, 0.03], "low < high"), ([0.03], "reward.lateral_fade_heights_m.1"),
    ([-0.01, 0.04], "reward.lateral_fade_heights_m.0"), ([True, 0.04], "valid number"),
    (0.04, "valid tuple"),
])
def test_malformed_lateral_fade_heights_are_refused_by_name(bad_dir: Path, heights: Any,
                                                            fragment: str) -> None:
    message = config_error(write(bad_dir, mutated(
        "shape_matching", "reward.lateral_fade_heights_m", heights)), fragment)
    assert "lateral_fade_heights_m" in message


def test_the_imagined_fixture_tolerance_is_refused_on_reach_and_outside_its_range(bad_dir: Path) -> None:
    config_error(write(bad_dir, mutated("reach", "imagined_entry_tolerance_m", 0.004)),
                 "imagined_entry_tolerance_m: a reach task has no fixture to enter")
    for bad in (0.0, -0.001, 0.06, "4 mm", True):
        config_error(write(bad_dir, mutated("shape_matching", "imagined_entry_tolerance_m", bad)),
                     "imagined_entry_tolerance_m: ")
    assert load_task(write(bad_dir, mutated("lego_stacking", "imagined_entry_tolerance_m",
                                            0.001))).imagined_entry_tolerance_m == 0.001
