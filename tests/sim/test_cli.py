"""End-to-end smoke tests of every CLI entry point, run as a user runs them."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest

from robot_app.runs import read_metrics

ROOT = Path(__file__).resolve().parents[2]


def ctrl_c_reaches_python() -> None:
    """preexec_fn: SIGINT at its default, as under a terminal. A shell that starts the tests in
    the background (nohup, `&`) leaves SIGINT ignored, a child inherits that, and Python then
    installs no KeyboardInterrupt handler: Ctrl-C would be lost before robot_app sees it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def robot_app(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robot_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def in_process(capsys, *args: str) -> tuple[int, str, str]:
    """robot-app's main() in this process, as the console script calls it: (exit code, stdout,
    stderr). For refusals, which need no process of their own; the subprocess form above
    (interpreter start-up included, ~2 s each) is for what does."""
    from robot_app.cli import main

    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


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


def test_a_reader_that_goes_away_is_not_reported_as_a_bug():
    # `robot-app tasks check NAME | head -1`: stdout's pipe has no reader by the time it is
    # written (here: none from the start, so the write always fails), which is not a bug.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run([sys.executable, "-m", "robot_app.cli", "tasks", "check", "reach"],
                              stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120,
                              cwd=ROOT)
    finally:
        os.close(write_end)
    assert done.returncode == 1, done.stderr
    assert done.stderr == ""  # neither "a bug in robot_app" nor Python's "Exception ignored"


