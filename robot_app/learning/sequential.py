"""The sequential trainer (the seed paper's baseline): collect -> fit -> improve, in order.

    for iteration in range(iterations):
        collect N rollouts on the backend through the control loop and the safety layer
        fit the dynamics ensemble for up to E epochs (EMA early stopping ends it sooner)
        G policy-improvement steps (MB-MPO, ME-TRPO or ME-PPO) on imagined rollouts

Robot time (env steps x control period, resets included) is the budget that matters; the
asynchronous runtime runs the same three steps in parallel workers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import Field

from robot_app.config import FrozenModel
from robot_app.control.operator import ArmSignals, ArmWatch
from robot_app.env import PR2Env
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.runs import save_checkpoint
from robot_app.tasks import Task, load_task
from robot_app.types import OBS_DIM

ALGORITHMS = ("mbmpo", "metrpo", "meppo")


class SequentialConfig(FrozenModel):
    """Counts per iteration, and the stop criteria."""

    task: str = "reach"
    algo: str = Field("mbmpo", pattern="^(mbmpo|metrpo|meppo)$")
    iterations: int = Field(20, gt=0)  # at most this many collect/fit/improve rounds
    rollouts_per_iteration: int = Field(5, gt=0)  # N
    max_epochs: int = Field(50, gt=0)  # E, per iteration (early stopping usually ends sooner)
    policy_steps: int = Field(5, gt=0)  # G, per iteration
    robot_time_budget_s: float = Field(600.0, gt=0)  # stop when collection used this much
    stop_on_success: bool = True  # stop once the evaluation meets the success rate
    success_rate: float = Field(0.8, gt=0, le=1)
    eval_episodes: int = Field(5, ge=0)  # deterministic episodes after each iteration
    seed: int = 0
    device: str = "cpu"
    buffer_capacity: int = Field(100_000, gt=0)
    pacing: str = Field("fast", pattern="^(fast|realtime)$")  # of the training arm (MuJoCo)
    time_scale: float = Field(1.0, gt=0)  # robot seconds per wall second when realtime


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
    eval_robot_time_s: float = 0.0  # cumulative, not part of robot_time_s
    collection_wall_s: float = 0.0  # cumulative wall time spent collecting (s)


def make_improver(algo: str, horizon: int):
    """The policy-improvement step of `algo`, imagining `horizon` steps (the task's)."""
    from robot_app.learning import improvers

    if algo == "mbmpo":
        return improvers.MBMPO(improvers.MBMPOConfig(horizon=horizon))
    if algo == "metrpo":
        return improvers.METRPO(improvers.METRPOConfig(horizon=horizon))
    if algo == "meppo":
        return improvers.MEPPO(improvers.MEPPOConfig(horizon=horizon))
    raise ValueError(f"unknown algorithm {algo!r}: use one of {ALGORITHMS}")


def fit_until_stopped(trainer: EnsembleTrainer, buffer: TransitionBuffer,
                      max_epochs: int) -> tuple[np.ndarray, int]:
    """Fit on everything in buffer one epoch at a time until every member has early-stopped
    (at most max_epochs); (the last per-member validation losses, the epochs run)."""
    trainer.notify_new_data(buffer)
    losses, epochs = np.full(trainer.config.ensemble_size, np.nan), 0
    for epochs in range(1, max_epochs + 1):
        losses = trainer.fit_one_epoch()
        if trainer.all_stopped:
            break
    return losses, epochs


def collect_rollout(env: PR2Env, act: Callable[[np.ndarray], np.ndarray], seed: int,
                    should_stop: Callable[[], bool] | None = None) -> dict | None:
    """One episode through the control loop; actions are normalised (torque = a * limits).

    should_stop: checked every step; when it turns true the episode is abandoned and None is
    returned (the arm holds zero torque once the env's loop stops).
    """
    scale = env.task.torque_limits
    obs, info = env.reset(seed=seed)
    reset_time = info["reset_robot_time_s"]
    observations, actions, next_observations, rewards = [], [], [], []
    safety_events = safety_zeroed = 0
    done = False
    while not done:
        if should_stop is not None and should_stop():
            env.loop.stop()
            return None
        a = np.clip(act(obs.astype(np.float64)), -1.0, 1.0)
        next_obs, reward, terminated, truncated, info = env.step(a * scale)
        safety_events += bool(info["safety"]["stages"])  # a stage changed the command
        safety_zeroed += bool(info["safety"]["zero_reason"])  # zero torque (fault, e-stop, ...)
        observations.append(obs)
        actions.append(a)
        next_observations.append(next_obs)
        rewards.append(reward)
        obs, done = next_obs, terminated or truncated
    return {"obs": np.asarray(observations, np.float32), "actions": np.asarray(actions, np.float32),
            "next_obs": np.asarray(next_observations, np.float32),
            "rewards": np.asarray(rewards, np.float32), "return": float(np.sum(rewards)), "final_distance": info["distance"],
            "success": info["is_success"], "reset_robot_time_s": reset_time,
            "safety_events": safety_events,
            "safety_zeroed": safety_zeroed}


def train_sequential(config: SequentialConfig, *, task: Task | None = None,
                     on_iteration: Callable[[IterationStats], None] | None = None,
                     checkpoint_dir: Path | None = None,
                     should_stop: Callable[[], bool] = lambda: False,
                     arm: ArmSignals | None = None,
                     emit: Callable[[str, dict], None] | None = None) -> list[IterationStats]:
    """Run the sequential baseline; returns one IterationStats per iteration.

    checkpoint_dir: where to save policy.pt after every iteration (the format of the
    asynchronous policy worker, so `robot-app eval` reads either). should_stop: checked every
    control tick; the run ends at once (an unfinished episode is dropped). arm, emit: the
    operator's e-stop and the live telemetry ("arm", "data" and "safety" records), as a data
    worker has them (robot_app.control.operator).
    """
    emit = emit or (lambda stream, record: None)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    task = task or load_task(config.task)
    env = PR2Env(task, pacing=config.pacing, time_scale=config.time_scale)
    # Evaluation runs on its own simulated arm, as fast as it can: it measures the policy and
    # costs neither the training arm's robot time nor its wall time.
    eval_env = PR2Env(task, pacing="fast") if config.eval_episodes else None
    scale = task.torque_limits
    horizon = task.control.horizon_steps
    buffer = TransitionBuffer(config.buffer_capacity, seed=config.seed)
    trainer = EnsembleTrainer(DynamicsConfig(seed=config.seed, device=config.device))
    policy = GaussianMLPPolicy(OBS_DIM, 7)
    improver = make_improver(config.algo, horizon)
    history: list[IterationStats] = []
    start_states: list[np.ndarray] = []
    robot_time, env_steps, eval_time, collection_wall = 0.0, 0, 0.0, 0.0
    watch = ArmWatch(env, arm, emit)
    try:
        for iteration in range(config.iterations):
            started = time.monotonic()
            # 1. Collect N rollouts through the control loop and the safety layer. MB-MPO
            #    collects with the adapted policy of one member per rollout, chosen uniformly.
            rollouts = []
            collect_started = time.monotonic()
            for _ in range(config.rollouts_per_iteration):
                params = None
                if config.algo == "mbmpo" and iteration > 0:
                    member = int(rng.integers(trainer.config.ensemble_size))
                    params = improver.adapted_params(policy, trainer.model, member,
                                                     _start_batch(start_states, rng),
                                                     env.reward_fn, scale)
                if watch.hold_while_estopped(should_stop):
                    return history

                def act(obs, p=params):
                    watch.tick()
                    return policy.act(obs, params=p)

                wall_start = time.time()
                rollout = collect_rollout(env, act, seed=int(rng.integers(2**31)),
                                          should_stop=should_stop)
                if rollout is None:
                    return history
                buffer.add(rollout["obs"], rollout["actions"], rollout["next_obs"])
                start_states.append(rollout["obs"][0])
                rollouts.append(rollout)
                robot_time += (len(rollout["obs"]) * task.control_period_s
                               + rollout["reset_robot_time_s"])
                env_steps += len(rollout["obs"])
                emit("data", {"worker": 0, "seq": env_steps, "steps": len(rollout["obs"]),
                              "robot_time_s": robot_time, "episode_robot_time_s":
                              len(rollout["obs"]) * task.control_period_s
                              + rollout["reset_robot_time_s"],
                              "return": rollout["return"],
                              "final_distance_m": rollout["final_distance"],
                              "success": int(rollout["success"]), "policy_version": iteration,
                              "member": -1, "wall_s": time.time() - wall_start,
                              "wall_end": time.time(), "staleness": 0, "overruns": 0,
                              "safety_events": rollout["safety_events"],
                              "safety_zeroed": rollout["safety_zeroed"]})
            collection_wall += time.monotonic() - collect_started
            if iteration == 0:  # fixed once: a moving normaliser would shift the trust region
                obs = buffer.all_arrays()[0]
                policy.set_obs_normalizer(obs.mean(0), obs.std(0) + 1e-3)
            # 2. Fit the ensemble one epoch at a time until every member has early-stopped.
            losses, epochs = fit_until_stopped(trainer, buffer, config.max_epochs)
            # 3. G policy steps on imagined rollouts from real start states.
            stats: dict = {}
            for _ in range(config.policy_steps):
                stats = improver.step(policy, trainer.model, _start_batch(start_states, rng),
                                      env.reward_fn, scale)
            # 4. Evaluate the deterministic policy (reported apart from the training robot
            #    time): for MB-MPO the meta-policy adapted to the whole ensemble, which is what
            #    it is trained to act with (MBMPO.deployed_params), as the async evaluator does.
            deployed = improver.acting_params(policy, trainer.model,
                                              _start_batch(start_states, rng), env.reward_fn,
                                              scale)
            evaluation = [collect_rollout(eval_env,
                                          lambda obs: policy.act(obs, deterministic=True,
                                                                 params=deployed),
                                          seed=int(rng.integers(2**31)))
                          for _ in range(config.eval_episodes)]
            eval_time += sum(len(r["obs"]) for r in evaluation) * task.control_period_s
            history.append(IterationStats(
                iteration=iteration, robot_time_s=robot_time, env_steps=env_steps,
                mean_return=float(np.mean([r["return"] for r in rollouts])),
                final_distance_m=float(np.median([r["final_distance"] for r in rollouts])),
                success_rate=float(np.mean([r["success"] for r in rollouts])),
                model_val_loss=float(np.nanmean(losses)), model_epochs=epochs,
                policy_stats={k: float(v) for k, v in stats.items()},
                wall_s=time.monotonic() - started,
                eval_success_rate=(float(np.mean([r["success"] for r in evaluation]))
                                   if evaluation else float("nan")),
                eval_final_distance_m=(float(np.median([r["final_distance"] for r in evaluation]))
                                       if evaluation else float("nan")),
                eval_robot_time_s=eval_time, collection_wall_s=collection_wall))
            if checkpoint_dir is not None:
                theta = policy.get_flat_params()
                save_checkpoint(Path(checkpoint_dir) / "policy.pt", {
                    "theta": torch.as_tensor(theta), "hparams": policy.hparams,
                    "deployed_theta": torch.as_tensor(
                        theta if deployed is None else policy.flat_params_with(deployed)),
                    "version": iteration + 1, "steps": (iteration + 1) * config.policy_steps,
                    "task": config.task})
            last = history[-1]
            emit("model", {"version": iteration + 1, "epoch": trainer.epochs,
                           "val_loss": last.model_val_loss, "transitions": buffer.total_added,
                           "trajectories": len(start_states), "pulled": len(rollouts),
                           "members_stopped": int(trainer.stopped.sum()), "step_s": 0.0})
            emit("policy", {"version": iteration + 1, "model_version": iteration + 1,
                            "staleness": 0, "step_s": 0.0, **last.policy_stats})
            if evaluation:
                emit("eval", {"policy_version": iteration + 1, "robot_time_s": robot_time,
                              "trajectories": len(start_states), "env_steps": env_steps,
                              "success_rate": last.eval_success_rate,
                              "final_distance_m": last.eval_final_distance_m,
                              "return": float(np.mean([r["return"] for r in evaluation]))})
            if on_iteration:
                on_iteration(last)
            if robot_time >= config.robot_time_budget_s:
                break
            if config.stop_on_success and history[-1].eval_success_rate >= config.success_rate:
                break
    finally:
        env.close()
        if eval_env is not None:
            eval_env.close()
    return history


def _start_batch(start_states: list[np.ndarray], rng: np.random.Generator,
                 size: int = 64) -> torch.Tensor:
    """Imagined rollouts start from real initial states (the task's reset distribution)."""
    rows = rng.integers(len(start_states), size=size)
    return torch.as_tensor(np.asarray(start_states)[rows], dtype=torch.float32)
