"""The sequential trainer (the seed paper's baseline): collect -> fit -> improve, in order.

    for iteration in range(iterations):
        collect N episodes on the arm through the control loop and the safety layer
        fit the dynamics ensemble for up to E epochs (EMA early stopping ends it sooner)
        G policy-improvement steps (MB-MPO, ME-TRPO or ME-PPO) on imagined rollouts
        evaluate the deployed policy deterministically on a second simulated arm

Robot time (env steps x control period, resets included) is the budget that matters. The steps
are robot_app.learning.steps, the ones the asynchronous workers run in parallel; the telemetry
(emit) has the asynchronous runs' streams and columns (robot_app.learning.telemetry): one "data"
record per episode, one "model" record per epoch, one "policy" record per policy step, one
"eval" record per evaluation. Policy versions count policy steps, as in an asynchronous run.
Everything is seeded from the run seed: the same seed on a fast-paced MuJoCo arm gives the same
run.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import Field, model_validator

from robot_app.config import FrozenModel
from robot_app.control.operator import ArmSignals, ArmWatch
from robot_app.env import PR2Env
from robot_app.kinematics import ArmKinematics, target_points
from robot_app.learning.algorithms import ALGORITHMS, Algorithm  # noqa: F401 (re-export)
from robot_app.learning.async_config import training_noise
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.checkpoints import POLICY_CHECKPOINT, save_policy
from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.learning.fixture import imagination_model
from robot_app.learning.improvers import check_trust_region, make_improver
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.steps import (Episode, collect_episode, collection_params, deploy,
                                      evaluate_deterministic, fit_until_stopped, improve,
                                      sample_starts)
from robot_app.learning.delivery import DeliveredPolicy, saved_evaluation
from robot_app.learning.eval_worker import evaluation_seeds
from robot_app.learning.normaliser import ObsNormalizer, policy_obs_stats
from robot_app.learning.telemetry import (DataRecord, EvalRecord, ModelRecord, PolicyRecord,
                                          PASS_MARGIN, confirm_evaluation, confirmation_episodes,
                                          evaluation_passes, pass_distance)
from robot_app.runs import run_task
from robot_app.tasks import Task, load_task
from robot_app.types import N_JOINTS, OBS_DIM

Emit = Callable[[str, dict], None]


class SequentialConfig(FrozenModel):
    """Counts per iteration, and the stop criteria."""

    task: str = "reach"
    algo: Algorithm = "mbmpo"  # a name of the improver registry (learning.improvers)
    iterations: int = Field(20, gt=0)  # at most this many collect/fit/improve rounds
    rollouts_per_iteration: int = Field(5, gt=0)  # N
    max_epochs: int = Field(50, gt=0)  # E, per iteration (early stopping usually ends sooner)
    policy_steps: int = Field(5, gt=0)  # G, per iteration
    robot_time_budget_s: float = Field(600.0, gt=0)  # stop when collection used this much
    stop_on_success: bool = True  # stop once the evaluation meets the success rate
    success_rate: float = Field(0.9, gt=0, le=1)  # as AsyncConfig's criterion
    pass_margin: float = Field(PASS_MARGIN, ge=0, lt=1)  # as AsyncConfig's
    confirm_pass: bool = True  # as AsyncConfig's
    confirm_episodes: int | None = Field(None, ge=20)  # as AsyncConfig's
    eval_episodes: int = Field(20, ge=0)  # deterministic episodes after each iteration
    obs_normalizer: ObsNormalizer = "first_data"  # as AsyncConfig's
    # as AsyncConfig's: the trust region of MB-MPO and ME-TRPO (None: the improver's default)
    policy_max_kl: float | None = Field(None, gt=0)
    # the model's points from the forward kinematics of its joints (DynamicsConfig's
    # points_from_joints; the launcher sets it from the task file's model_points)
    model_points_from_joints: bool = False
    seed: int = 0  # the policy, the ensemble, the buffer's split, the improver, the resets
    device: str = "cpu"
    buffer_capacity: int = Field(100_000, gt=0)
    pacing: str = Field("fast", pattern="^(fast|realtime)$")  # of the training arm (MuJoCo)
    time_scale: float = Field(1.0, gt=0)  # robot seconds per wall second when realtime
    # How the arm gets to each episode's start (MuJoCo; the CAN arm always moves): "physical", a
    # move (control.pd.JointMove) through the control loop and the safety layer, its robot
    # time counted as a real arm pays it; "teleport" sets the state (0 s), for plumbing and quick
    # experiments only, never for reported robot time.
    reset: str = Field("physical", pattern="^(physical|teleport)$")
    # The training arm's reset noise (rad, uniform per joint around the task's start). None:
    # the task file's training_noise_rad, else its noise_rad; the launcher resolves it so
    # config.json records what the run trained on. Every evaluation arm keeps the task's
    # noise_rad, so the criterion does not move.
    training_noise_rad: float | None = Field(None, ge=0.0, le=0.5)

    @model_validator(mode="after")
    def _trust_region_fits_algo(self):
        check_trust_region(self.algo, self.policy_max_kl)
        return self


@dataclass
class IterationStats:
    iteration: int
    robot_time_s: float  # cumulative, collection and resets
    env_steps: int  # cumulative
    mean_return: float
    final_distance_m: float  # median over this iteration's rollouts
    success_rate: float
    model_val_loss: float  # mean over members after fitting
    model_epochs: int
    policy_stats: dict = field(default_factory=dict)
    wall_s: float = 0.0
    eval_success_rate: float = float("nan")  # deterministic policy, fresh reset noise
    eval_final_distance_m: float = float("nan")  # median
    eval_passed: bool = False  # the evaluation met the criterion (telemetry.evaluation_passes)
    eval_robot_time_s: float = 0.0  # cumulative, not part of robot_time_s
    collection_wall_s: float = 0.0  # cumulative wall time spent collecting (s)

    def to_row(self) -> dict:
        """A row of metrics/sequential.csv: every field, policy_stats as policy_<name>."""
        row = {k: v for k, v in self.__dict__.items() if k != "policy_stats"}
        return {**row, **{f"policy_{k}": v for k, v in self.policy_stats.items()}}


def collect_rollout(env: PR2Env, act: Callable[[np.ndarray], np.ndarray], seed: int,
                    should_stop: Callable[[], bool] | None = None) -> dict | None:
    """steps.collect_episode as the dict it used to return (Episode.as_dict), for callers
    outside learning/ that still read one (the episode video, the panel's replay, the
    experiments); new code takes the Episode."""
    episode = collect_episode(env, act, seed, should_stop=should_stop)
    return None if episode is None else episode.as_dict()


class SequentialLearner:
    """The parts of one sequential run and its counters, every random one seeded from
    config.seed; `iterate` runs one collect -> fit -> improve -> evaluate round."""

    def __init__(self, config: SequentialConfig, task: Task, arm: ArmSignals | None = None,
                 emit: Emit | None = None, run_dir: Path | None = None,
                 checkpoint_dir: Path | None = None) -> None:
        self.config, self.task, self.emit = config, task, emit or (lambda stream, record: None)
        # the evaluated parameters worth keeping: success.pt, best.pt (learning.delivery)
        self.keeper = (DeliveredPolicy(checkpoint_dir, success_rate=config.success_rate,
                                       task=config.task) if checkpoint_dir is not None else None)
        torch.manual_seed(config.seed)  # the policy's initial weights and its action noise
        self.rng = np.random.default_rng(config.seed)  # members, start batches, reset seeds
        self.buffer = TransitionBuffer(config.buffer_capacity, seed=config.seed)
        self.trainer = EnsembleTrainer(
            DynamicsConfig(seed=config.seed, device=config.device,
                           points_from_joints=config.model_points_from_joints),
            kinematics=ArmKinematics.from_task(task))
        self.policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        max_kl = {} if config.policy_max_kl is None else {"max_kl": config.policy_max_kl}
        self.improver = make_improver(config.algo, task.control.horizon_steps, seed=config.seed,
                                      **max_kl)
        self.starts: list[np.ndarray] = []  # every episode's first observation
        self.robot_time = self.eval_time = self.collection_wall = 0.0
        self.env_steps = self.policy_version = 0  # policy versions count policy steps
        self.deployed: np.ndarray | None = None  # steps.deploy's flat parameters, once improved
        self.env = PR2Env(task, pacing=config.pacing, time_scale=config.time_scale,
                          reset_mode=config.reset,
                          reset_noise_rad=training_noise(config, task))
        # Evaluation runs on its own simulated arm, as fast as it can: it measures the policy
        # and costs neither the training arm's robot time nor its wall time.
        self.eval_env = PR2Env(task, pacing="fast") if config.eval_episodes else None
        # The arm's live block and the cross-process E-STOP flag live in the run folder
        # (robot_app.live), so a panel can watch and stop a run started anywhere.
        self.watch = ArmWatch.in_run(self.env.loop, target_points(task), run_dir,
                                     emit=self.emit, arm=arm)

    def close(self) -> None:
        self.watch.close()  # the panel stops listing the arm as live
        self.env.close()
        if self.eval_env is not None:
            self.eval_env.close()

    def starts_batch(self) -> torch.Tensor:
        return sample_starts(self.starts, self.rng)

    def iterate(self, iteration: int, should_stop: Callable[[], bool]) -> IterationStats | None:
        """One round; None when should_stop ended it during collection (nothing is fitted)."""
        started = time.monotonic()
        episodes = self.collect(iteration, should_stop)
        if episodes is None:
            return None
        if iteration == 0:  # fixed once: a moving normaliser would shift the trust region
            self.policy.set_obs_normalizer(*policy_obs_stats(
                self.buffer.all_arrays()[0], self.task, self.config.obs_normalizer))
        losses, epochs = self.fit(iteration, pulled=len(episodes))
        stats = self.improve(iteration)
        self.deployed = deploy(self.improver, self.policy, self.imagined(), self.starts_batch(),
                               self.env.reward_fn, self.task.torque_limits)
        evaluation = self.evaluate()
        return IterationStats(
            iteration=iteration, robot_time_s=self.robot_time, env_steps=self.env_steps,
            mean_return=float(np.mean([e.episode_return for e in episodes])),
            final_distance_m=float(np.median([e.final_distance_m for e in episodes])),
            success_rate=float(np.mean([e.success for e in episodes])),
            model_val_loss=float(np.nanmean(losses)), model_epochs=epochs, policy_stats=stats,
            wall_s=time.monotonic() - started,
            eval_success_rate=evaluation.success_rate if evaluation else float("nan"),
            eval_final_distance_m=evaluation.final_distance_m if evaluation else float("nan"),
            eval_passed=evaluation is not None and evaluation_passes(evaluation.to_record(),
                                                                     self.config.success_rate),
            eval_robot_time_s=self.eval_time, collection_wall_s=self.collection_wall)

    def collect(self, iteration: int, should_stop: Callable[[], bool]) -> list[Episode] | None:
        """N episodes through the control loop and the safety layer; an adapting improver
        (MB-MPO) collects each with one member's adapted policy once there is a model."""
        config, task, policy = self.config, self.task, self.policy
        began, episodes = time.monotonic(), []
        self.watch.should_stop = should_stop  # the stop acts during reset moves too
        for _ in range(config.rollouts_per_iteration):
            member, params = -1, None
            if iteration > 0:
                member, params = collection_params(self.improver, policy, self.imagined(),
                                                   self.starts_batch(), self.env.reward_fn,
                                                   task.torque_limits, self.rng)
            if self.watch.hold_while_estopped(should_stop):
                return None

            def act(obs, p=params):
                self.watch.tick()  # every tick: the operator's e-stop, the arm's state
                return policy.act(obs, params=p)

            episode = collect_episode(self.env, act, seed=int(self.rng.integers(2**31)),
                                      should_stop=should_stop)
            if episode is None:
                return None
            self.buffer.add(episode.obs, episode.actions, episode.next_obs)
            episode_time = episode.robot_time_s(task.control_period_s)
            self.robot_time += episode_time
            self.env_steps += episode.steps
            self.emit(*DataRecord.of(
                episode, worker=0, seq=len(self.starts), robot_time_s=self.robot_time,
                episode_robot_time_s=episode_time, policy_version=self.policy_version,
                member=member, staleness=0).item())
            self.starts.append(episode.obs[0])
            episodes.append(episode)
            if self.robot_time >= config.robot_time_budget_s:
                break  # the budget ends collection at an episode, not at a round's end
        self.collection_wall += time.monotonic() - began
        return episodes

    def fit(self, iteration: int, pulled: int) -> tuple[np.ndarray, int]:
        """The ensemble on everything collected, to early stopping (at most E epochs)."""
        trainer, first = self.trainer, [pulled]

        def after_epoch(losses: np.ndarray, step_s: float) -> bool:
            self.emit(*ModelRecord(
                version=iteration + 1, epoch=trainer.epochs, val_loss=float(np.mean(losses)),
                members_stopped=int(trainer.stopped.sum()), transitions=self.buffer.total_added,
                trajectories=len(self.starts), pulled=first.pop() if first else 0,
                step_s=step_s).item())
            return False

        return fit_until_stopped(trainer, self.buffer, self.config.max_epochs,
                                 after_epoch=after_epoch)

    def imagined(self):
        """What the policy imagines with: the trainer's ensemble, gated by the task's fixture
        when its task file asks (learning.fixture)."""
        return imagination_model(self.task, self.trainer.model)

    def improve(self, iteration: int) -> dict[str, float]:
        """G policy steps on rollouts imagined from real start states; the last step's stats."""
        def after_step(stats: dict, step_s: float) -> None:
            self.policy_version += 1
            self.emit(*PolicyRecord(version=self.policy_version, model_version=iteration + 1,
                                    staleness=0, step_s=step_s, stats=stats).item())

        history = improve(self.improver, self.policy, self.imagined(), self.starts_batch,
                          self.env.reward_fn, self.task.torque_limits,
                          steps=self.config.policy_steps, after_step=after_step)
        return history[-1]

    def evaluate(self) -> EvalRecord | None:
        """The deployed policy (for MB-MPO its adaptation to the whole ensemble, what it is
        trained to act with), deterministically on the evaluation arm (None: no episodes)."""
        if self.eval_env is None:
            return None
        def episodes_of_fresh_seeds(n: int = self.config.eval_episodes):  # none of training's
            return evaluate_deterministic(self.eval_env, self.policy, self.deployed,
                                          evaluation_seeds(self.rng, n))

        bar = pass_distance(self.task.success_threshold_m, self.config.pass_margin)
        episodes = episodes_of_fresh_seeds()
        confirm_n = confirmation_episodes(self.config)
        confirmation = confirm_evaluation(episodes, lambda: episodes_of_fresh_seeds(confirm_n),
                                          pass_distance_m=bar,
                                          success_rate=self.config.success_rate,
                                          confirm=self.config.confirm_pass)
        self.eval_time += (sum(e.steps for e in episodes) + sum(e.steps for e in confirmation)
                           ) * self.task.control_period_s
        record = EvalRecord.of(episodes, policy_version=self.policy_version,
                               robot_time_s=self.robot_time, trajectories=len(self.starts),
                               env_steps=self.env_steps, pass_distance_m=bar,
                               confirmation=confirmation)
        if self.keeper is not None:
            deployed = self.policy.get_flat_params() if self.deployed is None else self.deployed
            saved = self.keeper.offer(self.policy, deployed, version=self.policy_version,
                                      steps=self.policy_version,
                                      evaluation=saved_evaluation(record,
                                                                  [*episodes, *confirmation]))
            record = dataclasses.replace(record, saved="+".join(saved))
        self.emit(*record.item())
        return record

    def save(self, checkpoint_dir: Path) -> None:
        """policy.pt in the format every trainer writes (robot_app.learning.checkpoints)."""
        save_policy(Path(checkpoint_dir) / POLICY_CHECKPOINT, self.policy, self.deployed,
                    version=self.policy_version, steps=self.policy_version, task=self.config.task)


