"""The asynchronous runtime end to end, its learning side: workers in their own processes,
talking only through the servers; the policy-step cap, batch collection, the in-order mode, the
policy normaliser and the joints' model in a real run. Stopping, killing and signalling a run:
tests/sim/test_async_stops.py."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from robot_app.kinematics import target_points
from robot_app.learning.normaliser import policy_obs_stats
from robot_app.learning.runtime import LocalRuntime
from robot_app.learning.servers import TrajectoryJournal
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import load_checkpoint, read_json, read_metrics
from robot_app.types import OBS_DIM

ROOT = Path(__file__).resolve().parents[2]
HORIZON = 30  # reach: steps per episode


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.1)


def run_until(runtime: LocalRuntime, condition, timeout_s: float, what: str):
    """Run `runtime` in a thread until `condition()` holds, then stop it; the final Progress.

    How many trajectories the arm collects while the model and policy workers take a step
    depends on how fast the CPU is (the arm runs in robot time, learning in CPU time), so
    tests about their interplay run until what they need has happened, not for a fixed count."""
    outcome: dict = {}

    def run() -> None:
        try:
            outcome["progress"] = runtime.run()
        except Exception as exc:  # noqa: BLE001 - raised again below, in the test's thread
            outcome["error"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    try:
        wait_until(lambda: condition() or not thread.is_alive(), timeout_s, what)
    finally:
        runtime.request_stop("the test has seen enough")
        thread.join(120)
    assert not thread.is_alive(), "the run did not stop within 120 s of the request"
    if "error" in outcome:
        raise outcome["error"]
    assert condition(), f"the run ended ({outcome['progress'].reason}) before {what}"
    return outcome["progress"]


def test_an_async_run_learns_in_parallel_and_leaves_a_complete_run_folder(tmp_path):
    config = AsyncConfig(task="reach", pacing="realtime", time_scale=4.0, total_trajectories=500,
                         eval_episodes=1, eval_interval_s=0.5, stop_on_success=False,
                         checkpoint_interval_s=1.0)

    def learned_while_collecting() -> bool:
        data = read_metrics(tmp_path, "data")
        return (len(read_metrics(tmp_path, "policy")) >= 2 and bool(read_metrics(tmp_path, "eval"))
                and bool(data) and data[-1]["policy_version"] > 0)

    progress = run_until(LocalRuntime(config, tmp_path, tensorboard=True),
                         learned_while_collecting, 240, "two policy steps, an evaluation and a "
                         "trajectory collected by a learned policy")

    assert progress.state == "stopped"
    journal = TrajectoryJournal(tmp_path / "data").load_all()
    collected = len(journal)
    assert collected == progress.trajectories >= 2
    assert sum(t.steps for t in journal) == progress.env_steps == collected * HORIZON
    # Every collected transition reached the model side.
    assert read_metrics(tmp_path, "model")[-1]["transitions"] == collected * HORIZON
    # The three loops ran side by side: policies improved while the arm collected.
    data = read_metrics(tmp_path, "data")
    policy = read_metrics(tmp_path, "policy")
    assert len(data) == collected and len(policy) >= 2
    assert [r["version"] for r in policy] == sorted({r["version"] for r in policy})
    assert data[-1]["policy_version"] > 0, "the last trajectories were collected by a learned policy"
    assert all(r["staleness"] >= 0 for r in data + policy)
    assert read_metrics(tmp_path, "eval"), "the evaluator measured at least one policy"
    # Checkpoints load without unpickling code, and match what was pushed last.
    saved = load_checkpoint(tmp_path / "checkpoints" / "policy.pt")
    assert saved["version"] == policy[-1]["version"]
    assert np.isfinite(saved["theta"].numpy()).all()
    # MB-MPO acts outside training with its adaptation to the ensemble, saved beside theta.
    assert saved["deployed_theta"].shape == saved["theta"].shape
    assert not np.allclose(saved["deployed_theta"].numpy(), saved["theta"].numpy())
    model = load_checkpoint(tmp_path / "checkpoints" / "model.pt")
    assert model["version"] >= 1 and "trainer" in model
    status = read_json(tmp_path / "status.json")
    assert status["state"] == "stopped" and status["trajectories"] == collected
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    # The run took about as long as the robot's collection.
    span = progress.ended - progress.collection_started
    assert progress.collection_s > 0 and span >= progress.collection_s


COLLECTION_BATCH = 3  # N of the batch-collection run


def policy_changes(versions: list[int]) -> list[int]:
    """Indices of the trajectories collected by a newer policy than the one before."""
    return [i for i in range(1, len(versions)) if versions[i] != versions[i - 1]]


@pytest.fixture(scope="module")
def capped_batch_run(tmp_path_factory) -> Path:
    """One run for two ablations that do not interact (one run's start-up saved): the data
    worker takes a new policy at most every COLLECTION_BATCH trajectories, the policy worker
    takes at most 0.5 steps per trajectory the model has seen; the policy's normaliser
    is fitted to the start-to-target path as well, and the model takes its points from the
    forward kinematics of its joints (neither interacts either). It runs until the data worker
    took a new policy twice (so the policy worker stepped twice), however fast the CPU."""
    folder = tmp_path_factory.mktemp("capped_batch_run")
    config = AsyncConfig(task="reach", pacing="realtime", time_scale=4.0, total_trajectories=500,
                         eval_episodes=0, stop_on_success=False, reset="teleport",
                         collection_batch=COLLECTION_BATCH, policy_steps_per_trajectory=0.5,
                         obs_normalizer="start_to_target",
                         dynamics={"points_from_joints": True})

    def took_a_new_policy_twice() -> bool:
        return len(policy_changes([r["policy_version"] for r in read_metrics(folder, "data")])) >= 2

    run_until(LocalRuntime(config, folder, tensorboard=False), took_a_new_policy_twice, 300,
              "the data worker to take a new policy twice")
    return folder


def test_policy_steps_per_trajectory_bounds_the_policy_worker(capped_batch_run):
    policy, data = read_metrics(capped_batch_run, "policy"), read_metrics(capped_batch_run, "data")
    assert len(policy) >= 2
    # Step k (from 0) starts only while k < 0.5 x the trajectories the model had seen, and the
    # model never sees more than were collected: with 8 trajectories, at most 4 steps.
    assert len(policy) - 1 < 0.5 * len(data), (len(policy), len(data))
    assert policy[-1]["version"] == len(policy)


def test_the_policy_normaliser_is_fitted_once_to_the_first_data_and_the_path_to_the_target(
        capped_batch_run):
    """The model worker fixes the policy's normaliser at its first epoch, from the trajectories
    it had then (the first one, or the first few when they arrived together), as
    learning.normaliser says for the run's obs_normalizer; the policy checkpoint carries it."""
    config = AsyncConfig(task="reach", obs_normalizer="start_to_target")  # as the fixture's
    saved = load_checkpoint(capped_batch_run / "checkpoints" / "policy.pt")["theta"].numpy()
    mean, std = saved[-2 * OBS_DIM:-OBS_DIM], saved[-OBS_DIM:]
    model = load_checkpoint(capped_batch_run / "checkpoints" / "model.pt")["obs_stats"].numpy()
    np.testing.assert_allclose(model, np.stack([mean, std]), rtol=1e-6)
    journal = sorted(TrajectoryJournal(capped_batch_run / "data").load_all(), key=lambda t: t.seq)
    task = config.load_task()
    fits = [policy_obs_stats(np.concatenate([t.obs for t in journal[:k]]), task,
                             config.obs_normalizer) for k in range(1, len(journal) + 1)]
    assert any(np.allclose(m, mean) and np.allclose(s, std) for m, s in fits)
    goal = np.concatenate([task.target_q, np.zeros(7), target_points(task).reshape(-1)])
    assert np.abs((goal - mean) / std)[:7].max() < 3  # the target inside the policy's inputs


def test_the_model_of_a_run_with_points_from_joints_predicts_points_the_arm_can_be_at(
        capped_batch_run):
    """The model worker gave its trainer the task's kinematics; the saved ensemble predicts only
    the joints and its points are the Pinocchio FK of its predicted angles; the policy worker,
    whose template ensemble starts without the chain, took its steps on the published ones."""
    from robot_app.kinematics import ArmKinematics
    from robot_app.learning.planner import run_ensemble

    model = run_ensemble(capped_batch_run)
    assert model.points_from_joints and model.out_dim == 14
    journal = TrajectoryJournal(capped_batch_run / "data").load_all()
    obs = np.concatenate([t.obs for t in journal])[:200]
    actions = np.concatenate([t.actions for t in journal])[:200]
    with torch.no_grad():
        predicted = model.predict_all(obs, actions).double().numpy().reshape(-1, OBS_DIM)
    kin = ArmKinematics.from_task(AsyncConfig(task="reach").load_task())
    assert np.abs(predicted[:, 14:] - kin.fk_points(predicted[:, :7])).max() < 2e-6  # m
    assert len(read_metrics(capped_batch_run, "policy")) >= 2  # steps on the published models


def test_in_order_learning_takes_turns_fit_then_policy_steps(tmp_path):
    """The seed paper's partially asynchronous mode (its section 5.2): the model is published
    once per fit to early stopping, and the policy takes exactly G steps on each one."""
    config = AsyncConfig(task="reach", pacing="realtime", time_scale=4.0, total_trajectories=500,
                         eval_episodes=0, stop_on_success=False, learning_order="in_order",
                         policy_steps_per_model=2, model_max_epochs=4, reset="teleport")
    run_until(LocalRuntime(config, tmp_path, tensorboard=False),
              lambda: any(r["model_version"] >= 2 for r in read_metrics(tmp_path, "policy")),
              240, "a policy step on the second published model")
    model, policy = read_metrics(tmp_path, "model"), read_metrics(tmp_path, "policy")
    published = int(model[-1]["version"])
    assert published >= 2, "at least two fits, so that the turns were taken"
    # several epochs per published model (the interleaved mode publishes every epoch) ...
    assert sum(r["step_s"] > 0 for r in model) > published
    # ... and at most model_max_epochs epochs per fit
    epochs_per_fit = np.bincount([int(r["version"]) for r in model if r["step_s"] > 0])
    assert epochs_per_fit.max() <= 4, epochs_per_fit
    steps = np.bincount([int(r["model_version"]) for r in policy], minlength=published + 1)
    # the model worker waited for G steps on every model but the last (cut by the stop)
    assert (steps[1:published] == 2).all(), steps
    assert steps[published] <= 2 and steps[0] == 0, steps
    assert [r["version"] for r in policy] == list(range(1, len(policy) + 1))


def test_in_order_refuses_the_policy_step_cap_that_would_deadlock_it():
    with pytest.raises(ValueError, match="in_order takes policy_steps_per_model"):
        AsyncConfig(learning_order="in_order", policy_steps_per_trajectory=1.0)


def test_batch_collection_keeps_one_policy_for_n_trajectories(capped_batch_run):
    """The paper's batch collection (its section 5.3): a new policy at most every N
    trajectories; with N = 1 (the default) the data worker takes the latest before each one."""
    n = COLLECTION_BATCH
    data = read_metrics(capped_batch_run, "data")
    versions = [int(r["policy_version"]) for r in data]
    moved = policy_changes(versions)
    assert len(moved) >= 2, versions  # the policy moved on, more than once
    assert all(b - a >= n for a, b in zip(moved, moved[1:])), versions
    # Whenever it may take a new policy (N trajectories after it last did), it takes the
    # latest: every version published before the previous trajectory ended (push, then record),
    # whatever the policy worker's speed; so versions are skipped when the policy is fast.
    published = [(r["wall_time"], int(r["version"]))
                 for r in read_metrics(capped_batch_run, "policy")]
    for b in range(1, len(data)):
        last = max([i for i in moved if i < b], default=-n)
        if b - last >= n:
            latest = max([v for t, v in published if t < data[b - 1]["wall_end"]], default=0)
            assert versions[b] >= latest, (b, versions, published)


def test_a_trust_region_is_refused_for_ppo():
    assert AsyncConfig(algo="metrpo", policy_max_kl=0.03).policy_max_kl == 0.03
    with pytest.raises(ValueError, match="meppo has none"):
        AsyncConfig(algo="meppo", policy_max_kl=0.03)
