"""The model-based learner on any gymnasium env: give it the env and a batched reward function.

    from robot_app.learning.gym_learner import GymConfig, learn
    history = learn("Reacher-v5", reacher_v5_reward, GymConfig(env_steps=5000))

The PR2 tasks are one case of this; here the same parts (dynamics ensemble with EMA early
stopping, MB-MPO / ME-TRPO / ME-PPO on imagined rollouts) run the sequential loop on an env
that is not ours: collect N episodes, fit the ensemble until every member early-stops, take G
policy steps, evaluate the deterministic policy. The learner never calls the env's own reward
inside imagination, so it needs

    reward_fn(obs (M, D), action (M, A), next_obs (M, D)) -> (M,)   torch tensors

that reproduces the env's reward from the transition (the env's action units: the policy's
normalised action times the bound of the action space). `check_reward_fn` compares it with the
env's reward on random transitions before any learning, so a wrong one fails at once, not as a
mysteriously bad learning curve. Built-in reward functions: REWARD_FUNCTIONS.

Needs a Box observation space and a Box action space symmetric about 0 (|low| = high), and a
time limit (max_episode_steps: the imagined horizon). Imagined rollouts always run the whole
horizon: an env that ends episodes early (Hopper falling over) would also need a termination
function, which this learner does not take.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from pydantic import Field

from robot_app.config import FrozenModel
from robot_app.errors import RobotAppError
from robot_app.learning.algorithms import Algorithm
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.checkpoints import POLICY_CHECKPOINT, load_policy, save_policy
from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.learning.improvers import make_improver
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.steps import (collect_episode, collection_params, deploy,
                                      evaluate_deterministic, fit_until_stopped, improve,
                                      sample_starts)

RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class GymEnvError(RobotAppError, ValueError):
    """The env or its reward function cannot be learned as given (the message says why)."""


def reacher_v5_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Gymnasium Reacher-v5's reward, from the transition.

    Reacher-v5 computes it after the step, with its default weights (reward_dist_weight = 1,
    reward_control_weight = 1): -|fingertip - target| (the xy plane: both bodies sit at
    z = 0.01, so the 3D distance is the planar one) - |a|^2. The observation's last two
    entries are fingertip - target (x, y) after the step; a is the torque command in [-1, 1]^2.
    """
    return -torch.linalg.vector_norm(next_obs[..., 8:10], dim=-1) - (action ** 2).sum(-1)


REWARD_FUNCTIONS: dict[str, RewardFn] = {"Reacher-v5": reacher_v5_reward}


def resolve_reward_fn(env_id: str, spec: str | None = None) -> RewardFn:
    """The reward function named `module:function` by spec, or the built-in one of env_id."""
    if spec is None:
        if env_id not in REWARD_FUNCTIONS:
            raise GymEnvError(
                f"no built-in reward function for {env_id!r} (built in: "
                f"{', '.join(REWARD_FUNCTIONS)}); give one with --reward module:function, a "
                "batched (obs, action, next_obs) -> reward of torch tensors")
        return REWARD_FUNCTIONS[env_id]
    module_name, _, name = spec.partition(":")
    if not module_name or not name:
        raise GymEnvError(f"--reward {spec!r}: write it as module:function, e.g. mypkg.rewards:reacher")
    try:
        fn = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as exc:
        raise GymEnvError(f"--reward {spec!r}: cannot import it ({exc})") from exc
    if not callable(fn):
        raise GymEnvError(f"--reward {spec!r} is not a function")
    return fn


class GymConfig(FrozenModel):
    """Counts and budgets of one run (the sequential loop; see the module docstring)."""

    algo: Algorithm = "mbmpo"  # a name of the improver registry (learning.improvers)
    env_steps: int = Field(5000, gt=0)  # stop once collection used this many env steps
    rollouts_per_iteration: int = Field(5, gt=0)  # N
    max_epochs: int = Field(50, gt=0)  # E per iteration; early stopping usually ends sooner
    policy_steps: int = Field(5, gt=0)  # G per iteration
    eval_episodes: int = Field(5, ge=0)  # deterministic episodes on a second env
    seed: int = 0  # policy, improver, resets and the ensemble (its dynamics.seed is replaced)
    buffer_capacity: int = Field(200_000, gt=0)
    # torch threads while learning (restored after): on a 2-core machine with anything else
    # busy, two OpenMP threads make the TRPO step tens of times slower than one.
    torch_threads: int = Field(1, gt=0)
    dynamics: DynamicsConfig = DynamicsConfig()


