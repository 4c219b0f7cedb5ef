"""The asynchronous runtime when a run is stopped: a crashed or killed worker stops the run
with everything saved; SIGKILL then resume loses no collected transition; Ctrl-C and SIGTERM
stop cleanly; the operator's e-stop latches; workers exit when their supervisor is killed; the
CAN backend collects as MuJoCo does.

Split from tests/sim/test_async_runtime.py (its learning side) so the two halves of these
process-heavy tests run on different pytest-xdist workers (scripts/test.sh, --dist loadfile)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from support import waiting

from robot_app.learning.runtime import LocalRuntime, WorkerCrashed
from robot_app.learning.servers import TrajectoryJournal
from robot_app.learning.workers import AsyncConfig
from robot_app.paths import calibration_dir
from robot_app.runs import load_checkpoint, read_json, read_metrics

ROOT = Path(__file__).resolve().parents[2]
HORIZON = 30  # reach: steps per episode


def wait_until(predicate, timeout_s: float, what: str):
    # every 0.1 s: these predicates read CSV files and journals that the run is writing
    return waiting.wait_until(predicate, timeout_s, what, poll_s=0.1)


def journal_files(run_dir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in (run_dir / "data").glob("*.npz")}


def test_a_killed_worker_stops_the_run_with_a_clear_error_and_everything_saved(tmp_path):
    config = AsyncConfig(task="reach", pacing="realtime", time_scale=4.0, total_trajectories=200,
                         eval_episodes=0, reset="teleport")
    runtime = LocalRuntime(config, tmp_path, tensorboard=False)
    outcome: dict = {}
    thread = threading.Thread(target=lambda: outcome.setdefault("error", _run_catching(runtime)))
    thread.start()
    wait_until(lambda: len(read_metrics(tmp_path, "model")) > 3, 90, "model epochs")
    os.kill(runtime._processes["model"].pid, signal.SIGKILL)
    thread.join(90)
    assert not thread.is_alive()
    error = outcome["error"]
    assert isinstance(error, WorkerCrashed)
    assert "model exited with code -9" in str(error) and "robot-app resume" in str(error)
    status = read_json(tmp_path / "status.json")
    assert status["state"] == "crashed" and "model" in status["error"]
    rows = read_metrics(tmp_path, "data")
    assert len(journal_files(tmp_path)) >= len(rows) >= 1  # nothing collected was lost


def _run_catching(runtime):
    try:
        runtime.run()
    except Exception as exc:  # noqa: BLE001 - the test inspects it
        return exc
    return None


def test_a_data_worker_that_cannot_open_its_can_bus_fails_the_run_with_the_reason(tmp_path):
    text = (calibration_dir() / "sim.toml").read_text()
    text = text.replace('interface = "virtual"', 'interface = "socketcan"')
    text = text.replace('channel = "robot_app_sim"', 'channel = "robot_app_absent0"')
    calibration = tmp_path / "absent_bus.toml"
    calibration.write_text(text)
    config = AsyncConfig(task="reach", backend="can", calibration=str(calibration),
                         total_trajectories=2, eval_episodes=0)
    with pytest.raises(WorkerCrashed, match="data0 raised"):
        LocalRuntime(config, tmp_path / "run", tensorboard=False).run()
    assert read_json(tmp_path / "run" / "status.json")["state"] == "crashed"


def ctrl_c_reaches_python() -> None:
    """preexec_fn: SIGINT at its default, as under a terminal. A shell that starts the tests in
    the background (nohup, `&`) leaves SIGINT ignored, a child inherits that, and Python then
    installs no KeyboardInterrupt handler: Ctrl-C would be lost before robot_app sees it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def cli(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "robot_app.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, preexec_fn=ctrl_c_reaches_python, **kwargs)


def only_run_dir(runs: Path) -> Path:
    wait_until(lambda: runs.exists() and any(runs.iterdir()), 60, "the run folder")
    (run_dir,) = runs.iterdir()
    return run_dir


def test_resume_after_sigkill_loses_no_collected_transition(tmp_path):
    runs = tmp_path / "runs"
    # Teleport resets: what is checked is the journal across a kill, not the reset move.
    first = cli("run", "reach", "--time-scale", "5", "--trajectories", "10", "--eval-episodes",
                "0", "--reset", "teleport", "--runs-dir", str(runs))
    run_dir = only_run_dir(runs)
    wait_until(lambda: len(journal_files(run_dir)) >= 4, 120, "4 trajectories")
    os.killpg(first.pid, signal.SIGKILL)  # the whole run: supervisor and every worker
    first.wait(30)
    before = journal_files(run_dir)
    assert 4 <= len(before) < 10

    second = subprocess.run([sys.executable, "-m", "robot_app.cli", "resume", str(run_dir)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"already collected: {len(before)} trajectories" in second.stdout
    after = journal_files(run_dir)
    assert len(after) == 10
    assert all(after[name] == digest for name, digest in before.items())  # untouched
    # The resumed model worker trained on all of it: the journal from before and the new data.
    assert read_metrics(run_dir, "model")[-1]["transitions"] == 10 * HORIZON
    status = read_json(run_dir / "status.json")
    assert status["state"] == "completed" and status["trajectories"] == 10
    assert [s["resume"] for s in status["sessions"]][-1] is True


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_stops_every_worker_cleanly_and_saves_the_checkpoints(tmp_path, signum):
    runs = tmp_path / "runs"
    run = cli("run", "reach", "--time-scale", "4", "--trajectories", "500", "--eval-episodes",
              "0", "--reset", "teleport", "--runs-dir", str(runs))
    run_dir = only_run_dir(runs)
    wait_until(lambda: len(read_metrics(run_dir, "policy")) >= 1, 120, "a policy step")
    if signum == signal.SIGINT:
        os.killpg(run.pid, signal.SIGINT)  # what a terminal sends to the group on Ctrl-C
    else:
        os.kill(run.pid, signal.SIGTERM)  # what `kill` or a service manager sends
    output, _ = run.communicate(timeout=90)
    assert run.returncode == 0, output
    assert f"stopped (interrupted ({'Ctrl-C' if signum == signal.SIGINT else 'SIGTERM'}))" in output
    assert read_json(run_dir / "status.json")["state"] == "stopped"
    assert load_checkpoint(run_dir / "checkpoints" / "policy.pt")["version"] >= 1
    assert load_checkpoint(run_dir / "checkpoints" / "model.pt")["version"] >= 1


def test_the_can_backend_collects_the_same_way_against_simulated_drives(tmp_path):
    # calibration "sim" has a virtual bus: the data worker runs the simulated drives (HIL)
    # in its own process, resets physically (a PD move through the safety layer) and counts
    # the move's robot time.
    config = AsyncConfig(task="reach", backend="can", calibration="sim", total_trajectories=2,
                         eval_episodes=0)
    progress = LocalRuntime(config, tmp_path, tensorboard=False).run()
    assert progress.state == "completed"
    journal = TrajectoryJournal(tmp_path / "data").load_all()
    rows = read_metrics(tmp_path, "data")
    assert len(journal) == len(rows) == 2
    for trajectory, row in zip(journal, rows):
        assert trajectory.robot_time_s >= trajectory.steps * 0.1 + 0.1  # the reset took time
        # An episode runs its full horizon unless the safety layer latched a fault (a stale
        # joint when the CPU is starved, say): then it ends early, with the fault on record.
        assert trajectory.steps == HORIZON or row["safety_zeroed"] > 0
    assert progress.robot_time_s == pytest.approx(sum(t.robot_time_s for t in journal))


def test_an_operator_estop_latches_the_arm_within_a_control_period_until_reset(tmp_path):
    config = AsyncConfig(task="reach", pacing="realtime", total_trajectories=500, eval_episodes=0)
    runtime = LocalRuntime(config, tmp_path, tensorboard=False)
    seen: list[dict] = []
    runtime_thread = threading.Thread(
        target=lambda: runtime.run(on_record=lambda s, r, p: s == "arm" and seen.append(r)))
    runtime_thread.start()
    try:
        wait_until(lambda: any(r["state"] == "active" for r in seen[-3:]), 90, "an active arm")
        pressed = time.time()
        runtime.estop("test")
        wait_until(lambda: seen[-1]["state"] == "e-stop", 5, "the e-stop state")
        first = next(r for r in seen if r["state"] == "e-stop")
        # Latched at the arm's next tick, counted in ticks (an "arm" record each), not in
        # seconds: at most the tick under way at the press still reported the arm active.
        after_press = [r for r in seen if r["wall_time"] >= pressed]
        assert [r["state"] for r in after_press[:2]].count("e-stop") >= 1, after_press[:3]
        assert first["torque_sent"] == [0.0] * 7
        trajectories = len(read_metrics(tmp_path, "data"))
        time.sleep(1.0)
        assert all(r["state"] == "e-stop" and r["torque_sent"] == [0.0] * 7
                   for r in seen if r["wall_time"] > first["wall_time"])
        # No new episode starts while latched (at most the one that was cut short is pushed).
        assert len(read_metrics(tmp_path, "data")) <= trajectories + 1
        held = len(read_metrics(tmp_path, "data"))
        runtime.reset_estop()
        wait_until(lambda: seen[-1]["state"] == "active", 10, "the arm after the reset")
        wait_until(lambda: len(read_metrics(tmp_path, "data")) > held, 30, "a new trajectory")
        events = [r["event"] for r in read_metrics(tmp_path, "safety")]
        assert events[:2] == ["estop", "reset"]
    finally:
        runtime.request_stop("operator")
        runtime_thread.join(60)
    assert read_json(tmp_path / "status.json")["state"] == "stopped"


def test_workers_stop_on_their_own_when_the_supervisor_is_killed(tmp_path):
    runs = tmp_path / "runs"
    run = cli("run", "reach", "--time-scale", "4", "--trajectories", "500", "--eval-episodes",
              "1", "--reset", "teleport", "--runs-dir", str(runs))
    run_dir = only_run_dir(runs)
    wait_until(lambda: len(read_metrics(run_dir, "policy")) >= 1, 120, "a policy step")
    os.kill(run.pid, signal.SIGKILL)  # the supervisor only: its workers are orphaned
    run.wait(30)

    def group_gone() -> bool:
        try:
            os.killpg(run.pid, 0)
        except ProcessLookupError:
            return True
        return False

    wait_until(group_gone, 60, "every worker process to exit")
    assert load_checkpoint(run_dir / "checkpoints" / "policy.pt")["version"] >= 1
