"""The steps of model-based learning, written once.

    episode = collect_episode(env, act, seed)                  # one real episode -> Episode
    member, params = collection_params(improver, policy, model, starts, reward_fn, scale, rng)
    starts = sample_starts(start_states, rng, size)           # real start states for imagination
    losses, epochs = fit_until_stopped(trainer, buffer, E)     # the ensemble, to early stopping
    stats = improve(improver, policy, model, starts, reward_fn, scale, steps=G)
    flat = deploy(improver, policy, model, starts, reward_fn, scale)   # what acts outside training
    episodes = evaluate_deterministic(env, policy, flat, seeds)

The sequential trainer (robot_app.learning.sequential), the gymnasium learner
(robot_app.learning.gym_learner) and the asynchronous workers (robot_app.learning.workers,
eval_worker) differ only in *when* they call these, never in what they do.

Conventions: actions are normalised (torque or the env's action unit = clip(a, -1, 1) * scale);
observations (..., D) float32 as the env returns them; an env is a PR2Env (robot_app.env: control
loop, safety layer, robot time) or any gymnasium env with a 1-D Box action space, whose missing
PR2 fields (distance, safety, reset time) read as NaN or 0.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from robot_app.errors import RunStopped
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import EnsembleTrainer
from robot_app.learning.policy import GaussianMLPPolicy, Params

Act = Callable[[np.ndarray], np.ndarray]  # obs (D,) float64 -> normalised action (A,)
START_BATCH = 64  # real start states drawn per improver call by the sequential learners


@dataclass(frozen=True, kw_only=True)
class Episode:
    """One real episode. obs, next_obs (T, D) float32; actions (T, A) float32, normalised and
    clipped to [-1, 1]; rewards (T,) float32.

    final_distance_m: the env's last `distance` (m; NaN for an env without one). success: its
    last `is_success`. reset_robot_time_s: robot time the reset took (s; 0 for a teleport);
    reset_outcome: how it ended (robot_app.control.reset_move: "reached", "stalled", ...; ""
    from an env that does not say).
    safety_events: steps on which a safety stage changed the command; safety_zeroed: steps sent
    as zero torque (fault, e-stop). overruns: control-loop overruns during the episode.
    wall_start, wall_end: time.time() at the reset and after the last step (s). reset_seed:
    the seed env.reset was given (None: not known), so an evaluation can be replayed exactly.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    rewards: np.ndarray
    final_distance_m: float
    success: bool
    reset_robot_time_s: float = 0.0
    reset_outcome: str = ""
    safety_events: int = 0
    safety_zeroed: int = 0
    overruns: int = 0
    wall_start: float = float("nan")
    wall_end: float = float("nan")
    reset_seed: int | None = None

    @property
    def steps(self) -> int:
        return int(self.obs.shape[0])

    @property
    def episode_return(self) -> float:
        """The undiscounted return (sum of the rewards, in float64)."""
        return float(np.sum(self.rewards, dtype=np.float64))

    def robot_time_s(self, control_period_s: float) -> float:
        """Robot time the episode took: steps x control period plus the reset (s)."""
        return self.steps * control_period_s + self.reset_robot_time_s

    def as_dict(self) -> dict:
        """The dict of the former collect_rollout (keys obs, actions, next_obs, rewards, return,
        final_distance, success, reset_robot_time_s, safety_events, safety_zeroed)."""
        return {"obs": self.obs, "actions": self.actions, "next_obs": self.next_obs,
                "rewards": self.rewards, "return": self.episode_return,
                "final_distance": self.final_distance_m, "success": self.success,
                "reset_robot_time_s": self.reset_robot_time_s,
                "safety_events": self.safety_events, "safety_zeroed": self.safety_zeroed}


