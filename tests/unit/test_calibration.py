"""Calibration files: the shipped ones load, conversions invert, and every bad input is a ConfigError."""

from __future__ import annotations

import itertools
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_app.calibration import (
    CAN_BITRATES,
    Calibration,
    available_calibrations,
    load_calibration,
)
from robot_app.config import validate_model
from robot_app.errors import ConfigError, ShapeError
from robot_app.paths import calibration_dir
from robot_app.robot.urdf import arm_joint_limits
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS

SHIPPED = ("sim", "pr2_left_arm.example")
LIMIT_FIELDS = ("velocity_limit_rad_s", "torque_limit_nm", "gear_ratio", "torque_constant_nm_per_a")
_counter = itertools.count()


# --- a tiny TOML writer (tomli_w is not installed) ------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 'nan', 'inf', '-inf' are TOML literals too
    if isinstance(value, str):
        return json.dumps(value)
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(data: dict[str, Any], prefix: tuple[str, ...] = ()) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, table in ((k, v) for k, v in data.items() if isinstance(v, dict)):
        lines += ["", f"[{'.'.join(prefix + (key,))}]", to_toml(table, prefix + (key,))]
    return "\n".join(lines)


def sim_data() -> dict[str, Any]:
    return tomllib.loads((calibration_dir() / "sim.toml").read_text(encoding="utf-8"))


def write(folder: Path, data: dict[str, Any] | str) -> Path:
    path = folder / f"cal_{next(_counter)}.toml"
    path.write_text(data if isinstance(data, str) else to_toml(data), encoding="utf-8")
    return path