def test_tasks_check_reports_a_reachable_target_and_the_start_distance():
    result = robot_app("tasks", "check", "shape_matching", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["target_reachable"] is True
    assert report["ik_residual_m"] < 1e-3
    assert 0.05 < report["start_distance_m"] < 0.5
    assert report["contacts_at_start"] == 0


def test_tasks_check_of_a_malformed_file_exits_2_naming_the_field(tmp_path, capsys):
    text = (ROOT / "tasks" / "reach.toml").read_text().replace("horizon_steps = 30", "horizon_steps = -3")
    bad = tmp_path / "bad_reach.toml"
    bad.write_text(text)
    code, _, err = in_process(capsys, "tasks", "check", str(bad))
    assert code == 2
    assert str(bad) in err and "control.horizon_steps" in err and "Traceback" not in err


def test_tasks_check_of_an_unreachable_target_exits_2(tmp_path, capsys):
    text = (ROOT / "tasks" / "shape_matching.toml").read_text().replace(
        "object_xyz = [0.6, 0.25, 0.70]", "object_xyz = [2.5, 0.25, 0.70]")
    far = tmp_path / "far.toml"
    far.write_text(text)
    code, _, err = in_process(capsys, "tasks", "check", str(far))
    assert code == 2 and "not reachable" in err


def test_tasks_check_of_an_unknown_name_lists_the_available_tasks(capsys):
    code, _, err = in_process(capsys, "tasks", "check", "juggling")
    assert code == 2 and "reach" in err and "juggling" in err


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


def test_run_sequential_with_a_tiny_budget_writes_the_async_runs_metrics_streams(tmp_path):
    result = robot_app("run", "reach", "--mode", "sequential", "--algo", "metrpo", "--iterations", "2",
                       "--rollouts", "2", "--epochs", "2", "--policy-steps", "1",
                       "--runs-dir", str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.endswith("-reach-sequential")
    assert "sequential metrpo on reach (mujoco, fast): up to 2 iterations of 2 rollouts" \
        in result.stdout
    progress_rows = [line for line in result.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(progress_rows) == 4  # one per trajectory, as an async run prints them
    # 4 trajectories cannot bring reach to 24 mm: the summary says what the pass needed
    assert ("no evaluation passed (90% of 20 episodes below 0.024 m: the 0.03 m threshold less "
            "a 20% margin, and again on a fresh set of as many; last: ") in result.stdout
    # The same streams as an async run (the panel's plots read them): one data row per
    # trajectory, model rows up to the second iteration's model, one policy row per iteration.
    data = read_metrics(run_dir, "data")
    assert len(data) == 4 and read_metrics(run_dir, "model")[-1]["version"] == 2
    assert [row["version"] for row in read_metrics(run_dir, "policy")] == [1, 2]
    # robot time: iterations x rollouts x horizon x period, plus the physical resets (the
    # default), each one counted apart
    resets = [float(row["reset_robot_time_s"]) for row in data]
    assert all(r > 0 for r in resets)
    assert all(float(row["episode_robot_time_s"]) == pytest.approx(30 * 0.1 + r)
               for row, r in zip(data, resets))
    assert data[-1]["total_robot_time_s"] == pytest.approx(2 * 2 * 30 * 0.1 + sum(resets))
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["mode"] == "sequential" and saved["config"]["algo"] == "metrpo"
    assert json.loads((run_dir / "status.json").read_text())["state"] == "completed"
    assert (run_dir / "checkpoints" / "policy.pt").exists()


def test_run_async_by_default_shows_progress_and_writes_its_run_folder(tmp_path):
    result = robot_app("run", "reach", "--time-scale", "10", "--trajectories", "4",
                       "--eval-episodes", "0", "--runs-dir", str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.endswith("-reach-async")
    assert "async mbmpo on reach (mujoco, realtime x10, local runtime" in result.stdout
    progress_rows = [line for line in result.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(progress_rows) == 4  # one per trajectory
    # 4 x 3.0 s of episodes plus the physical resets, which the summary names apart
    summary = re.search(r"completed \(trajectory cap 4 reached\): 4 trajectories, ([\d.]+) s of "
                        r"robot time \(([\d.]+) s of it resets\)", result.stdout)
    assert summary, result.stdout
    total, resets = float(summary[1]), float(summary[2])
    assert resets > 0 and total == pytest.approx(12.0 + resets, abs=0.06)
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["mode"] == "async" and saved["config"]["pacing"] == "realtime"


def test_run_async_in_order_with_batch_collection_saves_both_in_its_config(tmp_path):
    result = robot_app("run", "reach", "--time-scale", "10", "--trajectories", "4",
                       "--eval-episodes", "0", "--learning-order", "in_order",
                       "--collection-batch", "2", "--policy-steps", "3", "--epochs", "7",
                       "--runs-dir", str(tmp_path), timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    (run_dir,) = tmp_path.iterdir()
    config = json.loads((run_dir / "config.json").read_text())["config"]
    assert (config["learning_order"], config["collection_batch"]) == ("in_order", 2)
    assert (config["policy_steps_per_model"], config["model_max_epochs"]) == (3, 7)


@pytest.mark.parametrize("args, message", [
    (("resume", "no/such/run"), "not a folder"),
    (("run", "reach", "--trajectories", "0"), "trajectories: Input should be greater than 0"),
    (("run", "reach", "--seed", "-1"), "--seed: must be a whole number from 0 to 4294967295"),
    (("run", "reach", "--seed", "99999999999999999999"), "from 0 to 4294967295"),
    (("gym", "Reacher-v5", "--seed", "-1"), "--seed: must be a whole number from 0 to"),
    (("run", "reach", "--budget-s", "-5"), "--budget-s: must be a finite number > 0"),
    (("run", "reach", "--budget-s", "1e999"), "--budget-s: must be a finite number > 0"),
    (("run", "reach", "--budget-s", "ten"), "'ten' is not a number"),
    (("resume", "no/such/run", "--budget-s", "0"), "--budget-s: must be a finite number > 0"),
    (("run", "reach", "--trajectories", "-2"), "trajectories: Input should be greater than 0"),
    (("run", "reach", "--data-workers", "0"), "data_workers: Input should be greater than 0"),
    (("run", "reach", "--eval-episodes", "-1"), "eval_episodes: Input should be greater than"),
    (("run", "reach", "--time-scale", "0"), "--time-scale: must be a finite number > 0"),
    (("run", "reach", "--calibration", "sim"), "is for the CAN backend; add backend can"),
    (("run", "reach", "--backend", "can"), "backend can needs a calibration"),
    (("run", "reach", "--mode", "sequential", "--runtime", "ray"), "runtime does not apply"),
    (("run", "juggling"), "unknown task 'juggling'"),
    (("run", "reach", "--budget-s", "nan"), "finite number"),
    (("run", "reach", "--collection-batch", "0"), "must be > 0, got '0'"),
    (("run", "reach", "--learning-order", "sideways"), "invalid choice: 'sideways'"),
])
def test_bad_run_options_exit_with_code_2_and_say_what_is_wrong(args, message, tmp_path,
                                                                capsys):
    runs = tmp_path / "runs"
    code, _, err = in_process(capsys, *args, *(("--runs-dir", str(runs)) if args[0] == "run"
                                               else ()))
    assert code == 2 and message in err
    assert sum("error:" in line for line in err.splitlines()) == 1 and "Traceback" not in err
    assert not runs.exists()  # refused before any run folder was made


@pytest.mark.parametrize("under", ["", "sub"])
def test_a_runs_dir_that_is_a_file_or_under_a_file_is_refused_with_exit_2(tmp_path, capsys,
                                                                           under):
    file = tmp_path / "runs"
    file.write_text("")
    code, _, err = in_process(capsys, "run", "reach", "--runs-dir", str(file / under))
    (line,) = err.strip().splitlines()
    assert code == 2 and line.startswith("error: runs_dir") and f"{file} is a file" in line
    assert file.read_text() == "" and sorted(tmp_path.iterdir()) == [file]


def test_a_folder_named_like_a_task_in_the_working_directory_does_not_shadow_it(
        tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "reach").mkdir()  # e.g. a checkout, or the output of an earlier experiment
    code, out, err = in_process(capsys, "tasks", "check", "reach", "--json")
    assert code == 0, err
    assert json.loads(out)["target_reachable"] is True
    _, help_text, _ = in_process(capsys, "run", "--help")
    assert "a path contains a slash or ends in .toml" in " ".join(help_text.split())


def test_panel_off_loopback_prints_a_warning_and_a_generated_token_then_stops_on_ctrl_c():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    panel = subprocess.Popen([sys.executable, "-m", "robot_app.cli", "panel", "--host", "0.0.0.0",
                              "--port", str(port)], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True,
                             preexec_fn=ctrl_c_reaches_python)
    lines = []
    try:
        for line in panel.stdout:
            lines.append(line)
            if line.startswith("Ctrl-C"):
                break
        text = "".join(lines)
        assert f"panel on http://127.0.0.1:{port}" in text
        assert "warning: the panel listens on 0.0.0.0" in text
        token = next(line.split(": ", 1)[1].strip() for line in lines
                     if line.startswith("access token: "))
        assert len(token) >= 16
    finally:
        panel.send_signal(signal.SIGINT)
        panel.wait(30)
    assert panel.returncode == 0


def test_panel_refuses_a_busy_port_instead_of_moving_to_another():
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = robot_app("panel", "--port", str(port), timeout=60)
    assert result.returncode == 2
    assert f"port {port} is busy" in result.stderr


def test_eval_of_an_async_run_prints_distance_and_success_and_writes_video_and_plot(
        tmp_path, make_policy_run):
    # An async run folder as a run leaves it: its policy checkpoint and a few data and eval
    # records, written by the run's own MetricsWriter (learning itself is tested elsewhere;
    # here a learning run would only make the test depend on how fast the CPU learns).
    from robot_app.runs import MetricsWriter

    run_dir = make_policy_run(tmp_path / "20250101-000000-reach-async")
    writer = MetricsWriter(run_dir, tensorboard=False)
    for k in range(3):
        writer.write("data", {"worker": 0, "seq": k, "steps": 30, "robot_time_s": 3.0 * (k + 1),
                              "episode_robot_time_s": 3.0, "return": -5.0 + k,
                              "final_distance_m": 0.2 - 0.05 * k, "success": 0,
                              "policy_version": k, "member": -1, "wall_s": 3.0,
                              "wall_end": 3.0 * (k + 1), "staleness": 0, "overruns": 0,
                              "safety_events": 0, "safety_zeroed": 0,
                              "total_robot_time_s": 3.0 * (k + 1)})
    writer.write("eval", {"policy_version": 2, "robot_time_s": 9.0, "trajectories": 3,
                          "env_steps": 90, "success_rate": 0.0, "final_distance_m": 0.1,
                          "return": -3.0})
    writer.close()
    evaluated = robot_app("eval", str(run_dir), "--episodes", "2", timeout=300)
    assert evaluated.returncode == 0, evaluated.stdout + evaluated.stderr
    assert "median final distance" in evaluated.stdout and "success" in evaluated.stdout
    assert (run_dir / "eval" / "episode.gif").stat().st_size > 0
    assert (run_dir / "eval" / "learning_curves.png").stat().st_size > 0
    curves = robot_app("eval", str(run_dir), "--episodes", "0", "--no-video", timeout=120)
    assert curves.returncode == 0 and "learning curves only" in curves.stdout
