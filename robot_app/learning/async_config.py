"""The asynchronous run's configuration, and what the runtime hands every worker.

    config = AsyncConfig(task="reach", algo="mbmpo", total_trajectories=100)
    ctx = WorkerContext(run_dir, should_stop, emit, resume=False, arm=None)
    servers = Servers(data=..., model=..., policy=..., restart=None)  # learning.servers

robot_app.learning.workers re-exports all of it (its workers take them).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from robot_app.config import FrozenModel
from robot_app.control.operator import ArmSignals
from robot_app.learning.algorithms import Algorithm
from robot_app.learning.telemetry import PASS_MARGIN
from robot_app.learning.dynamics import DynamicsConfig
from robot_app.learning.improvers import check_trust_region
from robot_app.learning.normaliser import ObsNormalizer
from robot_app.learning.servers import DataServer, ParamServer
from robot_app.tasks import Task, load_task


class AsyncConfig(FrozenModel):
    """Everything an asynchronous run needs; saved as the run folder's config.json."""

    task: str = "reach"  # a name in tasks/ or a path
    algo: Algorithm = "mbmpo"  # a name of the improver registry (learning.improvers)
    backend: Literal["mujoco", "can"] = "mujoco"
    calibration: str | None = None  # for the CAN backend (a name in calibration/ or a path)
    pacing: Literal["realtime", "fast"] = "realtime"  # MuJoCo; the CAN backend is always paced
    time_scale: float = Field(1.0, gt=0)  # robot seconds per wall second when realtime
    # A trajectory cap only when asked for (the seed paper's stop criterion); by default the
    # robot-time budget is the limit, so a resume with a larger budget extends the run.
    total_trajectories: int | None = Field(None, gt=0)
    robot_time_budget_s: float = Field(600.0, gt=0)  # or this much training robot time
    data_workers: int = Field(1, gt=0)  # arms (or simulators) collecting at once
    stop_on_success: bool = True  # stop once an evaluation reaches success_rate
    # The criterion: an evaluation of eval_episodes deterministic episodes (fresh reset seeds
    # training never uses) passes when at least success_rate of them end below the task's
    # threshold less pass_margin of it (telemetry.pass_distance: a guard band, so the policy
    # delivered at the first pass is clear of the threshold it is measured against on fresh
    # episodes). 20 x 90 %: a skill that works half the time cannot pass by luck.
    success_rate: float = Field(0.9, gt=0, le=1)
    pass_margin: float = Field(PASS_MARGIN, ge=0, lt=1)
    # A passing evaluation counts only once a second, fresh set of eval_episodes of the same
    # parameters passes too (telemetry.confirm_evaluation: the stop picks the luckiest of many
    # evaluations; the second set is not picked).
    confirm_pass: bool = True
    eval_episodes: int = Field(20, ge=0)  # per evaluation, on a simulated arm; 0: none
    # The confirmation set's size (None: as many as eval_episodes). It runs only after a first
    # set passed, so a larger one costs little CPU, and it is the unbiased estimate: 19 of 20
    # then 47 of 50 passes a policy that truly does 88 % half as often as 19 + 19 of 20, and
    # one at 96 % more often (telemetry.confirm_evaluation; docs/results.md 0.12).
    confirm_episodes: int | None = Field(None, ge=20)
    # What is deployed (evaluated, delivered, checkpointed as deployed_theta): the latest policy
    # step's adaptation (None), or the Polyak average of those over the policy steps with this
    # time constant, in steps (payloads.polyak_average). The data workers explore with the
    # latest adaptations either way. An option for the insertion tasks' swing between versions
    # (docs/results.md 0.12, 0.13); not the default until it is measured to help.
    deploy_average_steps: int | None = Field(None, ge=2)
    # Evaluation-driven restarts: when an evaluation's success rate falls at least this far
    # below the best evaluation's (a fraction, 0.3: 30 points), and that best was at least
    # telemetry.RESTART_MIN_BEST, the evaluator sends the policy worker back to the best
    # version's parameters (checkpoints/best.pt's), and the next policy step starts from them.
    # None: no restarts (the seed paper's; best.pt only picks what is delivered). Why: on
    # shape matching runs had a policy inserting in 80-90 % of 20 episodes and lost it within
    # 10-20 policy steps, down to 0-15 % (docs/results.md 0.17); an option until measured.
    restart_drop: float | None = Field(None, gt=0, le=1)
    # How the arm gets to each episode's start (MuJoCo; the CAN arm always moves): "physical", a
    # move (control.pd.JointMove) through the control loop and the safety layer, its robot
    # time counted as a real arm pays it; "teleport" sets the state (0 s), for plumbing and quick
    # experiments only, never for reported robot time.
    reset: Literal["physical", "teleport"] = "physical"
    # The training arm's reset noise (rad, uniform per joint around the task's start; the CAN
    # arm's and MuJoCo's alike). None: the task file's training_noise_rad, else its noise_rad;
    # the launcher resolves it so config.json records what the run trained on. Every
    # evaluation arm keeps the task's noise_rad, so the criterion does not move.
    training_noise_rad: float | None = Field(None, ge=0.0, le=0.5)
    eval_interval_s: float = Field(5.0, gt=0)  # wall seconds between evaluations, at least
    seed: int = 0
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    torch_threads: int = Field(1, gt=0)  # per worker: three workers and the loop share 2 cores
    start_states: int = Field(256, gt=0)  # real start states published with each model
    # The share of those start states (and so of MB-MPO's imagined rollouts, of its adaptation
    # and of the deployed policy's) drawn from the states the arm visited after an episode's
    # first step, every trajectory and then every step equally likely; the rest are episodes'
    # first states. 0: imagination starts from the reset distribution only (the seed paper's).
    # Why another share: on lego the members' closed loop is 5-13 mm off the arm's after the
    # approach, before any contact (docs/results.md 0.15), so rollouts from the reset state
    # reach the seat already wrong; from a real state near the seat they start right.
    visited_start_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    buffer_capacity: int = Field(100_000, gt=0)
    checkpoint_interval_s: float = Field(10.0, gt=0)
    # The policy worker takes at most this many steps per trajectory the latest model was
    # trained on (None: as many as the CPU allows, the seed paper's; on lego on 2 cores 2.4-3.1).
    # At 1 on lego's seeds 0-5, 5 passed (the uncapped shipped settings: 4), seed 4 still not,
    # and the swing between versions stayed (docs/results.md 0.16): an option.
    policy_steps_per_trajectory: float | None = Field(None, gt=0)
    # Trust region (mean KL per policy step) of MB-MPO and ME-TRPO; None: the improver's
    # default (MB-MPO 0.03, ME-TRPO 0.01).
    policy_max_kl: float | None = Field(None, gt=0)
    # The seed paper's ablations of the framework (its sections 5.2 and 5.3); the defaults are
    # the fully asynchronous framework.
    # "in_order" (the paper's "partially asynchronous" mode): the model worker fits to early
    # stopping (at most model_max_epochs epochs) on the data it has, publishes that one model
    # and waits while the policy worker takes policy_steps_per_model steps on it; then it fits
    # again on everything collected meanwhile. Model and policy learning take turns; data
    # collection still runs beside them. Defaults: the sequential mode's E and G.
    learning_order: Literal["interleaved", "in_order"] = "interleaved"
    model_max_epochs: int = Field(50, gt=0)  # in_order: E, per fit
    policy_steps_per_model: int = Field(5, gt=0)  # in_order: G, per published model
    # The data worker takes a new policy at most once per this many trajectories (1: before
    # every trajectory; 5, the sequential mode's N: the paper's batch collection, section 5.3).
    collection_batch: int = Field(1, gt=0)
    # What the policy's observation normaliser is fitted to, once (learning.normaliser):
    # the first trajectory and the start-to-target path, or the first trajectory alone.
    obs_normalizer: ObsNormalizer = "first_data"
    dynamics: DynamicsConfig = DynamicsConfig()  # its seed follows `seed` unless given

    @model_validator(mode="before")
    @classmethod
    def _ensemble_seed_follows_the_run_seed(cls, data):
        """Seeds differ in the ensemble's initial weights and shuffles too, not only in the
        policy and the resets: without this every seed trained the same ensemble."""
        if not isinstance(data, dict):
            return data
        seed, dynamics = data.get("seed", 0), data.get("dynamics")
        if dynamics is None:
            return {**data, "dynamics": {"seed": seed}}
        if isinstance(dynamics, dict) and "seed" not in dynamics:
            return {**data, "dynamics": {**dynamics, "seed": seed}}
        if isinstance(dynamics, DynamicsConfig) and "seed" not in dynamics.model_fields_set:
            return {**data, "dynamics": dynamics.model_copy(update={"seed": seed})}
        return data

    @model_validator(mode="after")
    def _options_fit_algo_and_order(self):
        check_trust_region(self.algo, self.policy_max_kl)
        if self.learning_order == "in_order" and self.policy_steps_per_trajectory is not None:
            # The cap would hold the policy below its G steps on a model, while the model
            # worker waits for those G steps before it fits the data the cap waits for.
            raise ValueError("policy_steps_per_trajectory caps the interleaved mode; in_order "
                             "takes policy_steps_per_model steps per model instead (leave the "
                             "cap unset)")
        if self.restart_drop is not None and self.eval_episodes == 0:
            raise ValueError("restart_drop restarts from the best evaluated policy, and "
                             "eval_episodes = 0 evaluates none: give eval_episodes or leave "
                             "restart_drop unset")
        return self

    def load_task(self) -> Task:
        """The task named by self.task (tasks/NAME.toml or a path) as it is now; a run's
        workers read its saved copy instead (robot_app.runs.run_task)."""
        return load_task(self.task)


@dataclass
class WorkerContext:
    """What the runtime gives every worker besides the servers."""

    run_dir: Path
    should_stop: Callable[[], bool]
    emit: Callable[[str, dict], None]  # (stream, record): telemetry, one CSV per stream
    resume: bool = False
    arm: ArmSignals | None = None  # data workers only


@dataclass
class Servers:
    data: DataServer
    model: ParamServer
    policy: ParamServer
    # the evaluator -> policy worker channel of AsyncConfig.restart_drop (payloads.
    # RestartPayload); None when the run makes no restarts
    restart: ParamServer | None = None


def training_noise(config, task: Task) -> float:
    """The training arm's reset noise (rad) of an AsyncConfig or SequentialConfig: its
    training_noise_rad, else the task file's (initial.training_noise: training_noise_rad, else
    noise_rad)."""
    if config.training_noise_rad is None:
        return task.initial.training_noise
    return float(config.training_noise_rad)


def checkpoint_due(last: float, config: AsyncConfig) -> bool:
    """Has checkpoint_interval_s passed since `last` (time.monotonic())?"""
    return time.monotonic() - last >= config.checkpoint_interval_s