def config_error(path: Path | str, *fragments: str) -> str:
    """Load `path`, expect a ConfigError naming the file and each fragment; return the message."""
    with pytest.raises(ConfigError) as info:
        load_calibration(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in:\n{message}"
    return message


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bad_calibrations")


# --- the shipped files ------------------------------------------------------------------------


def test_the_toml_writer_used_by_these_tests_round_trips_sim_toml() -> None:
    assert tomllib.loads(to_toml(sim_data())) == sim_data()


def test_available_calibrations_lists_the_shipped_files() -> None:
    assert set(SHIPPED) <= set(available_calibrations())


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_calibration_loads_by_name_and_by_path(name: str) -> None:
    by_name = load_calibration(name)
    assert by_name == load_calibration(calibration_dir() / f"{name}.toml")
    assert by_name.schema_version == 1 and by_name.robot_id
    assert len(set(by_name.node_ids)) == N_JOINTS


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_joint_limit_is_at_or_below_the_urdf(name: str) -> None:
    cal, urdf = load_calibration(name), arm_joint_limits()
    for joint in ARM_JOINT_NAMES:
        assert 0 < cal.joint(joint).velocity_limit_rad_s <= urdf[joint].velocity
        assert 0 < cal.joint(joint).torque_limit_nm <= urdf[joint].effort


def test_sim_calibration_is_the_identity_on_the_virtual_bus() -> None:
    cal = load_calibration("sim")
    assert (cal.bus.interface, cal.bus.channel, cal.bus.bitrate) == ("virtual", "robot_app_sim", 1_000_000)
    assert cal.node_ids == tuple(range(1, 8))
    q = np.linspace(-1.0, 1.0, N_JOINTS)
    for convert in (cal.joint_to_motor_position, cal.joint_to_motor_velocity, cal.joint_to_motor_torque):
        np.testing.assert_array_equal(convert(q), q)
    urdf = arm_joint_limits()
    np.testing.assert_array_equal(cal.velocity_limits, [urdf[j].velocity for j in ARM_JOINT_NAMES])
    np.testing.assert_array_equal(cal.torque_limits, [urdf[j].effort for j in ARM_JOINT_NAMES])


def test_example_calibration_is_a_non_trivial_arm_on_can0() -> None:
    cal, urdf = load_calibration("pr2_left_arm.example"), arm_joint_limits()
    assert (cal.bus.interface, cal.bus.channel, cal.bus.bitrate) == ("socketcan", "can0", 1_000_000)
    assert cal.node_ids == tuple(range(0x11, 0x18))
    assert -1.0 in cal.directions and 1.0 in cal.directions
    assert np.all(cal.zero_offsets != 0.0) and np.all(cal.gear_ratios > 1.0)
    assert all(cal.joint(j).velocity_limit_rad_s < urdf[j].velocity for j in ARM_JOINT_NAMES)


def test_arrays_are_read_only_float64_in_joint_name_order() -> None:
    cal = load_calibration("pr2_left_arm.example")
    for name in ("zero_offsets", "directions", "gear_ratios", "torque_constants", "velocity_limits", "torque_limits"):
        arr = getattr(cal, name)
        assert arr.dtype == np.float64 and arr.shape == (N_JOINTS,) and not arr.flags.writeable
    assert cal.gear_ratios[3] == cal.joint("l_elbow_flex_joint").gear_ratio
    assert cal.directions[1] == cal.joint(ARM_JOINT_NAMES[1]).direction


def test_asking_for_a_joint_that_is_not_an_arm_joint_lists_the_arm_joints() -> None:
    with pytest.raises(ConfigError, match="l_wrist_roll_joint"):
        load_calibration("sim").joint("r_elbow_flex_joint")


# --- conversions ------------------------------------------------------------------------------


def test_conversions_follow_the_documented_convention() -> None:
    data = sim_data()
    data["joints"]["l_shoulder_pan_joint"].update(direction=-1, gear_ratio=10.0, zero_offset_rad=2.0, torque_constant_nm_per_a=0.5)
    cal = validate_model(Calibration, data, "test")
    x = np.zeros(N_JOINTS)
    x[0] = 0.5
    assert cal.joint_to_motor_position(x)[0] == pytest.approx(-10.0 * 0.5 + 2.0)  # d*G*q + z
    assert cal.joint_to_motor_velocity(x)[0] == pytest.approx(-5.0)  # d*G*qd
    assert cal.joint_to_motor_torque(x)[0] == pytest.approx(-0.05)  # d*tau/G
    assert cal.joint_torque_to_motor_current(x)[0] == pytest.approx(-0.1)  # d*tau/(G*Kt)


def test_conversions_accept_batches_and_refuse_a_wrong_trailing_shape() -> None:
    cal = load_calibration("pr2_left_arm.example")
    batch = np.ones((4, 3, N_JOINTS))
    assert cal.joint_to_motor_position(batch).shape == batch.shape
    np.testing.assert_allclose(cal.motor_to_joint_position(cal.joint_to_motor_position(batch)), batch)
    with pytest.raises(ShapeError, match=r"\(7,\)"):
        cal.joint_to_motor_torque(np.ones(6))


_finite = st.floats(-50.0, 50.0, allow_nan=False)
_joint = st.fixed_dictionaries(
    {
        "zero_offset_rad": st.floats(-1e3, 1e3, allow_nan=False),
        "direction": st.sampled_from([1, -1]),
        "gear_ratio": st.floats(0.01, 500.0),
        "torque_constant_nm_per_a": st.floats(1e-3, 10.0),
    }
)


@settings(max_examples=200, deadline=None)
@given(params=st.lists(_joint, min_size=N_JOINTS, max_size=N_JOINTS), x=st.lists(_finite, min_size=N_JOINTS, max_size=N_JOINTS))
def test_each_joint_to_motor_conversion_and_its_inverse_round_trip(params: list[dict], x: list[float]) -> None:
    data = sim_data()
    for name, p in zip(ARM_JOINT_NAMES, params):
        data["joints"][name].update(p)
    cal = validate_model(Calibration, data, "hypothesis")
    x = np.array(x)
    pairs = [
        (cal.joint_to_motor_position, cal.motor_to_joint_position),
        (cal.joint_to_motor_velocity, cal.motor_to_joint_velocity),
        (cal.joint_to_motor_torque, cal.motor_to_joint_torque),
        (cal.joint_torque_to_motor_current, cal.motor_current_to_joint_torque),
    ]
    for forward, inverse in pairs:
        np.testing.assert_allclose(inverse(forward(x)), x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(forward(inverse(x)), x, rtol=1e-12, atol=1e-9)


# --- malformed files: each is a ConfigError naming the file and the field ---------------------


def test_a_missing_joint_table_is_named(bad_dir: Path) -> None:
    data = sim_data()
    del data["joints"]["l_wrist_flex_joint"]
    config_error(write(bad_dir, data), "joints", "missing joint table(s): ['l_wrist_flex_joint']")


def test_an_unknown_joint_table_is_named_with_the_allowed_names(bad_dir: Path) -> None:
    data = sim_data()
    data["joints"]["r_wrist_flex_joint"] = data["joints"]["l_wrist_flex_joint"]
    config_error(write(bad_dir, data), "unknown joint table(s): ['r_wrist_flex_joint']", ", ".join(ARM_JOINT_NAMES))


@pytest.mark.parametrize(("where", "key"), [((), "gain"), (("bus",), "bit_rate"), (("joints", "l_elbow_flex_joint"), "offset")])
def test_an_unknown_key_is_named(bad_dir: Path, where: tuple[str, ...], key: str) -> None:
    data = sim_data()
    table = data
    for part in where:
        table = table[part]
    table[key] = 1
    config_error(write(bad_dir, data), f"{'.'.join(where + (key,))}: unknown field")


@pytest.mark.parametrize("direction", [0, 2, -2, 1.0, True])
def test_a_direction_other_than_plus_or_minus_one_is_refused(bad_dir: Path, direction: Any) -> None:
    data = sim_data()
    data["joints"]["l_forearm_roll_joint"]["direction"] = direction
    config_error(write(bad_dir, data), "joints.l_forearm_roll_joint.direction", "must be one of 1, -1")


@settings(max_examples=60, deadline=None)
@given(
    joint=st.sampled_from(ARM_JOINT_NAMES),
    field=st.sampled_from(LIMIT_FIELDS),
    value=st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0]) | st.floats(max_value=0.0, allow_nan=False),
)
def test_a_nan_infinite_zero_or_negative_limit_is_refused(bad_dir: Path, joint: str, field: str, value: float) -> None:
    data = sim_data()
    data["joints"][joint][field] = value
    config_error(write(bad_dir, data), f"joints.{joint}.{field}")


