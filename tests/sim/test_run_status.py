"""Resume and status that say what they do: the limit that ended a run, by name; a run killed
without a clean stop listed as interrupted (through its lock); a live run refusing a second
resume; crashes exiting 1 and bad input (a damaged checkpoint among it) 2. Run as a user runs
them (the CLI in a subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.waiting import wait_until

from robot_app.learning.workers import AsyncConfig
from robot_app.paths import calibration_dir
from robot_app.runs import (RunInUse, RunLock, list_runs, read_json, read_metrics, read_run,
                            write_json, write_run_config)

ROOT = Path(__file__).resolve().parents[2]
FAST = ("--pacing", "fast", "--eval-episodes", "0")  # no evaluator: only the limit under test


def robot_app(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robot_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def only_run_dir(runs: Path) -> Path:
    (run_dir,) = runs.iterdir()
    return run_dir


def listed(runs: Path) -> dict[str, dict]:
    result = robot_app("runs", "--runs-dir", str(runs), "--json", timeout=60)
    assert result.returncode == 0, result.stderr
    return {r["name"]: r for r in json.loads(result.stdout)}


def fake_run(folder: Path, state: str) -> Path:
    """A run folder as a run leaves it (config.json, status.json), with no process behind it."""
    folder.mkdir(parents=True)
    write_json(folder / "config.json", {"mode": "async", "config": {"task": "reach"}})
    write_json(folder / "status.json", {"state": state, "mode": "async", "robot_time_s": 12.0})
    return folder


def test_a_running_status_without_a_lock_holder_reads_as_interrupted(tmp_path):
    alive = fake_run(tmp_path / "20260101-000002-reach-async", "running")
    done = fake_run(tmp_path / "20260101-000001-reach-async", "completed")
    assert [(r["name"], r["state"]) for r in list_runs(tmp_path)] == [
        (alive.name, "interrupted"), (done.name, "completed")]
    _, status = read_run(alive)
    assert status["state"] == "interrupted" and status["recorded_state"] == "running"

    lock = RunLock.acquire(alive)  # this process runs it now
    try:
        (first, _) = list_runs(tmp_path)
        assert (first["state"], first["pid"]) == ("running", os.getpid())
        with pytest.raises(RunInUse, match=f"process {os.getpid()}"):
            RunLock.acquire(alive, wait_s=0.0)
    finally:
        lock.release()
    assert list_runs(tmp_path)[0]["state"] == "interrupted"


def test_a_run_without_a_trajectory_cap_says_the_robot_time_budget_ended_it(tmp_path):
    """(The trajectory cap's own wording is checked with the resume test below and in
    test_cli's default run.)"""
    reason = "robot-time budget 1 s reached"
    result = robot_app("run", "reach", *FAST, "--budget-s", "1", "--runs-dir", str(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"completed ({reason}):" in result.stdout
    assert "--budget-s S" in result.stdout  # the flag to raise on a resume
    run_dir = only_run_dir(tmp_path)
    status = read_json(run_dir / "status.json")
    assert (status["state"], status["reason"]) == ("completed", reason)
    assert listed(tmp_path)[run_dir.name]["state"] == "completed"
    config = read_json(run_dir / "config.json")["config"]
    assert config["total_trajectories"] is None  # no cap unless asked for
    assert config["robot_time_budget_s"] == 1


def test_a_live_run_refuses_a_second_resume_and_lists_as_interrupted_after_sigkill(tmp_path):
    runs, log = tmp_path / "runs", tmp_path / "run.log"
    with log.open("w") as out:
        run = subprocess.Popen([sys.executable, "-m", "robot_app.cli", "run", "reach",
                                "--time-scale", "4", "--trajectories", "1000", "--eval-episodes",
                                "0", "--runs-dir", str(runs)], cwd=ROOT, stdout=out,
                               stderr=subprocess.STDOUT, start_new_session=True)

    def while_alive(predicate):
        def check():
            if run.poll() is not None:
                raise AssertionError(f"the run ended (exit code {run.returncode}):\n"
                                     f"{log.read_text()}")
            return predicate()
        return check

    try:
        wait_until(while_alive(lambda: runs.exists() and any(runs.iterdir())), 120,
                   "the run folder", poll_s=0.1)
        run_dir = only_run_dir(runs)
        wait_until(while_alive(lambda: (run_dir / "status.json").exists()
                               and read_json(run_dir / "status.json")["state"] == "running"),
                   120, "status running", poll_s=0.1)
        wait_until(while_alive(lambda: read_metrics(run_dir, "data")), 180,
                   "a first trajectory", poll_s=0.1)
        config_before = (run_dir / "config.json").read_text()

        second = robot_app("resume", str(run_dir), "--budget-s", "5000", timeout=120)
        assert second.returncode == 2, second.stdout + second.stderr
        assert "in use" in second.stderr and f"process {run.pid}" in second.stderr
        assert (run_dir / "config.json").read_text() == config_before  # untouched
        live = listed(runs)[run_dir.name]
        assert (live["state"], live["pid"], live["task"]) == ("running", run.pid, "reach")
        assert live["robot_time_s"] > 0  # from the metrics: status.json holds only the start
    finally:
        os.killpg(run.pid, signal.SIGKILL)  # no clean stop: the supervisor and every worker
        run.wait(60)

    assert read_json(run_dir / "status.json")["state"] == "running"  # what the file says
    table = robot_app("runs", "--runs-dir", str(runs), timeout=60)
    assert table.returncode == 0, table.stderr
    (row,) = [line for line in table.stdout.splitlines() if line.startswith(run_dir.name)]
    assert row.split()[1:4] == ["interrupted", "reach", "async"]
    assert read_run(run_dir)[1]["state"] == "interrupted"  # every reader agrees
    assert list_runs(runs)[0]["state"] == "interrupted"  # the panel's past runs


def test_bad_input_exits_2_and_a_crashed_worker_exits_1(tmp_path):
    unknown = robot_app("run", "no_such_task", "--runs-dir", str(tmp_path), timeout=120)
    assert unknown.returncode == 2 and "unknown task" in unknown.stderr
    assert "Traceback" not in unknown.stderr and not any(tmp_path.iterdir())

    run_dir = tmp_path / "20260101-000000-reach-async"  # a past run, as the run factory saves it
    run_dir.mkdir()
    write_run_config(run_dir, "async", AsyncConfig(task="reach", pacing="fast", eval_episodes=0,
                                                   total_trajectories=1), runtime="local")
    (run_dir / "data").mkdir()
    damaged = run_dir / "checkpoints" / "model.pt"
    damaged.parent.mkdir()
    damaged.write_bytes(b"not a checkpoint")  # a disk error, a copy cut short

    # bad input: the supervisor names the file before any worker starts (the rest of the
    # damaged-file cases: tests/sim/test_run_folder_safety.py)
    resumed = robot_app("resume", str(run_dir), "--trajectories", "2")
    assert resumed.returncode == 2, resumed.stdout + resumed.stderr
    (line,) = resumed.stderr.strip().splitlines()
    assert line.startswith(f"error: {damaged} is damaged") and "Move it away" in line
    assert not (run_dir / "status.json").exists()  # no session began

    # a failure: a data worker whose CAN bus is not there crashes the run (exit 1)
    text = (calibration_dir() / "sim.toml").read_text()
    text = text.replace('interface = "virtual"', 'interface = "socketcan"')
    text = text.replace('channel = "robot_app_sim"', 'channel = "robot_app_absent0"')
    calibration = tmp_path / "absent_bus.toml"
    calibration.write_text(text)
    runs = tmp_path / "runs"
    crashed = robot_app("run", "reach", "--backend", "can", "--calibration", str(calibration),
                        "--trajectories", "1", "--eval-episodes", "0", "--runs-dir", str(runs))
    assert crashed.returncode == 1, crashed.stdout + crashed.stderr
    assert "a worker failed" in crashed.stderr and "robot-app resume" in crashed.stderr
    run_dir = only_run_dir(runs)
    status = read_json(run_dir / "status.json")
    assert status["state"] == "crashed" and status["reason"].startswith("crashed: ")
    assert "data0 raised" in status["error"]
    assert [s["state"] for s in status["sessions"]] == ["crashed"]
    assert listed(runs)[run_dir.name]["state"] == "crashed"


def test_an_unexpected_exception_exits_1_with_one_line_and_the_traceback_file(monkeypatch,
                                                                              capsys):
    import robot_app.cli as cli
    import robot_app.cli.parser as parser

    def a_bug(args):  # stands for a defect anywhere below a command
        return {}["missing"]

    monkeypatch.setattr(parser, "_cmd_runs", a_bug)
    assert cli.main(["runs"]) == cli.EXIT_FAILURE == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: unexpected KeyError") and "a bug in robot_app" in line
    written = Path(line.split("written to ")[1].split(";")[0])
    assert "Traceback" in written.read_text() and "a_bug" in written.read_text()
    written.unlink()


def test_a_resume_with_a_larger_budget_extends_a_run_that_had_reached_its_trajectory_cap(tmp_path):
    """The user's case: a run stopped on a trajectory cap; `resume --budget-s` with a larger
    budget must collect more, not print "completed" at once (the cap follows the budget)."""
    first = robot_app("run", "reach", *FAST, "--trajectories", "2", "--runs-dir", str(tmp_path))
    assert first.returncode == 0, first.stdout + first.stderr
    assert "completed (trajectory cap 2 reached):" in first.stdout
    assert "--trajectories N" in first.stdout  # the flag to raise on a resume
    run_dir = only_run_dir(tmp_path)
    assert read_json(run_dir / "status.json")["trajectories"] == 2
    resumed = robot_app("resume", str(run_dir), "--budget-s", "12")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "robot-time budget 12 s reached" in resumed.stdout, resumed.stdout
    status = read_json(run_dir / "status.json")
    assert status["trajectories"] > 2 and status["robot_time_s"] >= 12.0, status
    assert read_json(run_dir / "config.json")["config"]["total_trajectories"] is None
