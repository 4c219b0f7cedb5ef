"""End-to-end smoke tests of every CLI entry point, run as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest

ROOT = Path(__file__).resolve().parents[2]


def robot_app(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robot_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_help_lists_the_commands():
    result = robot_app("--help")
    assert result.returncode == 0
    for command in ("models", "tasks", "demo"):
        assert command in result.stdout


def test_tasks_list_shows_the_three_tasks():
    result = robot_app("tasks", "list")
    assert result.returncode == 0
    assert [line.split()[0] for line in result.stdout.splitlines()] == [
        "lego_stacking", "reach", "shape_matching"]


def test_tasks_check_reports_a_reachable_target_and_the_start_distance():
    result = robot_app("tasks", "check", "shape_matching", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["target_reachable"] is True
    assert report["ik_residual_m"] < 1e-3
    assert 0.05 < report["start_distance_m"] < 0.5
    assert report["contacts_at_start"] == 0


def test_tasks_check_of_a_malformed_file_exits_2_naming_the_field(tmp_path):
    text = (ROOT / "tasks" / "reach.toml").read_text().replace("horizon_steps = 30", "horizon_steps = -3")
    bad = tmp_path / "bad_reach.toml"
    bad.write_text(text)
    result = robot_app("tasks", "check", str(bad))
    assert result.returncode == 2
    assert str(bad) in result.stderr and "control.horizon_steps" in result.stderr
    assert "Traceback" not in result.stderr


def test_tasks_check_of_an_unreachable_target_exits_2(tmp_path):
    text = (ROOT / "tasks" / "shape_matching.toml").read_text().replace(
        "object_xyz = [0.6, 0.25, 0.70]", "object_xyz = [2.5, 0.25, 0.70]")
    far = tmp_path / "far.toml"
    far.write_text(text)
    result = robot_app("tasks", "check", str(far))
    assert result.returncode == 2
    assert "not reachable" in result.stderr


def test_tasks_check_of_an_unknown_name_lists_the_available_tasks():
    result = robot_app("tasks", "check", "juggling")
    assert result.returncode == 2
    assert "reach" in result.stderr and "juggling" in result.stderr


def test_demo_runs_a_scripted_episode_of_every_task_and_each_succeeds():
    result = robot_app("demo", "--json")
    assert result.returncode == 0, result.stderr
    episodes = {e["task"]: e for e in json.loads(result.stdout)}
    assert set(episodes) == {"reach", "shape_matching", "lego_stacking"}
    for episode in episodes.values():
        assert episode["final_distance_m"] < episode["start_distance_m"] / 10
        assert episode["success"] is True


def test_models_build_writes_mjcf_files_that_compile(tmp_path):
    result = robot_app("models", "build", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    written = sorted(p.name for p in tmp_path.glob("*.xml"))
    assert written == ["lego_stacking.xml", "pr2_left_arm.xml", "reach.xml", "shape_matching.xml"]
    for path in tmp_path.glob("*.xml"):
        assert mujoco.MjModel.from_xml_path(str(path)).nu == 7


def test_run_sequential_with_a_tiny_budget_learns_nothing_much_but_writes_its_run_folder(tmp_path):
    result = robot_app("run", "reach", "--mode", "sequential", "--algo", "metrpo", "--iterations", "2",
                       "--rollouts", "2", "--epochs", "2", "--policy-steps", "1",
                       "--runs-dir", str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stderr
    (run_dir,) = tmp_path.iterdir()
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + 2 iterations
    header = rows[0].split(",")
    assert {"robot_time_s", "mean_return", "final_distance_m", "model_val_loss",
            "eval_success_rate"} <= set(header)
    robot_time = float(rows[2].split(",")[header.index("robot_time_s")])
    assert robot_time == pytest.approx(2 * 2 * 30 * 0.1)  # iterations x rollouts x horizon x period
    assert json.loads((run_dir / "config.json").read_text())["algo"] == "metrpo"


def test_run_async_is_refused_until_the_asynchronous_runtime_lands():
    result = robot_app("run", "reach", "--mode", "async")
    assert result.returncode == 2 and "sequential" in result.stderr
