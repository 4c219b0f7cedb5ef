"""The sequential trainer on MuJoCo (fast pacing): seeded from the run seed, writing the
asynchronous runs' metrics streams, and built from the same steps as the workers."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import pytest
import torch

from robot_app.env import PR2Env
from robot_app.evaluation.plots import plot_learning_curves
from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.checkpoints import save_policy
from robot_app.learning.payloads import PolicyPayload
from robot_app.learning.policy import LOG_STD_MIN, GaussianMLPPolicy
from robot_app.learning.runtime.sequential_run import SequentialRun
from robot_app.learning.sequential import SequentialConfig, SequentialLearner, train_sequential
from robot_app.learning.servers import (LocalDataServer, ParamLayout, SharedParamServer,
                                        TrajectoryJournal)
from robot_app.learning.steps import collect_episode, evaluate_deterministic
from robot_app.learning.telemetry import DataRecord, EvalRecord, ModelRecord, PolicyRecord
from robot_app.learning.workers import DataWorker
from robot_app.runs import read_metrics, save_task_copy, write_run_config
from robot_app.tasks import load_task

HORIZON = 30  # reach: steps per episode
TINY = {"task": "reach", "algo": "metrpo", "iterations": 2, "rollouts_per_iteration": 2,
        "max_epochs": 2, "policy_steps": 1, "eval_episodes": 1, "stop_on_success": False,
        "pacing": "fast"}


def learn(seed: int, iterations: int = 2):
    """Iterations of the sequential trainer; (learner, history, emitted records)."""
    records: list[tuple[str, dict]] = []
    learner = SequentialLearner(SequentialConfig(**TINY, seed=seed), load_task("reach"),
                                emit=lambda stream, record: records.append((stream, record)))
    try:
        history = [learner.iterate(i, should_stop=lambda: False) for i in range(iterations)]
    finally:
        learner.close()
    return learner, history, records


def data_rows(records: list[tuple[str, dict]]) -> list[dict]:
    """The "data" records without their wall-clock fields."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "wall_end")}
            for stream, r in records if stream == "data"]


def test_the_run_seed_seeds_the_improver_the_ensemble_and_the_buffer():
    learner = SequentialLearner(SequentialConfig(**{**TINY, "algo": "mbmpo"}, seed=7),
                                load_task("reach"))
    learner.close()
    assert learner.improver.config.seed == 7
    assert learner.trainer.config.seed == 7 and learner.buffer.seed == 7


def test_a_sequential_round_with_the_points_from_the_joints():
    """The baseline takes the task's model_points too: its trainer has the task's chain, and
    the round's fitted ensemble predicts points that are the FK of its predicted angles."""
    from robot_app.kinematics import ArmKinematics

    task = load_task("reach")
    learner = SequentialLearner(SequentialConfig(**{**TINY, "algo": "mbmpo"},
                                                 model_points_from_joints=True), task)
    try:
        learner.iterate(0, should_stop=lambda: False)
        obs, actions, _ = learner.buffer.all_arrays()
        with torch.no_grad():
            predicted = learner.trainer.model.predict_all(obs[:50], actions[:50]).double()
    finally:
        learner.close()
    predicted = predicted.numpy().reshape(-1, 23)
    fk = ArmKinematics.from_task(task).fk_points(predicted[:, :7])
    assert learner.trainer.model.points_from_joints
    assert np.abs(predicted[:, 14:] - fk).max() < 2e-6  # m


def test_the_same_seed_gives_the_same_run_and_another_seed_another():
    first, first_history, first_records = learn(seed=3)
    again, again_history, again_records = learn(seed=3)
    other, _, _ = learn(seed=4, iterations=1)  # its first episodes and step differ already

    observations = first.buffer.all_arrays()[0]
    assert len(observations) == 2 * 2 * HORIZON
    np.testing.assert_array_equal(again.buffer.all_arrays()[0], observations)
    np.testing.assert_array_equal(again.policy.get_flat_params(), first.policy.get_flat_params())
    np.testing.assert_array_equal(again.deployed, first.deployed)
    assert [h.eval_final_distance_m for h in again_history] == \
        [h.eval_final_distance_m for h in first_history]
    assert data_rows(again_records) == data_rows(first_records)  # returns, distances, members

    assert not np.array_equal(other.buffer.all_arrays()[0], observations[:2 * HORIZON])
    assert not np.allclose(other.policy.get_flat_params(), first.policy.get_flat_params())