@dataclass
class GymIteration:
    iteration: int
    env_steps: int  # cumulative, collection only
    train_return: float  # mean undiscounted return of this iteration's episodes
    eval_return: float  # mean over the deterministic evaluation episodes (nan when none)
    model_val_loss: float
    model_epochs: int
    imagined_return: float
    wall_s: float


def action_bound(env: gym.Env) -> np.ndarray:
    """|a|max per action dimension; the policy's normalised action is scaled by it."""
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise GymEnvError(f"the action space must be a 1-D Box, got {space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise GymEnvError(f"the observation space must be a 1-D Box, got {env.observation_space}")
    high, low = np.asarray(space.high, np.float64), np.asarray(space.low, np.float64)
    if not (np.all(np.isfinite(high)) and np.allclose(-low, high) and np.all(high > 0)):
        raise GymEnvError(f"the action space must be bounded and symmetric about 0 "
                          f"(low = -high), got low={low}, high={high}; wrap the env to rescale it")
    return high


def check_reward_fn(env: gym.Env, reward_fn: RewardFn, steps: int = 200, seed: int = 0,
                    atol: float = 1e-4) -> float:
    """Compare reward_fn with the env's reward on `steps` random transitions; the largest
    absolute error, or GymEnvError naming the first mismatch."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    worst = 0.0
    for step in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        as_t = lambda x: torch.as_tensor(np.asarray(x, np.float64)[None])  # noqa: E731
        try:
            predicted = float(reward_fn(as_t(obs), as_t(action), as_t(next_obs)).reshape(-1)[0])
        except Exception as exc:  # the user's function: report it, with what it was given
            raise GymEnvError(f"the reward function failed on a batch of shape "
                              f"obs {tuple(np.shape(obs))}: {exc!r}") from exc
        error = abs(predicted - float(reward))
        if not error <= atol:  # also catches NaN
            raise GymEnvError(
                f"the reward function does not reproduce the env's reward: step {step}, env "
                f"{float(reward):.6g}, reward_fn {predicted:.6g}; it must compute the env's "
                "reward from (obs, action, next_obs)")
        worst = max(worst, error)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return worst


def learn(env_id: str, reward_fn: RewardFn, config: GymConfig = GymConfig(), *,
          out: Path | None = None,
          on_iteration: Callable[[GymIteration], None] | None = None) -> list[GymIteration]:
    """Learn env_id with the model-based learner; one GymIteration per iteration.

    out: a folder for policy.pt (after every iteration) and history.json.
    """
    try:
        env, eval_env = gym.make(env_id), gym.make(env_id)
    except gym.error.Error as exc:
        raise GymEnvError(f"cannot make gymnasium env {env_id!r}: {exc}") from exc
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _learn(env, eval_env, reward_fn, config, out, on_iteration)
    finally:
        torch.set_num_threads(threads)
        env.close()
        eval_env.close()


def _learn(env, eval_env, reward_fn, config, out, on_iteration) -> list[GymIteration]:
    """The sequential loop on env, composed of robot_app.learning.steps."""
    bound, horizon = _checked(env, reward_fn, config.seed)
    obs_dim, act_dim = env.observation_space.shape[0], bound.shape[0]
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    buffer = TransitionBuffer(config.buffer_capacity, obs_dim, act_dim, seed=config.seed)
    trainer = EnsembleTrainer(config.dynamics.model_copy(update={"seed": config.seed}),
                              obs_dim, act_dim)
    policy = GaussianMLPPolicy(obs_dim, act_dim)
    improver = make_improver(config.algo, horizon, seed=config.seed)
    starts: list[np.ndarray] = []
    history: list[GymIteration] = []
    env_steps, iteration = 0, 0

    def start_batch() -> torch.Tensor:
        return sample_starts(starts, rng)

    while env_steps < config.env_steps:
        began = time.monotonic()
        episodes = []
        for _ in range(config.rollouts_per_iteration):
            params = None
            if iteration > 0:  # an adapting improver collects with one member's adaptation
                _, params = collection_params(improver, policy, trainer.model, start_batch(),
                                              reward_fn, bound, rng)
            episode = collect_episode(env, lambda o, p=params: policy.act(o, params=p),
                                      int(rng.integers(2**31)), action_scale=bound)
            buffer.add(episode.obs, episode.actions, episode.next_obs)
            starts.append(episode.obs[0])
            env_steps += episode.steps
            episodes.append(episode)
        if iteration == 0:  # fixed once: a moving normaliser would shift the trust region
            seen = buffer.all_arrays()[0]
            policy.set_obs_normalizer(seen.mean(0), seen.std(0) + 1e-3)
        losses, epochs = fit_until_stopped(trainer, buffer, config.max_epochs)
        stats = improve(improver, policy, trainer.model, start_batch, reward_fn, bound,
                        steps=config.policy_steps)[-1]
        # MB-MPO acts with theta adapted to the whole ensemble, as on the PR2
        deployed = deploy(improver, policy, trainer.model, start_batch(), reward_fn, bound)
        seeds = [int(rng.integers(2**31)) for _ in range(config.eval_episodes)]
        evaluation = [e.episode_return for e in
                      evaluate_deterministic(eval_env, policy, deployed, seeds, action_scale=bound)]
        history.append(GymIteration(
            iteration=iteration, env_steps=env_steps,
            train_return=float(np.mean([e.episode_return for e in episodes])),
            eval_return=float(np.mean(evaluation)) if evaluation else float("nan"),
            model_val_loss=float(np.nanmean(losses)), model_epochs=epochs,
            imagined_return=float(stats.get("imagined_return", float("nan"))),
            wall_s=time.monotonic() - began))
        if out is not None:
            _save(Path(out), policy, deployed, history, config, env.spec.id)
        if on_iteration:
            on_iteration(history[-1])
        iteration += 1
    return history


def _checked(env, reward_fn: RewardFn, seed: int) -> tuple[np.ndarray, int]:
    """(the action bound, the imagined horizon) of env, after checking reward_fn against the
    env's own reward on a fresh copy of it; GymEnvError otherwise."""
    bound = action_bound(env)
    probe = gym.make(env.spec.id)
    try:
        check_reward_fn(probe, reward_fn, seed=seed)
    finally:
        probe.close()
    horizon = env.spec.max_episode_steps
    if not horizon:
        raise GymEnvError(f"{env.spec.id} has no time limit (max_episode_steps): imagination "
                          "needs a horizon")
    return bound, horizon


def _save(out: Path, policy: GaussianMLPPolicy, deployed: np.ndarray,
          history: list[GymIteration], config: GymConfig, env_id: str) -> None:
    from robot_app.runs import write_json

    out.mkdir(parents=True, exist_ok=True)
    save_policy(out / POLICY_CHECKPOINT, policy, deployed, version=len(history),
                steps=len(history) * config.policy_steps, task=env_id)
    write_json(out / "history.json", {"env": env_id, "config": config.model_dump(mode="json"),
                                      "iterations": [asdict(h) for h in history]})


def evaluate_saved(out: Path, episodes: int = 20, seed: int = 1000) -> list[float]:
    """Returns of `episodes` deterministic episodes of the policy saved in `out` by learn
    (its deployed parameters), on fresh envs seeded seed, seed + 1, ..."""
    policy, info = load_policy(Path(out) / POLICY_CHECKPOINT)
    env = gym.make(str(info["task"]))
    try:
        bound = action_bound(env)
        played = evaluate_deterministic(env, policy, None, range(seed, seed + episodes),
                                        action_scale=bound)
        return [e.episode_return for e in played]
    finally:
        env.close()


def check_env_id(env_id: str) -> str:
    """env_id, or a clear error for an env gymnasium does not know, listing its versions."""
    if env_id in gym.registry:
        return env_id
    base = env_id.split("-")[0].lower()
    near = sorted(name for name in gym.registry if name.split("-")[0].lower() == base)
    raise GymEnvError(f"unknown gymnasium env {env_id!r}"
                      + (f"; did you mean {', '.join(near)}?" if near else
                         "; `python -c \"import gymnasium; gymnasium.pprint_registry()\"` lists them"))