@pytest.mark.parametrize("literal", ["nan", "+nan", "-nan", "inf", "+inf", "-inf"])
@pytest.mark.parametrize("field", ["torque_limit_nm", "velocity_limit_rad_s", "zero_offset_rad"])
def test_toml_nan_and_inf_literals_are_refused_with_the_field_named(bad_dir: Path, literal: str, field: str) -> None:
    text = (calibration_dir() / "sim.toml").read_text(encoding="utf-8")
    start = text.index("[joints.l_wrist_roll_joint]")
    line_start = text.index(f"{field} =", start)
    line_end = text.index("\n", line_start)
    text = text[:line_start] + f"{field} = {literal}" + text[line_end:]
    config_error(write(bad_dir, text), f"joints.l_wrist_roll_joint.{field}", "finite number")


@pytest.mark.parametrize(("field", "value"), [("state_timeout_s", math.nan), ("state_timeout_s", 0.0), ("heartbeat_period_s", -0.1), ("heartbeat_period_s", math.inf)])
def test_a_bad_bus_timing_is_refused(bad_dir: Path, field: str, value: float) -> None:
    data = sim_data()
    data["bus"][field] = value
    config_error(write(bad_dir, data), f"bus.{field}")


def test_bus_timings_default_to_conservative_values(bad_dir: Path) -> None:
    data = sim_data()
    del data["bus"]["state_timeout_s"], data["bus"]["heartbeat_period_s"]
    cal = load_calibration(write(bad_dir, data))
    assert (cal.bus.state_timeout_s, cal.bus.heartbeat_period_s) == (0.05, 0.1)


def test_duplicate_node_ids_name_both_joints(bad_dir: Path) -> None:
    data = sim_data()
    data["joints"]["l_wrist_roll_joint"]["can_node_id"] = data["joints"]["l_shoulder_lift_joint"]["can_node_id"]
    config_error(write(bad_dir, data), "can_node_id 0x2", "l_shoulder_lift_joint", "l_wrist_roll_joint")