def test_a_sequential_run_writes_the_streams_and_columns_of_an_async_run(tmp_path):
    config = SequentialConfig(**TINY, seed=0)
    write_run_config(tmp_path, "sequential", config)
    progress = SequentialRun(config, tmp_path, tensorboard=False).run()
    assert progress.trajectories == 4 and progress.policy_version == 2

    columns = {"data": DataRecord, "model": ModelRecord, "policy": PolicyRecord,
               "eval": EvalRecord}
    for stream, record_class in columns.items():
        rows = read_metrics(tmp_path, stream)
        assert rows, f"no metrics/{stream}.csv"
        parsed = [record_class.from_record(row) for row in rows]  # every column is there
        assert all(type(p) is record_class for p in parsed)
    data = [DataRecord.from_record(r) for r in read_metrics(tmp_path, "data")]
    assert [d.seq for d in data] == [0, 1, 2, 3] and all(d.steps == HORIZON for d in data)
    assert [d.policy_version for d in data] == [0, 0, 1, 1]  # versions count policy steps
    policy = [PolicyRecord.from_record(r) for r in read_metrics(tmp_path, "policy")]
    assert [(p.version, p.model_version) for p in policy] == [(1, 1), (2, 2)]
    assert "imagined_return" in policy[0].stats
    model = [ModelRecord.from_record(r) for r in read_metrics(tmp_path, "model")]
    assert model[-1].transitions == 4 * HORIZON and {m.version for m in model} == {1, 2}
    assert len(read_metrics(tmp_path, "sequential")) == 2  # one row per iteration, kept

    # The best evaluated policy keeps its evaluation's reset seeds (eval --in-run-starts).
    from robot_app.learning.checkpoints import load_policy
    from robot_app.learning.eval_worker import EVAL_SEED_OFFSET

    best = load_policy(tmp_path / "checkpoints" / "best.pt")[1]["evaluation"]
    assert len(best["reset_seeds"]) == best["episodes"] == 1
    assert best["reset_seeds"][0] >= EVAL_SEED_OFFSET

    plotted = plot_learning_curves(tmp_path, tmp_path / "curves.png")
    assert {"final distance", "model validation loss", "data staleness",
            "policy staleness"} <= set(plotted["panels"])


def test_an_episode_and_the_deterministic_evaluation_on_the_arm():
    task = load_task("reach")
    policy = GaussianMLPPolicy()
    before = policy.get_flat_params()
    with_noise = before + np.random.default_rng(0).normal(0, 0.05, before.shape)
    env = PR2Env(task, pacing="fast")
    try:
        episode = collect_episode(env, lambda obs: policy.act(obs), seed=1)
        assert episode.steps == HORIZON and episode.obs.shape == (HORIZON, 23)
        assert episode.actions.shape == (HORIZON, 7) and np.abs(episode.actions).max() <= 1.0
        np.testing.assert_array_equal(episode.obs[1:], episode.next_obs[:-1])
        assert episode.robot_time_s(task.control_period_s) == pytest.approx(HORIZON * 0.1)
        assert collect_episode(env, lambda obs: policy.act(obs), seed=1,
                               should_stop=lambda: True) is None
        played = evaluate_deterministic(env, policy, with_noise, [5, 6])
        again = evaluate_deterministic(env, policy, with_noise, [5, 6])
        mine = evaluate_deterministic(env, policy, None, [5])
    finally:
        env.close()
    np.testing.assert_array_equal(policy.get_flat_params(), before)  # a copy acted
    assert [e.final_distance_m for e in played] == [e.final_distance_m for e in again]
    assert played[0].final_distance_m != mine[0].final_distance_m  # the given params acted


