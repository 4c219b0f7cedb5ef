"""The asynchronous workers (Zhang et al. 2019, "Asynchronous Methods for Model-Based RL").

Each worker loops pull -> step -> push and never waits for another worker's step:

    DataWorker    pull the latest policy     -> one real trajectory (safety layer, control loop)
                                             -> push it to the data server
    ModelWorker   pull every new trajectory  -> one epoch of the ensemble (EMA early stopping)
                                             -> push the ensemble (and the start states it saw)
    PolicyWorker  pull the latest ensemble   -> one MB-MPO / ME-TRPO / ME-PPO step, imagined
                                             -> push the policy (and, for an adapting improver,
                                                every member's adapted policy)
    EvalWorker    pull the latest policy     -> deterministic episodes on a simulated arm
                  (optional, robot_app.learning.eval_worker; it measures the policy for the
                  learning curves and the success stop, and never touches the training arm)

The steps are robot_app.learning.steps, the ones the sequential trainer runs in order; payloads
are the named views of robot_app.learning.payloads, telemetry the records of
robot_app.learning.telemetry. Workers hold no reference to one another: only the servers of
robot_app.learning.servers, a `should_stop()` callable and an `emit(stream, record)` telemetry
sink, which the runtime (local processes or Ray actors) provides. Each one saves its own
checkpoint in the run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time

import numpy as np
import torch

from robot_app import rewards
from robot_app.control.operator import ArmSignals, ArmWatch  # noqa: F401 (ArmSignals: re-export)
from robot_app.kinematics import ArmKinematics, target_points, task_reward
from robot_app.learning.async_config import (AsyncConfig, Servers, WorkerContext,  # noqa: F401
                                             checkpoint_due, training_noise)
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.checkpoints import POLICY_CHECKPOINT, load_policy, save_policy
from robot_app.learning.delivery import SUCCESS_CHECKPOINT
from robot_app.learning.dynamics import EnsembleTrainer
from robot_app.learning.eval_worker import EvalWorker  # noqa: F401 (re-export)
from robot_app.learning.fixture import imagination_model
from robot_app.learning.improvers import make_improver
from robot_app.learning.normaliser import policy_obs_stats
from robot_app.learning.payloads import (ModelPayload, PolicyPayload,  # noqa: F401 (re-exports)
                                         RestartPayload, deployed_theta, ensemble_of,
                                         model_payload_template, policy_payload_template,
                                         polyak_average)
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.run_checks import quarantined
from robot_app.learning.servers import Params, Trajectory, TrajectoryJournal
from robot_app.learning.steps import (StartStates, collect_episode, fit_until_stopped, improve,
                                      member_params)
from robot_app.learning.telemetry import DataRecord, ModelRecord, PolicyRecord
from robot_app.runs import load_checkpoint, run_task, save_checkpoint
from robot_app.tasks import Task
from robot_app.types import N_JOINTS, OBS_DIM

def restart_point(run_dir) -> dict | None:
    """Where a resumed run's policy goes on from: the parameters of checkpoints/success.pt when
    an evaluation passed (the delivered policy: what came after the pass may be worse), else
    policy.pt's; the version and step counters always from policy.pt (versions only increase).
    None when there is no policy checkpoint yet."""
    folder = run_dir / "checkpoints"
    if not (folder / POLICY_CHECKPOINT).exists():
        return None
    _, last = load_policy(folder / POLICY_CHECKPOINT)
    if (folder / SUCCESS_CHECKPOINT).exists():
        _, passed = load_policy(folder / SUCCESS_CHECKPOINT)
        return {**last, "theta": passed["theta"], "deployed_theta": passed["deployed_theta"]}
    return last


# --- data -------------------------------------------------------------------------------------


class DataWorker:
    """Owns one arm (a backend behind the control loop and the safety layer)."""

    def __init__(self, config: AsyncConfig, index: int, servers: Servers, ctx: WorkerContext):
        self.config, self.index, self.servers, self.ctx = config, index, servers, ctx
        n = config.data_workers  # this arm's share of the budgets
        cap = config.total_trajectories
        self.quota = math.inf if cap is None else cap // n + (index < cap % n)
        self.time_quota_s = config.robot_time_budget_s / n

    def run(self) -> None:
        config, task = self.config, run_task(self.ctx.run_dir, self.config.task)
        journal = TrajectoryJournal(self.ctx.run_dir / "data")
        seq = journal.next_seq(self.index)
        mine = [t for t in journal.load_all() if t.worker == self.index] if seq else []
        robot_time = sum(t.robot_time_s for t in mine)
        rng = np.random.default_rng([config.seed, self.index, seq])
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        adapted = [GaussianMLPPolicy(OBS_DIM, N_JOINTS) for _ in range(config.dynamics.ensemble_size)]
        version, has_adapted = self._restored(policy), False
        with_this_policy = config.collection_batch  # trajectories collected with `version`
        with self._env(task) as env:
            watch = ArmWatch.in_run(env.loop, target_points(task), self.ctx.run_dir,
                                    index=self.index, emit=self.ctx.emit, arm=self.ctx.arm,
                                    should_stop=self.ctx.should_stop)
            while (not self.ctx.should_stop() and seq < self.quota
                   and robot_time < self.time_quota_s):
                got = (self.servers.policy.pull(newer_than=version)  # pull
                       if with_this_policy >= config.collection_batch else None)
                if got is not None:
                    version, payload = got[0], PolicyPayload.from_params(got[1])
                    with_this_policy = 0
                    policy.set_flat_params(payload.theta)
                    has_adapted = payload.adapted is not None and version > 0
                    for k, member_policy in enumerate(adapted if has_adapted else ()):
                        member_policy.set_flat_params(payload.adapted[k])
                member = int(rng.integers(len(adapted))) if has_adapted else -1
                actor = adapted[member] if member >= 0 else policy
                if watch.hold_while_estopped(self.ctx.should_stop):
                    break  # stopped while e-stopped

                def act(obs, actor=actor):
                    watch.tick()  # every tick: the operator's e-stop, the arm's state
                    return actor.act(obs)

                episode = collect_episode(env, act, seed=int(rng.integers(2**31)),
                                          should_stop=self.ctx.should_stop)  # step
                if episode is None:
                    break  # stopped mid-episode: a partial episode is not pushed
                trajectory = Trajectory(
                    obs=episode.obs, actions=episode.actions, next_obs=episode.next_obs,
                    rewards=episode.rewards, final_distance_m=episode.final_distance_m,
                    success=episode.success,
                    robot_time_s=episode.robot_time_s(task.control_period_s),
                    policy_version=version, member=member, worker=self.index, seq=seq,
                    wall_start=episode.wall_start, wall_end=episode.wall_end)
                self.servers.data.push(trajectory)  # push
                seq, with_this_policy = seq + 1, with_this_policy + 1
                robot_time += trajectory.robot_time_s
                # staleness: policy versions published since this one (none yet after a resume)
                self.ctx.emit(*DataRecord.of(
                    episode, worker=self.index, seq=trajectory.seq, robot_time_s=robot_time,
                    episode_robot_time_s=trajectory.robot_time_s, policy_version=version,
                    member=member, staleness=max(self.servers.policy.version - version, 0)).item())
            # which share ended this arm (the supervisor names the limit from it)
            self.ctx.emit("_done", {"worker": self.index, "trajectories": seq,
                                    "quota": None if self.quota == math.inf else self.quota,
                                    "robot_time_s": robot_time,
                                    "time_quota_s": self.time_quota_s})

    def _restored(self, policy: GaussianMLPPolicy) -> int:
        """On a resume, the policy the policy worker goes on from (restart_point), so that the
        first trajectory is collected with it rather than with the initial policy; its version
        (0: nothing restored)."""
        if not self.ctx.resume:
            return 0
        restart = restart_point(self.ctx.run_dir)
        if restart is None:
            return 0
        policy.set_flat_params(restart["theta"])
        return restart["version"]

    @contextlib.contextmanager
    def _env(self, task: Task):
        from robot_app.env import make_arm

        config = self.config
        if config.backend == "mujoco":
            options = {"pacing": config.pacing, "time_scale": config.time_scale,
                       "reset_mode": config.reset}
        else:  # the CAN arm runs in real time; a virtual bus ("sim") runs the simulated drives
            options = {"calibration": config.calibration or "sim"}
        # The training arm: it resets with the run's training noise (the task file's
        # training_noise_rad or --training-noise-rad); every evaluation arm keeps noise_rad.
        options["reset_noise_rad"] = training_noise(config, task)
        with make_arm(config.backend, task, **options) as env:  # the HAL registry's arm
            start_log = getattr(env.backend, "start_log", None)  # the CAN backend's flight log
            if start_log is not None:  # one file per session: a resume never overwrites one
                stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
                start_log(self.ctx.run_dir / "can" / f"arm-{self.index}-{stamp}.blf")
            yield env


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
        # the start and the target, for the policy's normaliser
        self.task = run_task(self.ctx.run_dir, config.task)
        self.trainer = EnsembleTrainer(config.dynamics.model_copy(update={"device": config.device}),
                                       kinematics=ArmKinematics.from_task(self.task))
        self.buffer = TransitionBuffer(config.buffer_capacity, seed=config.seed)
        self.starts = StartStates(config.visited_start_fraction,
                                  np.random.default_rng([config.seed, 1000]))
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
        self._record(float(np.mean(self.trainer.last_losses)), pulled=0, step_s=0.0)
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
            began = time.monotonic()
            losses = trainer.fit_one_epoch()  # step
            self._epoch_done(losses, time.monotonic() - began, publish=True)  # push
            if checkpoint_due(last_checkpoint, self.config):
                self._save()
                last_checkpoint = time.monotonic()

    def _learn_in_order(self) -> None:
        """The paper's partially asynchronous mode: fit to early stopping on the data there is,
        publish once, wait for the policy worker's policy_steps_per_model steps on it."""
        fitted_on = -1  # transitions the last fit had (buffer.total_added)

        def after_epoch(losses: np.ndarray, step_s: float) -> bool:
            self._epoch_done(losses, step_s, publish=False)
            self._pull(wait_s=0.0)  # data arriving meanwhile waits its turn
            return self.ctx.should_stop()

        while not self.ctx.should_stop():
            self._pull(wait_s=0.0)
            if self.buffer.total_added == fitted_on or not self._ready():
                self._pull(wait_s=self.IDLE_WAIT_S)  # no new data since the last fit: wait
                continue
            fitted_on = self.buffer.total_added
            fit_until_stopped(self.trainer, self.buffer, self.config.model_max_epochs,
                              after_epoch=after_epoch)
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
            self._policy_seen, payload = got[0], PolicyPayload.from_params(got[1])
            self._policy_at = (payload.model_version, payload.model_steps)
        model_version, steps = self._policy_at
        return model_version == version and steps >= self.config.policy_steps_per_model

    def _epoch_done(self, losses: np.ndarray, step_s: float, *, publish: bool) -> None:
        if self.obs_stats is None:  # the policy's normaliser, fixed from the first data
            self.obs_stats = policy_obs_stats(self.buffer.all_arrays()[0], self.task,
                                              self.config.obs_normalizer)
        if publish:
            self._publish()
        self._record(float(np.mean(losses)), pulled=self._last_pulled, step_s=step_s)

    def _record(self, val_loss: float, *, pulled: int, step_s: float) -> None:
        trainer = self.trainer
        self.ctx.emit(*ModelRecord(
            version=self.version, epoch=trainer.epochs, val_loss=val_loss,
            members_stopped=int(trainer.stopped.sum()), transitions=self.buffer.total_added,
            trajectories=len(self.starts), pulled=pulled, step_s=step_s).item())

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
        if quarantined(self.ctx, trajectory):  # a NaN, a wrong shape: set aside, not a crash
            return False
        self.buffer.add(trajectory.obs, trajectory.actions, trajectory.next_obs)
        self.starts.add(trajectory.obs)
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

    def _ready(self) -> bool:
        """Both splits of the buffer hold a transition (the trainer can fit)."""
        buffer = self.buffer
        return len(buffer) > 0 and 0 < buffer.n_validation < len(buffer)

    def _refresh(self) -> bool:
        """Give the trainer the new data; False until both splits hold a transition."""
        if not self._ready():
            return False
        self.trainer.notify_new_data(self.buffer)
        return True

    def _payload(self) -> Params:
        mean, std = self.obs_stats
        return ModelPayload(
            ensemble=self.trainer.export_params(),
            start_obs=self.starts.sample(self.config.start_states),
            obs_mean=mean, obs_std=std, transitions=self.buffer.total_added).to_params()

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
        self.checkpoint = ctx.run_dir / "checkpoints" / POLICY_CHECKPOINT

    def run(self) -> None:
        config, task = self.config, run_task(self.ctx.run_dir, self.config.task)
        self.policy = policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        self.ensemble = ensemble = ensemble_of(config).eval().requires_grad_(False)
        # What the policy imagines with: the ensemble, gated by the fixture when the task file
        # asks (learning.fixture); new weights still go into `ensemble`.
        self.imagined = imagined = imagination_model(task, ensemble)
        max_kl = {} if config.policy_max_kl is None else {"max_kl": config.policy_max_kl}
        improver = make_improver(config.algo, task.control.horizon_steps, seed=config.seed,
                                 **max_kl)
        scale, reward_task = task.torque_limits, task_reward(task)  # targets, weights: once

        def reward_fn(obs, action, next_obs):
            return rewards.reward(obs, action, next_obs, reward_task)

        self.version = self.steps = 0
        self.restarts = 0  # the evaluator's restarts taken (the restart server's version)
        self.deployed: np.ndarray | None = None  # the checkpoint's deployed_theta; None: theta
        self.normalised = self._restore()
        model_version, model_steps, start_obs = 0, 0, None  # model_steps: steps on that model
        model_trajectories = 0.0  # trajectories' worth of transitions the model has seen
        last_checkpoint = time.monotonic()
        while not self.ctx.should_stop():
            got = self.servers.model.pull(newer_than=model_version)  # pull
            if got is not None:
                model_version, model_steps = got[0], 0
                payload = ModelPayload.from_params(got[1])
                start_obs = self._take(payload, ensemble)
                model_trajectories = payload.transitions / task.control.horizon_steps
            if self.servers.restart is not None:
                self._take_restart()
            if self._waits(start_obs, model_trajectories, model_steps):
                time.sleep(self.IDLE_WAIT_S)
                continue
            began = time.monotonic()
            stats = improve(improver, policy, imagined, start_obs, reward_fn, scale)[0]  # step
            # Also when a stop came during the step (about 0.1 s more): the last checkpoint's
            # deployed_theta must be this theta's adaptation, not theta itself.
            adapted = (member_params(policy, improver.adapted_params_all(
                policy, imagined, start_obs, reward_fn, scale)) if improver.adapts else None)
            self.version, self.steps = self.version + 1, self.steps + 1
            model_steps += 1
            payload = PolicyPayload(theta=policy.get_flat_params(), model_version=model_version,
                                    model_steps=model_steps, adapted=adapted,
                                    restarts=self.restarts)
            if config.deploy_average_steps is not None:  # what is deployed: the average
                payload = dataclasses.replace(payload, averaged=polyak_average(
                    self.deployed, payload.latest, config.deploy_average_steps))
            self.servers.policy.push(self.version, payload.to_params())  # push
            self.deployed = payload.deployed  # what the evaluator measures
            self.ctx.emit(*PolicyRecord(
                version=self.version, model_version=model_version,
                staleness=self.servers.model.version - model_version,
                step_s=time.monotonic() - began, stats=stats).item())
            if checkpoint_due(last_checkpoint, config):
                self._save()
                last_checkpoint = time.monotonic()
        if self.normalised:
            self._save()

    def _restore(self) -> bool:
        """On a resume, the saved policy and its counters (the data workers restore it too, so
        nothing is pushed until the next step); whether the policy holds a normaliser."""
        restart = restart_point(self.ctx.run_dir) if self.ctx.resume else None
        if restart is None:
            return False
        self.policy.set_flat_params(restart["theta"])
        self.version, self.steps = restart["version"], restart["steps"]
        self.deployed = restart["deployed_theta"]
        return True

    def _take_restart(self) -> None:
        """The evaluator's newest restart, if there is one (AsyncConfig.restart_drop): the next
        policy step starts from the best evaluated version's parameters, and a Polyak average
        goes on from what that version deployed. The observation normaliser stays: it is fixed
        once per run, so the best version was trained with it too."""
        got = self.servers.restart.pull(newer_than=self.restarts)
        if got is None:
            return
        self.restarts, restart = got[0], RestartPayload.from_params(got[1])
        self.policy.set_flat_params(restart.theta)
        if self.config.deploy_average_steps is not None:
            self.deployed = np.array(restart.deployed, np.float64)

    def _take(self, payload: ModelPayload, ensemble) -> torch.Tensor:
        """A new model: its weights into `ensemble`, the normaliser once; its start states."""
        ensemble.import_params(payload.ensemble)
        if not self.normalised:  # fixed once: a moving normaliser shifts the trust region
            self.policy.set_obs_normalizer(payload.obs_mean, payload.obs_std)
            self.normalised = True
        return torch.as_tensor(payload.start_obs)

    def _waits(self, start_obs, model_trajectories: float, model_steps: int) -> bool:
        """No model yet, ahead of the data (policy_steps_per_trajectory), or (in_order) the
        model worker's turn."""
        config, cap = self.config, self.config.policy_steps_per_trajectory
        return (start_obs is None or (cap is not None and self.steps >= cap * model_trajectories)
                or (config.learning_order == "in_order"
                    and model_steps >= config.policy_steps_per_model))

    def _save(self) -> None:
        save_policy(self.checkpoint, self.policy, self.deployed, version=self.version,
                    steps=self.steps, task=self.config.task)
