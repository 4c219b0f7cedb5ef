"""Run folders that fail safe: a damaged checkpoint or journal entry is named, with "move it
away", before any worker starts (exit 2); a resume without its journal is refused; a bad
trajectory in a live run is quarantined instead of crashing the model worker; two resumes of
one folder cannot both run, and the second one counts what the first collected; writes are
fsynced down to the folder entry, and .tmp leftovers go at start."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from support.waiting import wait_until

from robot_app.learning.checkpoints import save_policy
from robot_app.learning.dynamics import EnsembleTrainer
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.runtime import LocalRuntime
from robot_app.learning.servers import Trajectory, TrajectoryJournal
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import (RunInUse, load_checkpoint, lock_holder, read_json, read_metrics,
                            save_checkpoint, write_json, write_run_config)
from robot_app.types import N_JOINTS, OBS_DIM

STEPS = 30  # reach: steps per episode
CONFIG = AsyncConfig(task="reach", pacing="fast", eval_episodes=0, total_trajectories=3)


def in_process(capsys, *args: str) -> tuple[int, str, str]:
    """robot-app's main() in this process: (exit code, stdout, stderr). A refused resume starts
    no process, so none is needed here."""
    from robot_app.cli import main

    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def trajectory(worker: int, seq: int, *, rng=None, obs_width: int = OBS_DIM,
               dtype=np.float32) -> Trajectory:
    rng = rng or np.random.default_rng(seq)
    obs = rng.normal(0, 0.1, (STEPS + 1, obs_width)).astype(dtype)
    return Trajectory(obs=obs[:-1], actions=rng.uniform(-1, 1, (STEPS, N_JOINTS)).astype(dtype),
                      next_obs=obs[1:], rewards=-np.ones(STEPS, dtype), final_distance_m=0.2,
                      success=False, robot_time_s=3.0, policy_version=0, member=-1,
                      worker=worker, seq=seq, wall_start=100.0 + seq, wall_end=103.0 + seq)


def past_run(folder: Path) -> Path:
    """A stopped async reach run folder as a run leaves it: config.json, status.json, a journal
    of two trajectories, and real model and policy checkpoints of the run's sizes."""
    folder.mkdir(parents=True)
    write_run_config(folder, "async", CONFIG, runtime="local")
    journal = TrajectoryJournal(folder / "data")
    for seq in range(2):
        journal.append(trajectory(0, seq))
    write_json(folder / "status.json", {"state": "stopped", "mode": "async", "trajectories": 2})
    trainer = EnsembleTrainer(CONFIG.dynamics)
    save_checkpoint(folder / "checkpoints" / "model.pt", {
        "trainer": trainer.state_dict(), "version": 1,
        "obs_stats": torch.stack([torch.zeros(OBS_DIM), torch.ones(OBS_DIM)]).double()})
    save_policy(folder / "checkpoints" / "policy.pt", GaussianMLPPolicy(), None, version=2,
                steps=2, task="reach")
    return folder


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a copy cut short


def nan_in_model(path: Path) -> None:
    state = load_checkpoint(path)
    weights = state["trainer"]["model"]
    first = next(k for k, v in weights.items() if v.is_floating_point())
    weights[first].view(-1)[0] = float("nan")
    save_checkpoint(path, state)


def nan_in_policy(path: Path) -> None:
    state = load_checkpoint(path)
    state["theta"][3] = float("nan")
    state["deployed_theta"][3] = float("nan")
    save_checkpoint(path, state)


def nan_best(path: Path) -> None:
    """A delivered best.pt (learning.delivery) with NaN parameters, beside a sound policy.pt."""
    shutil.copy(path.with_name("policy.pt"), path)
    nan_in_policy(path)


def rewrite_entry(path: Path, **arrays) -> None:
    with np.load(path) as saved:
        values = dict(saved)
    values.update(arrays)
    with open(path, "wb") as handle:
        np.savez(handle, **values)


JOURNAL_ENTRY = "data/traj-w00-000001.npz"
DAMAGES = {
    "truncated model.pt": ("checkpoints/model.pt", truncate, "unreadable"),
    "NaN in model.pt": ("checkpoints/model.pt", nan_in_model, "NaN"),
    "truncated policy.pt": ("checkpoints/policy.pt", truncate, "unreadable"),
    "NaN in policy.pt": ("checkpoints/policy.pt", nan_in_policy, "NaN"),
    "NaN in the delivered best.pt": ("checkpoints/best.pt", nan_best, "NaN"),
    "truncated journal entry": (JOURNAL_ENTRY, truncate, "unreadable"),
    "journal entry of a wrong shape": (
        JOURNAL_ENTRY, lambda p: rewrite_entry(p, obs=np.zeros((STEPS, OBS_DIM - 1), np.float32)),
        "wrong shapes"),
    "journal entry of a wrong dtype": (
        JOURNAL_ENTRY, lambda p: rewrite_entry(p, actions=np.zeros((STEPS, N_JOINTS), np.int64)),
        "dtype int64"),
    "NaN in a journal entry": (
        JOURNAL_ENTRY, lambda p: rewrite_entry(
            p, next_obs=np.full((STEPS, OBS_DIM), np.nan, np.float32)), "NaN"),
}