def test_a_resumed_data_worker_collects_its_first_trajectory_with_the_restored_policy(tmp_path):
    config = AsyncConfig(task="reach", pacing="fast", total_trajectories=1, eval_episodes=0)
    policy = GaussianMLPPolicy()
    with torch.no_grad():  # not the initial policy (mean ~0): mean 0.5, next to no noise
        policy.mean_net[-1].bias.fill_(0.5)
        policy.log_std.fill_(LOG_STD_MIN)
    save_policy(tmp_path / "checkpoints" / "policy.pt", policy, None, version=7, steps=7,
                task="reach")
    ctx = mp.get_context("spawn")
    servers = Servers(
        data=LocalDataServer(ctx, TrajectoryJournal(tmp_path / "data")),
        model=None,  # a data worker pulls only the policy
        policy=SharedParamServer(ctx, ParamLayout.of(PolicyPayload.template(config)),
                                 tmp_path / "policy.bin"))
    records = []
    worker_ctx = WorkerContext(tmp_path, lambda: False,
                               lambda stream, record: records.append((stream, record)),
                               resume=True)
    DataWorker(config, 0, servers, worker_ctx).run()
    (trajectory,) = servers.data.pull_all(wait_s=5.0)
    servers.data.close()
    assert trajectory.policy_version == 7 and trajectory.member == -1
    # the actions are the restored policy's (std 0.0067 of the limits about its mean)
    np.testing.assert_allclose(trajectory.actions, policy.act(trajectory.obs, deterministic=True),
                               atol=0.05)
    data = [DataRecord.from_record(r) for s, r in records if s == "data"]
    assert [d.policy_version for d in data] == [7] and data[0].staleness == 0


def test_the_budget_ends_collection_at_an_episode_not_at_the_round_s_end():
    """With physical resets a round of 5 episodes is ~26 s of robot time: a 10 s budget must
    stop at the episode that crosses it (overshoot under one episode), not after the round."""
    config = SequentialConfig(task="reach", iterations=3, rollouts_per_iteration=5,
                              max_epochs=1, policy_steps=1, robot_time_budget_s=10.0,
                              eval_episodes=0, seed=0)
    history = train_sequential(config)
    assert len(history) == 1
    (stats,) = history
    episode_s = 30 * 0.1  # plus its reset, which the check below allows for
    assert 10.0 <= stats.robot_time_s < 10.0 + 2 * episode_s + 3.0
    assert stats.env_steps < 5 * 30  # the round was cut short


def wide_training_noise_task(folder, training_noise_rad: float = 0.3):
    """reach (noise_rad 0.05) with the training arm's reset noise widened, as a task file."""
    from robot_app.tasks import tasks_dir

    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    assert "\nnoise_rad = 0.05" in text
    text = text.replace("\nnoise_rad = 0.05", f"\ntraining_noise_rad = {training_noise_rad}\n"
                                              "noise_rad = 0.05", 1)
    path = folder / "reach_wide.toml"
    path.write_text(text, encoding="utf-8")
    return path


def start_offsets(observations, task) -> np.ndarray:
    """Each episode's largest joint offset from the task's initial configuration (rad)."""
    return np.abs(np.asarray(observations)[:, :7] - task.initial_q).max(axis=1)


def data_worker_starts(config: AsyncConfig, folder) -> list[np.ndarray]:
    """The first observations of the trajectories one DataWorker collects under `config`."""
    ctx = mp.get_context("spawn")
    servers = Servers(
        data=LocalDataServer(ctx, TrajectoryJournal(folder / "data")), model=None,
        policy=SharedParamServer(ctx, ParamLayout.of(PolicyPayload.template(config)),
                                 folder / "policy.bin"))
    try:
        DataWorker(config, 0, servers, WorkerContext(folder, lambda: False,
                                                     lambda stream, record: None)).run()
        # The notices travel through a multiprocessing queue's feeder thread: one pull can see
        # only some of them on a busy machine, so pull until all are in (or a long deadline).
        trajectories, deadline = [], time.monotonic() + 60.0
        while len(trajectories) < config.total_trajectories and time.monotonic() < deadline:
            trajectories += servers.data.pull_all(wait_s=1.0)
    finally:
        servers.data.close()
    assert len(trajectories) == config.total_trajectories
    return [t.obs[0] for t in trajectories]


