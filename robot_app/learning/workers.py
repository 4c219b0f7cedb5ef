"""The asynchronous workers (Zhang et al. 2019, "Asynchronous Methods for Model-Based RL").

Each worker loops pull -> step -> push and never waits for another worker's step:

    DataWorker    pull the latest policy     -> one real trajectory (safety layer, control loop)
                                             -> push it to the data server
    ModelWorker   pull every new trajectory  -> one epoch of the ensemble (EMA early stopping)
                                             -> push the ensemble (and the start states it saw)
    PolicyWorker  pull the latest ensemble   -> one MB-MPO / ME-TRPO / ME-PPO step, imagined
                                             -> push the policy (and, for MB-MPO, every
                                                member's adapted policy)
    EvalWorker    pull the latest policy     -> deterministic episodes on a simulated arm
                  (optional; it measures the policy for the learning curves and the success
                  stop, and never touches the training arm)

Workers hold no reference to one another: only the servers of robot_app.learning.servers, a
`should_stop()` callable and an `emit(stream, record)` telemetry sink, which the runtime
(local processes or Ray actors) provides. Each one saves its own checkpoint in the run folder.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from robot_app import rewards
from robot_app.config import FrozenModel
from robot_app.control.operator import ArmSignals, ArmWatch  # noqa: F401 (ArmSignals: re-export)
from robot_app.kinematics import task_reward
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import DynamicsConfig, DynamicsEnsemble, EnsembleTrainer
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.sequential import collect_rollout, make_improver
from robot_app.learning.servers import (DataServer, Params, ParamServer, Trajectory,
                                        TrajectoryJournal)
from robot_app.runs import load_checkpoint, save_checkpoint
from robot_app.tasks import Task, load_task
from robot_app.types import N_JOINTS, OBS_DIM


class AsyncConfig(FrozenModel):
    """Everything an asynchronous run needs; saved as the run folder's config.json."""

    task: str = "reach"  # a name in tasks/ or a path
    algo: Literal["mbmpo", "metrpo", "meppo"] = "mbmpo"
    backend: Literal["mujoco", "can"] = "mujoco"
    calibration: str | None = None  # for the CAN backend (a name in calibration/ or a path)
    pacing: Literal["realtime", "fast"] = "realtime"  # MuJoCo; the CAN backend is always paced
    time_scale: float = Field(1.0, gt=0)  # robot seconds per wall second when realtime
    total_trajectories: int = Field(100, gt=0)  # the seed paper's stop criterion
    robot_time_budget_s: float = Field(600.0, gt=0)  # or this much training robot time
    data_workers: int = Field(1, gt=0)  # arms (or simulators) collecting at once
    stop_on_success: bool = True  # stop once an evaluation reaches success_rate
    success_rate: float = Field(0.8, gt=0, le=1)
    eval_episodes: int = Field(5, ge=0)  # per evaluation, on a simulated arm; 0: none
    eval_interval_s: float = Field(5.0, gt=0)  # wall seconds between evaluations, at least
    seed: int = 0
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    torch_threads: int = Field(1, gt=0)  # per worker: three workers and the loop share 2 cores
    start_states: int = Field(256, gt=0)  # real start states published with each model
    buffer_capacity: int = Field(100_000, gt=0)
    checkpoint_interval_s: float = Field(10.0, gt=0)
    # The policy worker takes at most this many steps per trajectory the latest model was
    # trained on (None: as many as the CPU allows, the seed paper's). Not measured yet:
    # docs/results.md, "Tuning".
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
        if self.policy_max_kl is not None and self.algo == "meppo":
            raise ValueError("policy_max_kl is the trust region of mbmpo and metrpo; meppo has "
                             "none (leave it unset)")
        if self.learning_order == "in_order" and self.policy_steps_per_trajectory is not None:
            # The cap would hold the policy below its G steps on a model, while the model
            # worker waits for those G steps before it fits the data the cap waits for.
            raise ValueError("policy_steps_per_trajectory caps the interleaved mode; in_order "
                             "takes policy_steps_per_model steps per model instead (leave the "
                             "cap unset)")
        return self

    def load_task(self) -> Task:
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