def folder_state(run_dir: Path) -> dict[str, str]:
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_resume_of_a_damaged_file_is_refused_naming_it_before_any_worker_starts(
        tmp_path, capsys, damage):
    run_dir = past_run(tmp_path / "20260101-000000-reach-async")
    name, spoil, problem = DAMAGES[damage]
    spoil(run_dir / name)
    before = folder_state(run_dir)
    code, _, err = in_process(capsys, "resume", str(run_dir), "--trajectories", "4")
    assert code == 2, err
    (line,) = err.strip().splitlines()  # one line, no traceback
    assert line.startswith(f"error: {run_dir / name} is damaged") and problem in line, line
    assert "Move it away (`" in line
    # No worker started and nothing changed: no status written, no servers, the budget unsaved.
    assert folder_state(run_dir) == before
    assert not (run_dir / "params").exists() and not (run_dir / "metrics").exists()


def test_the_undamaged_folder_of_those_tests_passes_the_checks(tmp_path):
    run_dir = past_run(tmp_path / "run")
    runtime = LocalRuntime(CONFIG, run_dir, resume=True, tensorboard=False)
    assert (runtime.initial_counts.pushed, runtime.initial_counts.transitions_pushed) == (2, 60)


def test_moving_the_damaged_file_away_as_told_lets_the_resume_pass_the_checks(tmp_path, capsys):
    run_dir = past_run(tmp_path / "run")
    rewrite_entry(run_dir / JOURNAL_ENTRY, obs=np.full((STEPS, OBS_DIM), np.inf, np.float32))
    code, _, err = in_process(capsys, "resume", str(run_dir))
    assert code == 2
    command = err.split("Move it away (`")[1].split("`")[0]
    assert command.startswith("mkdir -p ") and "data/quarantine" in command
    assert os.system(command) == 0
    status = read_json(run_dir / "status.json")  # 2 recorded: 1 in the journal, 1 quarantined
    assert status["trajectories"] == 2
    assert LocalRuntime(CONFIG, run_dir, resume=True, tensorboard=False).initial_counts.pushed == 1


def test_eval_of_a_damaged_policy_checkpoint_exits_2_naming_it(tmp_path, capsys):
    run_dir = past_run(tmp_path / "run")
    nan_in_policy(run_dir / "checkpoints" / "policy.pt")
    code, _, err = in_process(capsys, "eval", str(run_dir), "--episodes", "1", "--no-video",
                              "--no-plot")
    assert code == 2
    (line,) = err.strip().splitlines()
    assert f"{run_dir / 'checkpoints' / 'policy.pt'} is damaged" in line and "NaN" in line
    assert not (run_dir / "eval").exists()  # no episode ran


def test_a_resume_without_its_journal_folder_is_refused_saying_what_is_missing(tmp_path, capsys):
    run_dir = past_run(tmp_path / "run")
    shutil.rmtree(run_dir / "data")
    code, _, err = in_process(capsys, "resume", str(run_dir), "--trajectories", "4")
    assert code == 2
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: {run_dir / 'data'} is missing") and "journal" in line
    assert not (run_dir / "data").exists()  # not re-created empty, as a fresh start would


def test_a_resume_whose_journal_lost_files_is_refused_with_the_counts(tmp_path, capsys):
    run_dir = past_run(tmp_path / "run")
    (run_dir / JOURNAL_ENTRY).unlink()
    code, _, err = in_process(capsys, "resume", str(run_dir))
    assert code == 2
    assert "holds 1 trajectories" in err and "records 2" in err and "missing" in err


def test_write_json_and_checkpoints_fsync_the_file_and_then_its_folder(tmp_path, monkeypatch):
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    write_json(tmp_path / "status.json", {"state": "running"})
    assert synced == ["file", "folder"]  # the bytes, then the rename's folder entry
    synced.clear()
    save_checkpoint(tmp_path / "checkpoints" / "model.pt", {"version": 1})
    assert synced == ["file", "folder"]
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "checkpoints", "model.pt", "status.json"]  # no .tmp left behind


# --- live runs (real workers) -------------------------------------------------------------------


def bad_trajectories() -> list[Trajectory]:
    """What a data worker with a failing sensor would push: a NaN and a wrong shape (worker 7:
    an arm of its own, so its sequence numbers meet no real worker's)."""
    nan = trajectory(7, 0)
    nan.obs[5, 3] = np.nan
    return [nan, trajectory(7, 1, obs_width=OBS_DIM + 2)]