def test_the_training_arm_resets_with_the_training_noise_and_evaluation_with_the_task_s(tmp_path):
    path = wide_training_noise_task(tmp_path)
    task = load_task(path)
    # The data worker's arm: its trajectories start farther out than noise_rad allows.
    config = AsyncConfig(task=str(path), pacing="fast", total_trajectories=3, eval_episodes=0,
                         reset="teleport")
    trained = start_offsets(data_worker_starts(config, tmp_path), task)
    assert trained.max() > 0.1 and trained.max() <= 0.3 + 1e-6, trained
    # The sequential learner's training arm does the same; its evaluation arm keeps noise_rad.
    learner = SequentialLearner(SequentialConfig(**{**TINY, "task": str(path)}, seed=0), task)
    try:
        assert learner.env.reset_noise_rad == 0.3
        assert learner.eval_env.reset_noise_rad == 0.05
    finally:
        learner.close()
    # Every evaluation arm (in-run, `robot-app eval`, replay) is a PR2Env(task): noise_rad.
    env = PR2Env(task, pacing="fast")
    try:
        evaluated = start_offsets([env.reset(seed=s)[0] for s in range(8)], task)
    finally:
        env.close()
    assert evaluated.max() <= 0.05 + 1e-6 and evaluated.max() > 0.02, evaluated


def test_a_data_worker_resets_as_its_run_folder_s_copy_of_the_task_says(tmp_path):
    # A run started on reach at a wide training noise, its config naming tasks/reach.toml
    # (0.05 rad, as it reads now): the worker takes the copy in the run folder, what it trained on.
    save_task_copy(tmp_path, load_task(wide_training_noise_task(tmp_path)))
    config = AsyncConfig(task="reach", pacing="fast", total_trajectories=3, eval_episodes=0,
                         reset="teleport")
    trained = start_offsets(data_worker_starts(config, tmp_path), load_task("reach"))
    assert trained.max() > 0.1 and trained.max() <= 0.3 + 1e-6, trained


def test_the_run_s_training_noise_overrides_the_task_file_s_and_never_the_evaluation_s(tmp_path):
    # `--training-noise-rad` lands in the run's config (tests/sim/test_launch.py); here both
    # learners' training arms take it over the task file's 0.3 rad.
    path = wide_training_noise_task(tmp_path)
    task = load_task(path)
    config = AsyncConfig(task=str(path), pacing="fast", total_trajectories=2, eval_episodes=0,
                         reset="teleport", training_noise_rad=0.01)
    trained = start_offsets(data_worker_starts(config, tmp_path), task)
    assert trained.max() <= 0.01 + 1e-6, trained
    learner = SequentialLearner(SequentialConfig(**{**TINY, "task": str(path)}, seed=0,
                                                 training_noise_rad=0.0), task)
    try:
        assert learner.env.reset_noise_rad == 0.0
        assert learner.eval_env.reset_noise_rad == 0.05
    finally:
        learner.close()


def test_the_sequential_learner_imagines_through_the_task_s_fixture_gate_when_asked(tmp_path):
    from robot_app.learning.fixture import FixtureEntryGate
    from robot_app.tasks import tasks_dir

    text = (tasks_dir() / "shape_matching.toml").read_text(encoding="utf-8")
    path = tmp_path / "shape_gate.toml"
    path.write_text(text.replace("\npass_rate = 0.95\n",
                                 "\npass_rate = 0.95\nimagined_entry_tolerance_m = 0.004\n"),
                    encoding="utf-8")
    config = SequentialConfig(**{**TINY, "task": str(path)}, seed=0)
    gated = SequentialLearner(config, load_task(path))
    plain = SequentialLearner(SequentialConfig(**{**TINY, "task": "shape_matching"}, seed=0),
                              load_task("shape_matching"))
    try:
        imagined = gated.imagined()
        assert isinstance(imagined, FixtureEntryGate) and imagined.ensemble is gated.trainer.model
        assert plain.imagined() is plain.trainer.model
    finally:
        gated.close()
        plain.close()
