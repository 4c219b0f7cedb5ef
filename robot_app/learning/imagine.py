"""Imagined rollouts: M trajectories advanced together through the dynamics ensemble.

Each trajectory m runs on one ensemble member, members[m], for all H steps, and (optionally) with
that member's own policy parameters (MB-MPO's adapted parameters). One step, for all M at once:

    a ~ pi(. | s)                              (M, A) normalised, unclipped
    u = clip(a, -1, 1) * action_scale          (M, A) N·m, what the env would apply
    s' = ensemble.predict(s, clip(a, -1, 1), members)
    r = reward_fn(s, u, s')                    (M,)

The ensemble interface used here (robot_app.learning.dynamics): `ensemble.ensemble_size` (K) and
`ensemble.predict(obs (M, D), actions (M, A), members (M,) long) -> next_obs (M, D)`, given the
clipped normalised actions.

No gradient flows through the dynamics or the sampling: the rollout runs under torch.no_grad(),
and the policy-gradient estimators (TRPO, PPO, MB-MPO) only need the log-probabilities of the
sampled actions, which they recompute with gradient from `obs` and `actions`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from robot_app.errors import ShapeError
from robot_app.learning.policy import GaussianMLPPolicy, Params

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]  # (obs, torque, next_obs) -> (M,)


class Ensemble(Protocol):
    """What imagination needs of a dynamics ensemble (see robot_app.learning.dynamics)."""

    ensemble_size: int

    def predict(self, obs: Tensor, actions: Tensor, members: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class Rollouts:
    """M imagined trajectories of H steps (time along dim 0, trajectory along dim 1).

    obs (H + 1, M, D): obs[0] the start states; actions (H, M, A): sampled normalised actions,
    before clipping; log_probs (H, M): their log-probability under the sampling policy;
    rewards (H, M); members (M,) long: the ensemble member of each trajectory.
    """

    obs: Tensor
    actions: Tensor
    log_probs: Tensor
    rewards: Tensor
    members: Tensor

    @property
    def horizon(self) -> int:
        return self.actions.shape[0]

    @property
    def returns(self) -> Tensor:
        """Undiscounted return of each trajectory (M,)."""
        return self.rewards.sum(0)

    def select(self, index: Tensor) -> Rollouts:
        """The trajectories `index` (a long tensor of columns, or a bool mask (M,))."""
        return Rollouts(self.obs[:, index], self.actions[:, index], self.log_probs[:, index],
                        self.rewards[:, index], self.members[index])


def _check_inputs(ensemble: Any, policy: GaussianMLPPolicy, start_obs: Tensor, members: Tensor,
                  action_scale: Tensor, params_per_member: Mapping[int, Params] | None) -> None:
    if start_obs.ndim != 2 or start_obs.shape[1] != policy.obs_dim:
        raise ShapeError(f"start_obs must be (M, {policy.obs_dim}), got {tuple(start_obs.shape)}")
    if tuple(members.shape) != (start_obs.shape[0],) or members.dtype != torch.long:
        raise ShapeError(f"members must be a long tensor of shape ({start_obs.shape[0]},), got "
                         f"{members.dtype} {tuple(members.shape)}")
    if members.numel() and (members.min() < 0 or members.max() >= ensemble.ensemble_size):
        raise ValueError(f"members must lie in 0..{ensemble.ensemble_size - 1} (the ensemble "
                         f"size is {ensemble.ensemble_size}), got {members.unique().tolist()}")
    if tuple(action_scale.shape) != (policy.act_dim,):
        raise ShapeError(f"action_scale must be ({policy.act_dim},) (the torque limits, N·m), "
                         f"got {tuple(action_scale.shape)}")
    if params_per_member is not None:
        missing = sorted(set(members.unique().tolist()) - set(params_per_member))
        if missing:
            raise ValueError(f"params_per_member has no parameters for members {missing}")


@torch.no_grad()
def imagine(
    ensemble: Ensemble,
    policy: GaussianMLPPolicy,
    start_obs: Tensor,
    members: Tensor,
    horizon: int,
    reward_fn: RewardFn,
    action_scale: Tensor | np.ndarray,
    *,
    params_per_member: Mapping[int, Params] | None = None,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> Rollouts:
    """Roll out `policy` for `horizon` steps from start_obs (M, D) on the ensemble.

    members (M,) long: the member each trajectory runs on. action_scale (A,): torque (N·m) per
    unit normalised action (a tensor, or an array such as task.torque_limits).
    reward_fn(obs (M, D), torque (M, A), next_obs (M, D)) -> (M,), e.g.
    `lambda s, u, s2: rewards.reward(s, u, s2, task)`. params_per_member: None (every trajectory
    uses the policy's own parameters) or member -> parameters: the policy is then evaluated once
    per distinct member, on that member's rows. deterministic: act with the mean (log_probs are
    then those of the mean). generator: the source of the action noise.

    Everything is computed in the policy's dtype. Raises ShapeError / ValueError on bad inputs.
    """
    dtype = policy.obs_mean.dtype
    obs = torch.as_tensor(start_obs).to(dtype)
    scale = torch.as_tensor(action_scale, dtype=dtype, device=obs.device)
    _check_inputs(ensemble, policy, obs, members, scale, params_per_member)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 step, got {horizon}")
    n, act_dim = obs.shape[0], policy.act_dim
    # Rows of each member, found once: the policy runs once per member per step on them.
    rows_of = None
    if params_per_member is not None:
        rows_of = {k: (members == k).nonzero(as_tuple=True)[0] for k in members.unique().tolist()}

    all_obs, all_actions, all_log_probs, all_rewards = [obs], [], [], []
    for _ in range(horizon):
        # 1. action distribution of every row: mean (M, A), std (M, A)
        if rows_of is None:
            dist = policy.distribution(obs)
            mean, std = dist.mean, dist.stddev
        else:
            mean = obs.new_empty(n, act_dim)
            std = obs.new_empty(n, act_dim)
            for k, rows in rows_of.items():
                dist = policy.distribution(obs[rows], params_per_member[k])
                mean[rows], std[rows] = dist.mean, dist.stddev
        # 2. sample, and the log-prob under the sampling distribution
        if deterministic:
            action = mean
        else:
            action = mean + std * torch.randn(mean.shape, generator=generator, dtype=dtype,
                                              device=obs.device)
        log_prob = torch.distributions.Normal(mean, std, validate_args=False).log_prob(action)
        # 3. the model and the reward see the clipped action, as the env applies it
        clipped = action.clamp(-1.0, 1.0)
        next_obs = ensemble.predict(obs, clipped, members).to(dtype)
        reward = reward_fn(obs, clipped * scale, next_obs)
        if tuple(reward.shape) != (n,):
            raise ShapeError(f"reward_fn must return ({n},), got {tuple(reward.shape)}")
        all_obs.append(next_obs)
        all_actions.append(action)
        all_log_probs.append(log_prob.sum(-1))
        all_rewards.append(reward.to(dtype))
        obs = next_obs

    return Rollouts(torch.stack(all_obs), torch.stack(all_actions), torch.stack(all_log_probs),
                    torch.stack(all_rewards), members)