@pytest.fixture(scope="module")
def quarantined_run(tmp_path_factory):
    """A live run (3 trajectories, fast pacing) into whose data server two bad trajectories
    are pushed after its first real one; (run folder, final progress, records seen)."""
    run_dir = tmp_path_factory.mktemp("quarantine") / "20260101-000000-reach-async"
    runtime = LocalRuntime(CONFIG, run_dir, tensorboard=False)
    seen: list[tuple[str, dict]] = []

    def on_record(stream: str, record: dict, progress) -> None:
        seen.append((stream, record))
        if stream == "data" and record["seq"] == 0:
            for bad in bad_trajectories():
                runtime._servers.data.push(bad)  # through the journal and the queue, as a push

    progress = runtime.run(on_record=on_record)
    return run_dir, progress, seen


def test_a_bad_trajectory_in_a_live_run_is_quarantined_counted_and_logged_not_a_crash(
        quarantined_run):
    run_dir, progress, seen = quarantined_run
    assert (progress.state, progress.reason) == ("completed", "trajectory cap 3 reached")
    assert progress.quarantined == 2
    status = read_json(run_dir / "status.json")
    assert status["state"] == "completed" and status["quarantined"] == 2 and not status["error"]
    folder = run_dir / "data" / "quarantine"
    assert sorted(p.name for p in folder.glob("*.npz")) == [
        "traj-w07-000000.npz", "traj-w07-000001.npz"]
    assert sorted(p.name for p in (run_dir / "data").glob("*.npz")) == [
        f"traj-w00-00000{k}.npz" for k in range(3)]  # the journal holds only sound ones
    logged = [json.loads(line) for line in (folder / "quarantine.jsonl").read_text().splitlines()]
    assert [entry["journal_name"] for entry in logged] == [
        "traj-w07-000000.npz", "traj-w07-000001.npz"]
    assert "NaN" in logged[0]["problem"] and "wrong shapes" in logged[1]["problem"]
    shown = [record for stream, record in seen if stream == "quarantine"]
    assert [(r["worker"], r["seq"]) for r in shown] == [(7, 0), (7, 1)]
    # the model side took every sound transition (the last model record counts them)
    assert read_metrics(run_dir, "model")[-1]["transitions"] == 3 * STEPS
    # and the folder resumes: the journal's entries all pass the checks
    resumed = LocalRuntime(CONFIG, run_dir, resume=True, tensorboard=False)
    assert resumed.initial_counts.pushed == 3 and resumed.progress.quarantined == 2


def test_two_resumes_of_one_folder_never_run_at_once_and_the_second_counts_the_first(tmp_path):
    """Both resumes are built (and pass their checks) while no process holds the folder; the
    lock lets only one run, and the second, run after the first ended, counts from the journal
    as it is then, continuing the sequence numbers: no trajectory is overwritten."""
    run_dir = past_run(tmp_path / "run")
    first = LocalRuntime(CONFIG.model_copy(update={"total_trajectories": 4}), run_dir,
                         resume=True, tensorboard=False)
    second = LocalRuntime(CONFIG.model_copy(update={"total_trajectories": 6}), run_dir,
                          resume=True, tensorboard=False)
    assert first.initial_counts.pushed == second.initial_counts.pushed == 2
    # leftovers of writes a SIGKILL cut short (of files these runs do not write again, so only
    # the clean-up can remove them): removed once a run holds the folder
    leftovers = [run_dir / "config.json.tmp", run_dir / "eval" / "eval.json.tmp",
                 run_dir / "data" / "traj-w03-000009.tmp"]
    for path in leftovers:
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"half a write")

    outcome: dict = {}

    def run_first() -> None:
        try:
            outcome["progress"] = first.run()
        except Exception as exc:  # noqa: BLE001 - shown by the assert below
            outcome["error"] = exc

    thread = threading.Thread(target=run_first)
    thread.start()
    try:
        wait_until(lambda: lock_holder(run_dir) is not None or not thread.is_alive(), 120,
                   "the first resume to hold the folder", poll_s=0.01)
        if thread.is_alive():  # (a first resume that already ended cannot be raced)
            with pytest.raises(RunInUse, match="in use"):
                second.run()
            assert not hasattr(second, "_processes")  # no worker of the second one started
    finally:
        thread.join(300)
    assert "progress" in outcome and outcome["progress"].state == "completed", outcome
    assert not any(path.exists() for path in leftovers)
    journal = sorted(p.name for p in (run_dir / "data").glob("traj-w00-*.npz"))
    assert journal == [f"traj-w00-00000{k}.npz" for k in range(4)]
    before = {name: (run_dir / "data" / name).read_bytes() for name in journal}

    progress = second.run()  # the folder is free now; it starts from 4, not from the 2 it saw
    assert (progress.state, progress.reason) == ("completed", "trajectory cap 6 reached")
    journal = sorted(p.name for p in (run_dir / "data").glob("traj-w00-*.npz"))
    assert journal == [f"traj-w00-00000{k}.npz" for k in range(6)]
    assert all((run_dir / "data" / name).read_bytes() == data for name, data in before.items())
    status = read_json(run_dir / "status.json")
    assert status["trajectories"] == 6
    assert [s["state"] for s in status["sessions"]] == ["completed"] * 2