def collect_episode(env, act: Act, seed: int, *, action_scale: np.ndarray | None = None,
                    should_stop: Callable[[], bool] | None = None) -> Episode | None:
    """One episode from env.reset(seed=seed) to its end; the env gets clip(act(obs)) * scale.

    action_scale: per action dimension (default: a PR2Env's task torque limits, N·m).
    should_stop: checked every step; when it turns true the episode is abandoned and None is
    returned (a PR2Env's loop is stopped, so the arm holds zero torque).
    """
    scale = env.task.torque_limits if action_scale is None else np.asarray(action_scale)
    loop = getattr(env, "loop", None)  # a PR2Env's control loop (overruns, stop)
    overruns_before = loop.rate.stats.overruns if loop is not None else 0
    wall_start = time.time()
    try:
        obs, info = env.reset(seed=seed)  # a physical reset: the loop's guards run every tick
    except RunStopped:
        return None  # stopped during the reset move (the arm was left at zero torque)
    reset_time = float(info.get("reset_robot_time_s", 0.0))
    reset_outcome = str(info.get("reset_outcome", ""))
    rows: tuple[list, list, list, list] = ([], [], [], [])
    safety_events = safety_zeroed = 0
    done = False
    while not done:
        if should_stop is not None and should_stop():
            if loop is not None:
                loop.stop()
            return None
        a = np.clip(act(np.asarray(obs, np.float64)), -1.0, 1.0)
        try:
            next_obs, reward, terminated, truncated, info = env.step(a * scale)
        except RunStopped:
            return None
        safety = info.get("safety") or {}
        safety_events += bool(safety.get("stages"))  # a stage changed the command
        safety_zeroed += bool(safety.get("zero_reason"))  # zero torque (fault, e-stop, ...)
        for column, value in zip(rows, (obs, a, next_obs, reward)):
            column.append(value)
        obs, done = next_obs, terminated or truncated
    observations, actions, next_observations, rewards = (np.asarray(c, np.float32) for c in rows)
    return Episode(obs=observations, actions=actions, next_obs=next_observations, rewards=rewards,
                   final_distance_m=float(info.get("distance", float("nan"))),
                   success=bool(info.get("is_success", False)), reset_robot_time_s=reset_time,
                   reset_outcome=reset_outcome,
                   safety_events=safety_events, safety_zeroed=safety_zeroed,
                   overruns=(loop.rate.stats.overruns - overruns_before) if loop is not None else 0,
                   wall_start=wall_start, wall_end=time.time(),
                   reset_seed=None if seed is None else int(seed))


def sample_starts(start_states: Sequence[np.ndarray] | np.ndarray, rng: np.random.Generator,
                  size: int = START_BATCH) -> torch.Tensor:
    """`size` real start states drawn uniformly with replacement -> (size, D) float32 tensor.

    Imagined rollouts start from the task's real reset distribution: the first observation of
    every collected episode. Raises ValueError when there is none yet.
    """
    if len(start_states) == 0:
        raise ValueError("no start states yet: collect an episode before imagining")
    rows = rng.integers(len(start_states), size=size)
    return torch.as_tensor(np.asarray(start_states, np.float32)[rows])