def train_sequential(config: SequentialConfig, *, task: Task | None = None,
                     on_iteration: Callable[[IterationStats], None] | None = None,
                     checkpoint_dir: Path | None = None,
                     should_stop: Callable[[], bool] = lambda: False,
                     arm: ArmSignals | None = None,
                     emit: Emit | None = None,
                     run_dir: Path | None = None) -> list[IterationStats]:
    """Run the sequential baseline; returns one IterationStats per iteration.

    checkpoint_dir: where to save policy.pt after every iteration (the format of the
    asynchronous policy worker, so `robot-app eval` reads either). should_stop: checked every
    control tick; the run ends at once (an unfinished episode is dropped). arm, emit: the
    operator's e-stop and the telemetry ("data", "model", "policy", "eval", "arm", "safety"
    records, as an asynchronous run has them; robot_app.control.operator for the arm). run_dir:
    the run folder, where the arm publishes its live state and reads the E-STOP flag (None: an
    arm outside any run folder, which no panel can attach to).
    """
    if task is None:  # a run folder's RUN/task.toml when it has one
        task = run_task(run_dir, config.task) if run_dir is not None else load_task(config.task)
    learner = SequentialLearner(config, task, arm, emit, run_dir,
                                checkpoint_dir=checkpoint_dir)
    history: list[IterationStats] = []
    try:
        for iteration in range(config.iterations):
            stats = learner.iterate(iteration, should_stop)
            if stats is None:
                break
            history.append(stats)
            if checkpoint_dir is not None:
                learner.save(checkpoint_dir)
            if on_iteration:
                on_iteration(stats)
            if stats.robot_time_s >= config.robot_time_budget_s:
                break
            if config.stop_on_success and stats.eval_passed:
                break
    finally:
        learner.close()
    return history