# --- payload layouts (fixed per config, so servers can hold them in fixed memory) --------------


def _ensemble(config: AsyncConfig) -> DynamicsEnsemble:
    d = config.dynamics
    return DynamicsEnsemble(d.ensemble_size, d.hidden_sizes, d.activation)


def model_payload_template(config: AsyncConfig) -> Params:
    params = _ensemble(config).export_params()
    params["start_obs"] = np.zeros((config.start_states, OBS_DIM), np.float32)
    params["obs_mean"] = np.zeros(OBS_DIM, np.float64)
    params["obs_std"] = np.ones(OBS_DIM, np.float64)
    params["transitions"] = np.zeros(1, np.int64)
    return params


def policy_payload_template(config: AsyncConfig) -> Params:
    size = GaussianMLPPolicy(OBS_DIM, N_JOINTS).num_flat_params
    # model_steps: policy steps taken on the model of model_version (in_order waits on it)
    params = {"theta": np.zeros(size, np.float64), "model_version": np.zeros(1, np.int64),
              "model_steps": np.zeros(1, np.int64)}
    if config.algo == "mbmpo":
        params["adapted"] = np.zeros((config.dynamics.ensemble_size, size), np.float64)
    return params


def deployed_theta(payload: Params) -> np.ndarray:
    """The flat parameters to act with outside training (evaluation, replay): for MB-MPO the
    mean of the published adapted parameters (robot_app.learning.improvers.MBMPO.deployed_params),
    for ME-TRPO and ME-PPO the policy itself. The data workers act with one member's adaptation."""
    return payload["adapted"].mean(0) if "adapted" in payload else payload["theta"]


def _checkpoint_due(last: float, config: AsyncConfig) -> bool:
    return time.monotonic() - last >= config.checkpoint_interval_s


# --- data -------------------------------------------------------------------------------------


class DataWorker:
    """Owns one arm (a backend behind the control loop and the safety layer)."""

    def __init__(self, config: AsyncConfig, index: int, servers: Servers, ctx: WorkerContext):
        self.config, self.index, self.servers, self.ctx = config, index, servers, ctx
        n = config.data_workers  # this arm's share of the budgets
        self.quota = config.total_trajectories // n + (index < config.total_trajectories % n)
        self.time_quota_s = config.robot_time_budget_s / n

    def run(self) -> None:
        config, task = self.config, self.config.load_task()
        journal = TrajectoryJournal(self.ctx.run_dir / "data")
        seq = journal.next_seq(self.index)
        mine = [t for t in journal.load_all() if t.worker == self.index] if seq else []
        robot_time = sum(t.robot_time_s for t in mine)
        rng = np.random.default_rng([config.seed, self.index, seq])
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        adapted = [GaussianMLPPolicy(OBS_DIM, N_JOINTS) for _ in range(config.dynamics.ensemble_size)]
        version, has_adapted = 0, False
        with_this_policy = config.collection_batch  # trajectories collected with `version`
        with self._env(task) as env:
            watch = ArmWatch(env, self.ctx.arm, self.ctx.emit, self.index)
            while (not self.ctx.should_stop() and seq < self.quota
                   and robot_time < self.time_quota_s):
                got = (self.servers.policy.pull(newer_than=version)  # pull
                       if with_this_policy >= config.collection_batch else None)
                if got is not None:
                    version, payload = got
                    with_this_policy = 0
                    policy.set_flat_params(payload["theta"])
                    has_adapted = "adapted" in payload and version > 0
                    for k, member_policy in enumerate(adapted if has_adapted else ()):
                        member_policy.set_flat_params(payload["adapted"][k])
                member = int(rng.integers(len(adapted))) if has_adapted else -1
                actor = adapted[member] if member >= 0 else policy
                if watch.hold_while_estopped(self.ctx.should_stop):
                    break  # stopped while e-stopped

                def act(obs, actor=actor):
                    watch.tick()  # every tick: the operator's e-stop, the arm's state
                    return actor.act(obs)

                started, overruns_before = time.time(), env.loop.rate.stats.overruns
                rollout = collect_rollout(env, act, seed=int(rng.integers(2**31)),
                                          should_stop=self.ctx.should_stop)  # step
                if rollout is None:
                    break  # stopped mid-episode: a partial episode is not pushed
                steps = len(rollout["obs"])
                trajectory = Trajectory(
                    rollout["obs"], rollout["actions"], rollout["next_obs"], rollout["rewards"],
                    float(rollout["final_distance"]), bool(rollout["success"]),
                    steps * task.control_period_s + rollout["reset_robot_time_s"], version,
                    member, self.index, seq,
                    started, time.time())
                self.servers.data.push(trajectory)  # push
                seq, with_this_policy = seq + 1, with_this_policy + 1
                robot_time += trajectory.robot_time_s
                overruns = env.loop.rate.stats.overruns - overruns_before
                self.ctx.emit("data", {
                    "worker": self.index, "seq": trajectory.seq, "steps": steps,
                    "robot_time_s": robot_time, "episode_robot_time_s": trajectory.robot_time_s,
                    "return": trajectory.episode_return,
                    "final_distance_m": trajectory.final_distance_m,
                    "success": int(trajectory.success), "policy_version": version,
                    "member": member, "wall_s": trajectory.wall_end - started,
                    "wall_end": trajectory.wall_end,
                    "staleness": self.servers.policy.version - version,
                    "overruns": overruns, "safety_events": rollout["safety_events"],
                    "safety_zeroed": rollout["safety_zeroed"]})

    @contextlib.contextmanager
    def _env(self, task: Task):
        from robot_app.env import PR2Env

        config = self.config
        if config.backend == "mujoco":
            env = PR2Env(task, pacing=config.pacing, time_scale=config.time_scale)
            try:
                yield env
            finally:
                env.close()
            return
        from robot_app.calibration import load_calibration

        calibration = load_calibration(config.calibration or "sim")
        if calibration.bus.interface == "virtual":
            # The virtual bus does not cross processes: the simulated drives (HIL) run here.
            from robot_app.hal.can.simulated import simulated_can_arm

            with simulated_can_arm(task, calibration, mode="realtime") as arm:
                env = PR2Env(task, backend=arm.backend, reset_mode="physical",
                             calibration=calibration)
                yield env
            return
        env = PR2Env(task, backend="can", reset_mode="physical", calibration=calibration)
        try:
            yield env
        finally:
            env.close()


