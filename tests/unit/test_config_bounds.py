"""Config bounds (issue 14, item 10): values that used to be accepted silently and turned a
check off or made a limit meaningless are refused, naming the field and the allowed range."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from robot_app.calibration import load_calibration
from robot_app.errors import ConfigError
from robot_app.paths import calibration_dir, tasks_dir
from robot_app.tasks import load_task
from test_calibration import to_toml as calibration_toml
from test_tasks import to_toml as task_toml


def _edited(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    table = out
    *parents, key = dotted.split(".")
    for part in parents:
        table[part] = dict(table[part])
        table = table[part]
    table[key] = value
    return out


def _calibration(tmp_path: Path, dotted: str, value: Any) -> Path:
    data = tomllib.loads((calibration_dir() / "sim.toml").read_text(encoding="utf-8"))
    data["joints"] = {k: dict(v) for k, v in data["joints"].items()}
    path = tmp_path / "cal.toml"
    path.write_text(calibration_toml(_edited(data, dotted, value)), encoding="utf-8")
    return path


def _task(tmp_path: Path, dotted: str, value: Any) -> Path:
    data = tomllib.loads((tasks_dir() / "reach.toml").read_text(encoding="utf-8"))
    path = tmp_path / "reach_edited.toml"
    path.write_text(task_toml(_edited(data, dotted, value)), encoding="utf-8")
    return path


JOINT = "joints.l_wrist_roll_joint"


@pytest.mark.parametrize("dotted, value, says", [
    ("bus.state_timeout_s", 1e9, "0.0001..0.3 s"),  # staleness detection off
    ("bus.state_timeout_s", 0.0, "0.0001..0.3 s"),
    ("bus.heartbeat_period_s", 100.0, "0.001..1 s"),
    ("bus.heartbeat_period_s", 0.3, "shorter than drive_watchdog_s"),  # drives would trip
    ("bus.drive_watchdog_s", 0.05, "shorter than drive_watchdog_s"),
    (f"{JOINT}.torque_limit_nm", True, "torque_limit_nm"),  # a bool is not a number
    (f"{JOINT}.torque_limit_nm", "0.5", "torque_limit_nm"),  # nor a string
    ("bus.state_timeout_s", "0.05", "state_timeout_s"),
    (f"{JOINT}.zero_offset_rad", "0", "zero_offset_rad"),
    (f"{JOINT}.gear_ratio", 1e300, "0.01..1000 motor rad per joint rad"),
    (f"{JOINT}.gear_ratio", 1e-300, "0.01..1000 motor rad per joint rad"),
    (f"{JOINT}.torque_constant_nm_per_a", 1e12, "0.001..100 N·m/A"),
])
def test_an_implausible_calibration_value_is_refused_naming_field_and_range(
        tmp_path: Path, dotted: str, value: Any, says: str) -> None:
    path = _calibration(tmp_path, dotted, value)
    with pytest.raises(ConfigError) as info:
        load_calibration(path)
    message = str(info.value)
    assert str(path) in message and says in message, message
    assert dotted.split(".")[-1] in message or "heartbeat" in message, message


@pytest.mark.parametrize("value", [1e-300, 0.01, 0.5, 1001.0, True, "10"])
def test_a_control_rate_outside_1_to_1000_hz_is_refused(tmp_path: Path, value: Any) -> None:
    path = _task(tmp_path, "control.rate_hz", value)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    assert "control.rate_hz" in str(info.value), str(info.value)


# a task file's criterion and trust region: out of range, or not a number, is refused, naming
# the field and the file. pass_rate: issue 16's criterion is never looser than 90 %.
@pytest.mark.parametrize("field, value", [
    *[("pass_rate", v) for v in (0.8, 1.5, float("nan"), True, "0.95")],
    *[("pass_margin", v) for v in (-0.1, 1.0, 1.5, float("nan"), True, "0.1")],
    *[("mbmpo_max_kl", v) for v in (0.0, -0.03, 1.5, float("nan"), True, "0.06")],
    *[("confirm_episodes", v) for v in (19, 0, 1001, 50.0, True, "50")],  # whole episodes
    *[("eval_episodes", v) for v in (19, 0, 1001, 25.0, True, "25")],
])
def test_a_task_pass_rule_or_trust_region_out_of_range_is_refused(tmp_path: Path, field: str,
                                                                  value: Any) -> None:
    path = _task(tmp_path, field, value)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    assert field in str(info.value) and str(path) in str(info.value), str(info.value)


def test_a_task_pass_rate_defaults_to_90_percent_and_loads_up_to_1(tmp_path: Path) -> None:
    assert load_task("reach").pass_rate == 0.9
    assert load_task(_task(tmp_path, "pass_rate", 1.0)).pass_rate == 1.0


def test_a_task_pass_margin_is_the_learner_s_default_unless_the_file_sets_it(tmp_path: Path
                                                                           ) -> None:
    assert load_task("reach").pass_margin is None  # the default band, telemetry.PASS_MARGIN
    assert load_task(_task(tmp_path, "pass_margin", 0.1)).pass_margin == 0.1
    assert load_task(_task(tmp_path, "pass_margin", 0.0)).pass_margin == 0.0  # no band


def test_a_task_evaluation_sets_are_the_learner_s_unless_the_file_sets_them(
        tmp_path: Path) -> None:
    assert load_task("reach").confirm_episodes is None  # AsyncConfig: as many as eval_episodes
    assert load_task(_task(tmp_path, "confirm_episodes", 50)).confirm_episodes == 50
    assert load_task("reach").eval_episodes is None  # AsyncConfig's 20
    assert load_task(_task(tmp_path, "eval_episodes", 25)).eval_episodes == 25


def test_a_task_trust_region_loads_and_is_unset_where_a_task_sets_none(tmp_path: Path) -> None:
    assert load_task(_task(tmp_path, "mbmpo_max_kl", 0.05)).mbmpo_max_kl == 0.05
    assert load_task("reach").mbmpo_max_kl == 0.06  # tasks/reach.toml, docs/results.md 0.11
    for name in ("shape_matching", "lego_stacking"):  # measured on reach only
        assert load_task(name).mbmpo_max_kl is None


@pytest.mark.parametrize("value", [1.0, 10, 1000.0])
def test_control_rates_inside_the_range_load(tmp_path: Path, value: Any) -> None:
    assert load_task(_task(tmp_path, "control.rate_hz", value)).control.rate_hz == value


def test_the_shipped_calibrations_hold_a_heartbeat_faster_than_their_drive_watchdog() -> None:
    for name in ("sim", "pr2_left_arm.example"):
        bus = load_calibration(name).bus
        assert bus.heartbeat_period_s < bus.drive_watchdog_s
        assert bus.state_timeout_s <= 0.3


def test_the_cli_exits_2_and_names_the_field_of_a_bad_task_file(tmp_path: Path) -> None:
    path = _task(tmp_path, "control.rate_hz", 1e-300)
    result = subprocess.run([sys.executable, "-m", "robot_app.cli", "tasks", "check", str(path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "control.rate_hz" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("key, value, choices", [
    *[("model_points", v, ("'learned'", "'joints'")) for v in ("fk", "Joints", True, 1, "")],
    *[("obs_normalizer", v, ("'target_log'",)) for v in ("target", "running", 1, "")]])
def test_a_task_s_model_points_or_obs_normalizer_outside_its_choices_is_refused(
        tmp_path: Path, key: str, value: Any, choices: tuple[str, ...]) -> None:
    path = _task(tmp_path, key, value)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    message = str(info.value)
    assert key in message and all(choice in message for choice in choices), message


def test_a_task_s_obs_normalizer_target_log_is_loaded(tmp_path: Path) -> None:
    assert load_task(_task(tmp_path, "obs_normalizer", "target_log")).obs_normalizer == "target_log"


def test_reach_and_lego_take_the_model_s_points_from_the_joints(tmp_path: Path) -> None:
    assert load_task("lego_stacking").model_points == "joints"  # docs/results.md 0.16
    assert load_task("reach").model_points == "joints"  # 0.17
    assert load_task("shape_matching").model_points == "learned"  # 0.17: fewer passes there
    assert load_task(_task(tmp_path, "model_points", "learned")).model_points == "learned"