class StartStates:
    """The real states imagination starts from: every episode's first observation, and with
    visited_fraction > 0 the states visited after it (AsyncConfig.visited_start_fraction).

        starts = StartStates(visited_fraction=0.5, rng=rng)
        starts.add(trajectory.obs)                # (T, D), an episode's observations in order
        start_obs = starts.sample(256)            # (256, D) float32: 128 first states, 128 later
    """

    def __init__(self, visited_fraction: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        if not 0.0 <= visited_fraction < 1.0:
            raise ValueError(f"visited_fraction must be in [0, 1), got {visited_fraction}")
        self.visited_fraction = visited_fraction
        self.rng = rng if rng is not None else np.random.default_rng()
        self.firsts: list[np.ndarray] = []
        self.visited: list[np.ndarray] = []  # (T - 1, D) per episode

    def __len__(self) -> int:
        """Episodes added."""
        return len(self.firsts)

    def add(self, obs: np.ndarray) -> None:
        obs = np.asarray(obs, np.float32)
        self.firsts.append(obs[0])
        if self.visited_fraction > 0 and len(obs) > 1:
            self.visited.append(obs[1:])

    def sample(self, size: int) -> np.ndarray:
        """`size` states (size, D) float32: round(visited_fraction x size) of them drawn from the
        visited states (every episode equally likely, then every one of its later steps), the
        rest from the first states, with replacement. ValueError before the first episode."""
        visited = int(round(self.visited_fraction * size)) if self.visited else 0
        firsts = sample_starts(self.firsts, self.rng, size - visited).numpy()
        if not visited:
            return firsts
        which = self.rng.integers(len(self.visited), size=visited)
        later = np.stack([self.visited[i][self.rng.integers(len(self.visited[i]))]
                          for i in which])
        return np.concatenate([firsts, later])


def collection_params(improver, policy: GaussianMLPPolicy, ensemble, start_obs: torch.Tensor,
                      reward_fn, action_scale,
                      rng: np.random.Generator) -> tuple[int, Params | None]:
    """Who collects the next real episode: (member, parameters for policy.act(params=...)).

    An adapting improver (MB-MPO) collects with one member's adapted policy, the member drawn
    uniformly; the others with the policy itself: (-1, None).
    """
    if not improver.adapts:
        return -1, None
    member = int(rng.integers(ensemble.ensemble_size))
    return member, improver.adapted_params(policy, ensemble, member, start_obs, reward_fn,
                                           action_scale)


def fit_until_stopped(trainer: EnsembleTrainer, buffer: TransitionBuffer, max_epochs: int, *,
                      after_epoch: Callable[[np.ndarray, float], bool] | None = None,
                      ) -> tuple[np.ndarray, int]:
    """Fit on everything in buffer one epoch at a time until every member has early-stopped,
    at most max_epochs; -> (the last per-member validation losses (K,), the epochs run).

    after_epoch(losses, epoch wall seconds) -> True to stop now (a stop request, say): called
    after every epoch, e.g. to publish telemetry or take new data.
    """
    trainer.notify_new_data(buffer)
    losses, epochs = np.full(trainer.config.ensemble_size, np.nan), 0
    for epochs in range(1, max_epochs + 1):
        began = time.monotonic()
        losses = trainer.fit_one_epoch()
        if after_epoch is not None and after_epoch(losses, time.monotonic() - began):
            break
        if trainer.all_stopped:
            break
    return losses, epochs


def improve(improver, policy: GaussianMLPPolicy, ensemble,
            start_obs: torch.Tensor | Callable[[], torch.Tensor], reward_fn, action_scale, *,
            steps: int = 1, after_step: Callable[[dict, float], None] | None = None,
            ) -> list[dict[str, float]]:
    """`steps` policy-improvement steps on imagined rollouts, in place; their stats.

    start_obs: a (M0, D) tensor of real start states, or a callable drawing a fresh batch before
    every step (sample_starts). after_step(stats, step wall seconds): called after each step.
    """
    history = []
    for _ in range(steps):
        began = time.monotonic()
        batch = start_obs() if callable(start_obs) else start_obs
        stats = {k: float(v) for k, v in
                 improver.step(policy, ensemble, batch, reward_fn, action_scale).items()}
        history.append(stats)
        if after_step is not None:
            after_step(stats, time.monotonic() - began)
    return history


def member_params(policy: GaussianMLPPolicy, adapted: dict[int, Params]) -> np.ndarray:
    """Every member's adapted parameters as flat rows (K, P) float64, in member order (with the
    policy's normaliser), as the policy server carries them."""
    return np.stack([policy.flat_params_with(adapted[k]) for k in sorted(adapted)])


def deploy(improver, policy: GaussianMLPPolicy, ensemble=None, start_obs=None, reward_fn=None,
           action_scale=None, *, adapted: dict[int, Params] | None = None) -> np.ndarray:
    """The flat parameters (P,) float64 to act with outside training: evaluation, replay and a
    checkpoint's deployed_theta.

    For an adapting improver (MB-MPO) the mean of every member's adaptation (the meta-policy
    adapted to the whole ensemble, improvers.MBMPO.deployed_params), from `adapted` when the
    caller has it (the policy worker publishes it), else imagined now from start_obs; for the
    others the policy itself. The mean is over the flat rows of member_params, so the policy
    worker's checkpoint equals what its evaluator measured (PolicyPayload.deployed).
    """
    if not improver.adapts:
        return policy.get_flat_params()
    if adapted is None:
        adapted = improver.adapted_params_all(policy, ensemble, start_obs, reward_fn,
                                              action_scale)
    return member_params(policy, adapted).mean(0)


def evaluate_deterministic(env, policy: GaussianMLPPolicy, params: np.ndarray | None,
                           seeds: Sequence[int], *, action_scale: np.ndarray | None = None,
                           should_stop: Callable[[], bool] | None = None) -> list[Episode] | None:
    """One deterministic episode (the policy's mean action) per reset seed -> [Episode].

    params: flat parameters to act with (deploy's; None: the policy as it is); the policy
    itself is never changed (a copy acts). None when should_stop ended it mid-episode.
    """
    actor = policy
    if params is not None:
        actor = copy.deepcopy(policy)
        actor.set_flat_params(params)
    episodes = []
    for seed in seeds:
        episode = collect_episode(env, lambda obs: actor.act(obs, deterministic=True), int(seed),
                                  action_scale=action_scale, should_stop=should_stop)
        if episode is None:
            return None
        episodes.append(episode)
    return episodes