# --- model ------------------------------------------------------------------------------------


class ModelWorker:
    """Trains the dynamics ensemble one epoch per step on everything collected so far."""

    IDLE_WAIT_S = 0.2  # blocks on the data queue this long when there is nothing to train
    TURN_WAIT_S = 0.05  # in_order: polls the policy server this often while it is its turn

    def __init__(self, config: AsyncConfig, servers: Servers, ctx: WorkerContext) -> None:
        self.config, self.servers, self.ctx = config, servers, ctx
        self.checkpoint = ctx.run_dir / "checkpoints" / "model.pt"
        self._last_pulled = 0  # trajectories the last pull took (telemetry)
        # in_order: the last policy version read, and its (model_version, model_steps)
        self._policy_seen, self._policy_at = 0, (-1, 0)

    def run(self) -> None:
        config = self.config
        self.trainer = EnsembleTrainer(config.dynamics.model_copy(update={"device": config.device}))
        self.buffer = TransitionBuffer(config.buffer_capacity, seed=config.seed)
        self.starts: list[np.ndarray] = []
        self.rng = np.random.default_rng([config.seed, 1000])
        self.version, self.obs_stats = 0, None
        # (worker, seq): a resumed run reads the journal and the queue, which can both hold a
        # trajectory pushed just after the start
        self.seen: set[tuple[int, int]] = set()
        ready = False
        if self.ctx.resume:
            for trajectory in TrajectoryJournal(self.ctx.run_dir / "data").load_all():
                self._add(trajectory)
            if self.checkpoint.exists():
                state = load_checkpoint(self.checkpoint)
                self.trainer.load_state_dict(state["trainer"])
                self.version = int(state["version"])
                self.obs_stats = tuple(state["obs_stats"].numpy())
            ready = self._refresh()
        if config.learning_order == "in_order":
            self._learn_in_order()
        else:
            self._learn_interleaved(ready)
        self._drain()
        trainer = self.trainer
        self.ctx.emit("model", {
            "version": self.version, "epoch": trainer.epochs,
            "val_loss": float(np.mean(trainer.last_losses)),
            "members_stopped": int(trainer.stopped.sum()), "transitions": self.buffer.total_added,
            "trajectories": len(self.starts), "pulled": 0, "step_s": 0.0})
        if self.obs_stats is not None:
            self._save()

    def _learn_interleaved(self, ready: bool) -> None:
        """The asynchronous framework: one epoch per step, each one published, new data taken
        in between epochs."""
        trainer, last_checkpoint = self.trainer, time.monotonic()
        while not self.ctx.should_stop():
            training = ready and not trainer.all_stopped
            if self._pull(wait_s=0.0 if training else self.IDLE_WAIT_S):  # pull
                ready = self._refresh()
            if not ready or trainer.all_stopped:
                continue  # idle: nothing to learn until new data arrives
            self._epoch(publish=True)  # step, push
            if _checkpoint_due(last_checkpoint, self.config):
                self._save()
                last_checkpoint = time.monotonic()

    def _learn_in_order(self) -> None:
        """The paper's partially asynchronous mode: fit to early stopping on the data there is,
        publish once, wait for the policy worker's policy_steps_per_model steps on it."""
        config, trainer = self.config, self.trainer
        fitted_on = -1  # transitions the last fit had (buffer.total_added)
        while not self.ctx.should_stop():
            self._pull(wait_s=0.0)
            if self.buffer.total_added == fitted_on or not self._refresh():
                self._pull(wait_s=self.IDLE_WAIT_S)  # no new data since the last fit: wait
                continue
            fitted_on = self.buffer.total_added
            for _ in range(config.model_max_epochs):  # data arriving meanwhile waits its turn
                self._epoch(publish=False)
                self._pull(wait_s=0.0)
                if trainer.all_stopped or self.ctx.should_stop():
                    break
            if self.ctx.should_stop():
                break
            self._publish()
            self._save()
            while not self.ctx.should_stop() and not self._policy_done_with(self.version):
                self._pull(wait_s=self.TURN_WAIT_S)  # the policy's turn; data still comes in

    def _policy_done_with(self, version: int) -> bool:
        """Has the policy worker taken its G steps on model `version`? (copies the policy's
        payload only when a newer one is there)"""
        got = self.servers.policy.pull(newer_than=self._policy_seen)
        if got is not None:
            self._policy_seen, payload = got
            self._policy_at = (int(payload["model_version"][0]), int(payload["model_steps"][0]))
        model_version, steps = self._policy_at
        return model_version == version and steps >= self.config.policy_steps_per_model

    def _epoch(self, *, publish: bool) -> None:
        began = time.monotonic()
        losses = self.trainer.fit_one_epoch()
        if self.obs_stats is None:  # the policy's normaliser, fixed from the first data
            obs = self.buffer.all_arrays()[0]
            self.obs_stats = (obs.mean(0).astype(np.float64), obs.std(0).astype(np.float64) + 1e-3)
        if publish:
            self._publish()
        self.ctx.emit("model", {
            "version": self.version, "epoch": self.trainer.epochs,
            "val_loss": float(np.mean(losses)),
            "members_stopped": int(self.trainer.stopped.sum()),
            "transitions": self.buffer.total_added, "trajectories": len(self.starts),
            "pulled": self._last_pulled, "step_s": time.monotonic() - began})

    def _publish(self) -> None:
        self.version += 1
        self.servers.model.push(self.version, self._payload())  # push

    def _pull(self, wait_s: float) -> int:
        """Every new trajectory into the buffer; how many there were."""
        new = [t for t in self.servers.data.pull_all(wait_s=wait_s) if self._add(t)]
        self._last_pulled = len(new)
        return len(new)

    def _add(self, trajectory: Trajectory) -> bool:
        if (trajectory.worker, trajectory.seq) in self.seen:
            return False
        self.seen.add((trajectory.worker, trajectory.seq))
        self.buffer.add(trajectory.obs, trajectory.actions, trajectory.next_obs)
        self.starts.append(trajectory.obs[0])
        return True

    def _drain(self) -> None:
        """Take what the data workers pushed before the stop, so that every collected
        transition reaches the model side (and is counted) even when nothing trains on it."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            counts = self.servers.data.counts()
            if counts.pulled >= counts.pushed:
                break
            self._pull(wait_s=0.1)
        counts = self.servers.data.counts()
        if counts.pulled < counts.pushed:
            # A data worker that exits right after its last push may take that trajectory out
            # of the queue with it (its feeder thread is not waited for); the journal has it.
            for trajectory in TrajectoryJournal(self.ctx.run_dir / "data").load_all():
                self._add(trajectory)

    def _refresh(self) -> bool:
        """Give the trainer the new data; False until both splits hold a transition."""
        buffer = self.buffer
        if len(buffer) == 0 or buffer.n_validation == 0 or buffer.n_validation == len(buffer):
            return False
        self.trainer.notify_new_data(buffer)
        return True

    def _payload(self) -> Params:
        params = self.trainer.export_params()
        rows = self.rng.integers(len(self.starts), size=self.config.start_states)
        params["start_obs"] = np.asarray(self.starts, np.float32)[rows]
        params["obs_mean"], params["obs_std"] = self.obs_stats
        params["transitions"] = np.array([self.buffer.total_added], np.int64)
        return params

    def _save(self) -> None:
        save_checkpoint(self.checkpoint, {
            "trainer": self.trainer.state_dict(), "version": self.version,
            "obs_stats": torch.as_tensor(np.stack(self.obs_stats))})


# --- policy -----------------------------------------------------------------------------------


class PolicyWorker:
    """Improves the policy on rollouts imagined under the latest ensemble."""

    IDLE_WAIT_S = 0.05  # polls for the first model this often

    def __init__(self, config: AsyncConfig, servers: Servers, ctx: WorkerContext) -> None:
        self.config, self.servers, self.ctx = config, servers, ctx
        self.checkpoint = ctx.run_dir / "checkpoints" / "policy.pt"

    def run(self) -> None:
        config, task = self.config, self.config.load_task()
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        ensemble = _ensemble(config).eval().requires_grad_(False)
        improver = make_improver(config.algo, task.control.horizon_steps)
        update: dict = {"seed": config.seed}
        if config.policy_max_kl is not None:  # mbmpo or metrpo (the config validator)
            update["max_kl"] = config.policy_max_kl
        improver.config = improver.config.model_copy(update=update)
        scale = task.torque_limits

        reward_task = task_reward(task)  # targets (m, base frame) and weights, computed once

        def reward_fn(obs, action, next_obs):
            return rewards.reward(obs, action, next_obs, reward_task)

        version, model_version, steps, normalised, start_obs = 0, 0, 0, False, None
        model_steps = 0  # steps taken on the model of model_version
        deployed = None  # what evaluation and replay act with (deployed_theta); None: theta
        model_trajectories = 0.0  # trajectories' worth of transitions the model has seen
        if self.ctx.resume and self.checkpoint.exists():
            state = load_checkpoint(self.checkpoint)
            policy.set_flat_params(state["theta"].numpy())
            version, steps, normalised = int(state["version"]), int(state["steps"]), True
            if "deployed_theta" in state:
                deployed = state["deployed_theta"].numpy()
            self.servers.policy.push(version, self._payload(policy, None, 0))
        last_checkpoint = time.monotonic()
        while not self.ctx.should_stop():
            got = self.servers.model.pull(newer_than=model_version)  # pull
            if got is not None:
                model_version, payload, model_steps = got[0], got[1], 0
                ensemble.import_params({k: v for k, v in payload.items()
                                        if k not in ("start_obs", "obs_mean", "obs_std",
                                                     "transitions")})
                start_obs = torch.as_tensor(payload["start_obs"])
                model_trajectories = float(payload["transitions"][0]) / task.control.horizon_steps
                if not normalised:  # fixed once: a moving normaliser shifts the trust region
                    policy.set_obs_normalizer(payload["obs_mean"], payload["obs_std"])
                    normalised = True
            cap = config.policy_steps_per_trajectory
            if (start_obs is None or (cap is not None and steps >= cap * model_trajectories)
                    or (config.learning_order == "in_order"
                        and model_steps >= config.policy_steps_per_model)):
                # no model yet, ahead of the data, or (in_order) the model worker's turn: wait
                time.sleep(self.IDLE_WAIT_S)
                continue
            began = time.monotonic()
            stats = improver.step(policy, ensemble, start_obs, reward_fn, scale)  # step
            # Also when a stop came during the step (about 0.1 s more): the last checkpoint's
            # deployed_theta must be this theta's adaptation, not theta itself.
            adapted = (improver.adapted_params_all(policy, ensemble, start_obs, reward_fn, scale)
                       if config.algo == "mbmpo" else None)
            version, steps, model_steps = version + 1, steps + 1, model_steps + 1
            payload = self._payload(policy, adapted, model_version, model_steps)
            self.servers.policy.push(version, payload)
            deployed = deployed_theta(payload)
            self.ctx.emit("policy", {
                "version": version, "model_version": model_version,
                "staleness": self.servers.model.version - model_version,
                "step_s": time.monotonic() - began, **{k: float(v) for k, v in stats.items()}})
            if _checkpoint_due(last_checkpoint, config):
                self._save(policy, version, steps, deployed)
                last_checkpoint = time.monotonic()
        if normalised:
            self._save(policy, version, steps, deployed)

    def _payload(self, policy: GaussianMLPPolicy, adapted, model_version: int,
                 model_steps: int = 0) -> Params:
        theta = policy.get_flat_params()
        payload = {"theta": theta, "model_version": np.array([model_version], np.int64),
                   "model_steps": np.array([model_steps], np.int64)}
        if self.config.algo == "mbmpo":
            payload["adapted"] = (np.stack([policy.flat_params_with(adapted[k])
                                            for k in sorted(adapted)])
                                  if adapted else np.tile(theta, (self.config.dynamics.ensemble_size, 1)))
        return payload

    def _save(self, policy: GaussianMLPPolicy, version: int, steps: int,
              deployed: np.ndarray | None) -> None:
        theta = policy.get_flat_params()
        save_checkpoint(self.checkpoint, {
            "theta": torch.as_tensor(theta),  # what a resume trains on
            "deployed_theta": torch.as_tensor(theta if deployed is None else deployed),
            "hparams": policy.hparams, "version": version, "steps": steps,
            "task": self.config.task})


# --- evaluation -------------------------------------------------------------------------------


class EvalWorker:
    """Runs the deterministic policy on its own simulated arm (fast pacing) whenever a new
    version appears, at most every eval_interval_s; its robot time is not the run's."""

    def __init__(self, config: AsyncConfig, servers: Servers, ctx: WorkerContext) -> None:
        self.config, self.servers, self.ctx = config, servers, ctx

    def run(self) -> None:
        from robot_app.env import PR2Env

        config, task = self.config, self.config.load_task()
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        rng = np.random.default_rng([config.seed, 2000])
        version, last = 0, -np.inf
        env = PR2Env(task, pacing="fast")
        try:
            while not self.ctx.should_stop():
                if time.monotonic() - last < config.eval_interval_s:
                    time.sleep(0.05)
                    continue
                counts = self.servers.data.counts()  # the training robot time this policy had
                got = self.servers.policy.pull(newer_than=version)
                if got is None:
                    time.sleep(0.05)
                    continue
                last = time.monotonic()
                version, payload = got
                policy.set_flat_params(deployed_theta(payload))
                episodes = []
                for _ in range(config.eval_episodes):
                    episode = collect_rollout(env, lambda o: policy.act(o, deterministic=True),
                                              seed=int(rng.integers(2**31)),
                                              should_stop=self.ctx.should_stop)
                    if episode is None:
                        return
                    episodes.append(episode)
                success = float(np.mean([e["success"] for e in episodes]))
                self.ctx.emit("eval", {
                    "policy_version": version, "robot_time_s": counts.robot_time_s,
                    "trajectories": counts.pushed, "env_steps": counts.transitions_pushed,
                    "success_rate": success,
                    "final_distance_m": float(np.median([e["final_distance"] for e in episodes])),
                    "return": float(np.mean([e["return"] for e in episodes]))})
        finally:
            env.close()