@pytest.mark.parametrize("node_id", [0, -1, 0x80, 1000, 1.0])
def test_a_node_id_outside_1_to_0x7f_is_refused(bad_dir: Path, node_id: Any) -> None:
    data = sim_data()
    data["joints"]["l_elbow_flex_joint"]["can_node_id"] = node_id
    config_error(write(bad_dir, data), "joints.l_elbow_flex_joint.can_node_id", "1..0x7F")


@pytest.mark.parametrize("interface", ["can0", "SocketCAN", ""])
def test_an_unknown_bus_interface_is_refused_with_the_allowed_names(bad_dir: Path, interface: str) -> None:
    data = sim_data()
    data["bus"]["interface"] = interface
    config_error(write(bad_dir, data), "bus.interface", "socketcan", "virtual", "pcan")


@pytest.mark.parametrize("bitrate", [0, 115200, 1_000_001, 1e6, "1M"])
def test_a_non_standard_bitrate_is_refused_with_the_allowed_rates(bad_dir: Path, bitrate: Any) -> None:
    data = sim_data()
    data["bus"]["bitrate"] = bitrate
    config_error(write(bad_dir, data), "bus.bitrate", ", ".join(map(str, CAN_BITRATES)))


@pytest.mark.parametrize(("field", "urdf_attr"), [("velocity_limit_rad_s", "velocity"), ("torque_limit_nm", "effort")])
@pytest.mark.parametrize("joint", ["l_shoulder_pan_joint", "l_wrist_flex_joint"])
def test_a_limit_above_the_urdf_is_refused_with_the_urdf_value(bad_dir: Path, field: str, urdf_attr: str, joint: str) -> None:
    bound = getattr(arm_joint_limits()[joint], urdf_attr)
    data = sim_data()
    data["joints"][joint][field] = bound * 1.001
    config_error(write(bad_dir, data), f"joints.{joint}", field, f"URDF {urdf_attr} limit {bound}")


@pytest.mark.parametrize("version", [0, 2, "1", 1.0])
def test_a_schema_version_other_than_1_is_refused(bad_dir: Path, version: Any) -> None:
    data = sim_data()
    data["schema_version"] = version
    config_error(write(bad_dir, data), "schema_version", "unsupported schema_version", "reads only schema_version = 1")


@pytest.mark.parametrize("field", ["schema_version", "robot_id", "bus"])
def test_a_missing_required_top_level_field_is_named(bad_dir: Path, field: str) -> None:
    data = sim_data()
    del data[field]
    config_error(write(bad_dir, data), f"{field}: required field is missing")


@pytest.mark.parametrize("robot_id", ["", "   "])
def test_an_empty_robot_id_is_refused(bad_dir: Path, robot_id: str) -> None:
    data = sim_data()
    data["robot_id"] = robot_id
    config_error(write(bad_dir, data), "robot_id")


def test_a_toml_syntax_error_names_the_file(bad_dir: Path) -> None:
    config_error(write(bad_dir, "schema_version = 1\nrobot_id = sim\n"), "not valid TOML", "line 2")


def test_a_missing_file_names_the_file(bad_dir: Path) -> None:
    config_error(bad_dir / "nowhere.toml", "file not found")


def test_an_unknown_name_lists_the_available_names() -> None:
    with pytest.raises(ConfigError) as info:
        load_calibration("no_such_robot")
    message = str(info.value)
    assert "'no_such_robot'" in message and str(calibration_dir() / "no_such_robot.toml") in message
    for name in SHIPPED:
        assert name in message


def test_limits_are_checked_against_the_urdf_limits_given_in_the_context() -> None:
    stricter = {n: lim.__class__(**{**vars(lim), "effort": 5.0}) for n, lim in arm_joint_limits().items()}
    with pytest.raises(ConfigError, match="joints.l_shoulder_pan_joint.*URDF effort limit 5.0"):
        load_calibration("sim", urdf_limits=stricter)
