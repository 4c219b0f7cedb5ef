"""Policy improvement on imagined rollouts: MB-MPO, ME-TRPO and ME-PPO behind one interface.

    stats = improver.step(policy, ensemble, start_obs (M0, D), reward_fn, action_scale (A,))

updates `policy` in place from rollouts imagined under the ensemble (robot_app.learning.imagine)
and returns scalar statistics (floats): imagined_return (mean undiscounted return of the
rollouts sampled with the policy itself), kl, entropy, loss_before / loss_after (the outer
loss, -surrogate) and, for MB-MPO, inner_loss and post_adaptation_return. Start states are
drawn uniformly, with replacement, from the rows of start_obs (e.g. observations of the buffer).

- MBMPO (Clavera et al. 2018, "Model-Based RL via Meta-Policy Optimization"): every ensemble
  member k is a task. Inner step: theta_k' = theta - inner_lr * grad L_in(theta) on rollouts
  imagined on model k (vanilla policy gradient, L_in = -mean(log pi(a|s) A)); outer step: TRPO
  on the mean over k (the sum up to 1/K, which TRPO's step normalisation removes) of the
  post-adaptation surrogate mean(pi_theta_k'(a|s) / pi_old(a|s) A) on rollouts imagined with
  theta_k' on model k, differentiating through the inner step (the
  MAML meta-gradient, second order), with the trust region on the mean KL of the adapted
  policies. As in the reference code (meta_mb TRPOMAML, exploration=False), the dependence of
  the pre-adaptation sampling distribution on theta is not differentiated.
- METRPO (Kurutach et al. 2018, "Model-Ensemble TRPO"): TRPO on rollouts where each
  trajectory runs on a member drawn at random. (The reference code draws a member per *step*;
  per trajectory keeps each imagined trajectory physically consistent.)
- MEPPO: the same imagination with PPO's clipped surrogate and minibatch Adam.

Advantages everywhere: the linear feature baseline fitted to the batch's discounted returns
(per member for MB-MPO, as per task in meta_mb), then GAE, then normalised to mean 0, std 1.

The registry: IMPROVERS maps each name of robot_app.learning.algorithms.ALGORITHMS to its
(config class, improver class); `make_improver(name, horizon, **overrides)` builds one. An
improver's `adapts` says whether it acts through per-member adaptations (MB-MPO: collection
with one member's adapted policy, deployment with their mean) or as it is (ME-TRPO, ME-PPO);
generic code asks it instead of testing names.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor
from torch.distributions import Independent, Normal, kl_divergence

from robot_app.config import FrozenModel
from robot_app.errors import ConfigError
from robot_app.learning.algorithms import ALGORITHMS
from robot_app.learning.baselines import LinearFeatureBaseline, discounted_returns, gae
from robot_app.learning.imagine import Ensemble, RewardFn, Rollouts, imagine
from robot_app.learning.policy import GaussianMLPPolicy, Params
from robot_app.learning.trpo import conjugate_gradient, trpo_step  # noqa: F401 (re-export)

PositiveInt = Annotated[int, Field(gt=0)]
Fraction = Annotated[float, Field(gt=0.0, le=1.0)]


# --- configs --------------------------------------------------------------------------------------


class ImaginationConfig(FrozenModel):
    """What every improver needs: the imagined horizon and the advantage estimator."""

    horizon: PositiveInt = 50
    """Imagined steps per trajectory; set it to the task's control.horizon_steps (30-50 here;
    MB-MPO's reference runs use 50)."""
    gamma: Fraction = 0.99
    """Discount per step."""
    gae_lambda: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    """GAE lambda. 1.0 (Monte-Carlo returns minus the baseline), as MB-MPO's and rllab's TRPO
    defaults: a linear baseline is too crude to bootstrap from over short horizons."""
    normalize_advantages: bool = True
    """Standardise the advantages of each batch (per member for MB-MPO)."""
    seed: int = 0
    """Seed of the improver's generator (start states, members, action noise, minibatches)."""


class TRPOConfig(ImaginationConfig):
    """The trust-region step (rllab / meta_mb ConjugateGradientOptimizer defaults)."""

    max_kl: Annotated[float, Field(gt=0.0)] = 0.01
    """Trust region: the mean KL(old || new) a step may reach (TRPO's and MB-MPO's 0.01)."""
    cg_iters: PositiveInt = 10
    cg_damping: Annotated[float, Field(ge=0.0)] = 1e-5
    """Added to the Fisher-vector product (rllab's reg_coeff)."""
    backtrack_ratio: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.8
    backtrack_iters: PositiveInt = 15


class MBMPOConfig(TRPOConfig):
    max_kl: Annotated[float, Field(gt=0.0)] = 0.03
    """Trust region of the outer step. 0.03, three times MB-MPO's 0.01: on reach at realtime
    (async, 4 seeds) it took the median robot time to success from 148 s to 96 s;
    docs/results.md has the runs. ME-TRPO keeps TRPO's 0.01 (not tuned here)."""
    rollouts_per_member: PositiveInt = 50
    """Imagined trajectories per member, for each of the pre- and post-adaptation phases (the
    reference samples 20 per task with 4 tasks per model; one task per member with 50 keeps
    the inner gradient about as noisy for less work)."""
    inner_lr: Annotated[float, Field(gt=0.0)] = 1e-3
    """Step size of the inner vanilla policy-gradient step (MB-MPO: 0.001)."""
    inner_steps: PositiveInt = 1
    """Inner steps per member, each on rollouts sampled with the latest adapted parameters."""


class METRPOConfig(TRPOConfig):
    n_trajectories: PositiveInt = 250
    """Imagined trajectories per step: as many as MB-MPO's pre-adaptation phase at K = 5."""


class MEPPOConfig(ImaginationConfig):
    n_trajectories: PositiveInt = 250
    gae_lambda: Annotated[float, Field(ge=0.0, le=1.0)] = 0.95
    """PPO's usual 0.95 (CleanRL): its many small Adam steps tolerate the bias for less variance."""
    lr: Annotated[float, Field(gt=0.0)] = 3e-4
    epochs: PositiveInt = 10
    minibatch_size: PositiveInt = 1024
    clip: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.2
    max_grad_norm: Annotated[float, Field(gt=0.0)] = 0.5
    entropy_coef: Annotated[float, Field(ge=0.0)] = 0.0
    target_kl: Annotated[float, Field(gt=0.0)] | None = None
    """Stop the epochs early once the mean KL exceeds it (None: run them all)."""


# --- batches and losses ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Batch:
    """Imagined samples flattened over (time, trajectory): N = H * M rows.

    obs (N, D), actions (N, A) (sampled, unclipped), log_probs (N,) under the sampling policy,
    advantages (N,), old_mean / old_std (N, A): the sampling distribution (for the KL).
    """

    obs: Tensor
    actions: Tensor
    log_probs: Tensor
    advantages: Tensor
    old_mean: Tensor
    old_std: Tensor


def to_batch(policy: GaussianMLPPolicy, rollouts: Rollouts, cfg: ImaginationConfig,
             params: Params | None = None) -> Batch:
    """Advantages for `rollouts` (sampled with `params`): linear baseline + GAE, flattened."""
    rewards, obs = rollouts.rewards, rollouts.obs[:-1]  # (H, M), (H, M, D)
    steps, trajectories = rewards.shape
    baseline = LinearFeatureBaseline().fit(obs, discounted_returns(rewards, cfg.gamma))
    values = torch.cat([baseline.predict(obs), rewards.new_zeros(1, trajectories)])  # V_H = 0
    advantages, _ = gae(rewards, values, cfg.gamma, cfg.gae_lambda)
    if cfg.normalize_advantages:
        advantages = (advantages - advantages.mean()) / (advantages.std(correction=0) + 1e-8)
    flat_obs = obs.reshape(steps * trajectories, -1)
    with torch.no_grad():
        old = policy.distribution(flat_obs, params)
    return Batch(flat_obs, rollouts.actions.reshape(steps * trajectories, -1),
                 rollouts.log_probs.reshape(-1), advantages.reshape(-1), old.mean, old.stddev)


def log_likelihood_loss(policy: GaussianMLPPolicy, batch: Batch, params: Params | None) -> Tensor:
    """Vanilla policy-gradient loss -mean(log pi_params(a|s) A), scalar (MB-MPO's inner loss)."""
    log_prob = policy.distribution(batch.obs, params).log_prob(batch.actions)
    return -(log_prob * batch.advantages).mean()


def surrogate(policy: GaussianMLPPolicy, batch: Batch, params: Params | None = None) -> Tensor:
    """Importance-sampled surrogate mean(pi_params(a|s) / pi_old(a|s) A), scalar, to maximise."""
    log_prob = policy.distribution(batch.obs, params).log_prob(batch.actions)
    return ((log_prob - batch.log_probs).exp() * batch.advantages).mean()


def mean_kl(policy: GaussianMLPPolicy, batch: Batch, params: Params | None = None) -> Tensor:
    """mean over rows of KL(pi_old(.|s) || pi_params(.|s)), scalar."""
    old = Independent(Normal(batch.old_mean, batch.old_std, validate_args=False), 1)
    return kl_divergence(old, policy.distribution(batch.obs, params)).mean()


# --- MB-MPO's inner adaptation and meta-objective -------------------------------------------------


def adapt(policy: GaussianMLPPolicy, params: Params, batches: Sequence[Batch], inner_lr: float,
          create_graph: bool = True) -> dict[str, Tensor]:
    """theta' after one vanilla policy-gradient step per batch: theta <- theta - lr grad L_in.

    params: name -> tensor (e.g. dict(policy.named_parameters())). create_graph=True keeps the
    graph, so theta' is differentiable in theta (second order: the meta-gradient); False
    returns detached tensors (for sampling and the line search).
    """
    for batch in batches:
        if not create_graph:
            params = {name: p.detach().requires_grad_(True) for name, p in params.items()}
        loss = log_likelihood_loss(policy, batch, params)
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph)
        params = {name: p - inner_lr * g for (name, p), g in zip(params.items(), grads)}
    return dict(params) if create_graph else {name: p.detach() for name, p in params.items()}


def meta_objective(policy: GaussianMLPPolicy, pre_batches: Sequence[Sequence[Batch]],
                   post_batches: Sequence[Batch], inner_lr: float,
                   create_graph: bool = True) -> tuple[Tensor, Tensor]:
    """MB-MPO's outer objective at the policy's current theta, for fixed samples.

    pre_batches[k]: member k's inner-step batches; post_batches[k]: its post-adaptation batch.
    Returns (mean over k of surrogate(theta_k'(theta)), mean over k of the KL of the adapted
    policy to its sampling distribution), both differentiable in theta through the inner steps.
    """
    theta = dict(policy.named_parameters())
    surrogates, kls = [], []
    for pre, post in zip(pre_batches, post_batches, strict=True):
        adapted = adapt(policy, theta, pre, inner_lr, create_graph)
        surrogates.append(surrogate(policy, post, adapted))
        kls.append(mean_kl(policy, post, adapted))
    return torch.stack(surrogates).mean(), torch.stack(kls).mean()


# --- the improvers --------------------------------------------------------------------------------


class _Improver:
    """Shared plumbing: the seeded generator and the start states."""

    adapts = False
    """True for an improver whose policy acts through per-member adaptations (MB-MPO): it has
    adapted_params (one member) and adapted_params_all (every member)."""

    def __init__(self, config: ImaginationConfig) -> None:
        self.config = config
        self._generator: torch.Generator | None = None

    def generator(self, device: torch.device) -> torch.Generator:
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device).manual_seed(self.config.seed)
        return self._generator

    def start_states(self, start_obs: Tensor, count: int) -> Tensor:
        """`count` rows drawn with replacement from start_obs (M0, D) -> (count, D)."""
        start_obs = torch.as_tensor(start_obs)
        if start_obs.ndim != 2 or start_obs.shape[0] == 0:
            raise ValueError(f"start_obs must be a non-empty (M0, D) tensor, got "
                             f"{tuple(start_obs.shape)}")
        gen = self.generator(start_obs.device)
        return start_obs[torch.randint(start_obs.shape[0], (count,), generator=gen,
                                       device=start_obs.device)]

    def acting_params(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
                      reward_fn: RewardFn, action_scale: Tensor) -> Params | None:
        """The parameters to act with outside training (evaluation, replay); None: the policy's
        own. Only MB-MPO adapts first (MBMPO.deployed_params)."""
        return None


def _entropy(policy: GaussianMLPPolicy, batch: Batch) -> float:
    with torch.no_grad():
        return float(policy.distribution(batch.obs[:1]).entropy().mean())


class MBMPO(_Improver):
    """Model-based meta-policy optimisation; see the module docstring."""

    adapts = True

    def __init__(self, config: MBMPOConfig | None = None) -> None:
        super().__init__(config or MBMPOConfig())

    def _inner_loop(self, policy: GaussianMLPPolicy, ensemble: Ensemble, starts: Tensor,
                    members: Tensor, reward_fn: RewardFn, action_scale: Tensor):
        """Sample and adapt per member: -> (adapted params per member, pre-adaptation batches
        per member, the first (theta) rollouts, the inner loss at theta)."""
        cfg, gen = self.config, self.generator(starts.device)
        ks = members.unique().tolist()
        theta = {name: p.detach() for name, p in policy.named_parameters()}
        adapted = {k: theta for k in ks}
        pre_batches: dict[int, list[Batch]] = {k: [] for k in ks}
        first = None
        for step in range(cfg.inner_steps):
            # Step 0 samples with theta itself (one batch for all members); later steps with
            # each member's latest adapted parameters.
            rollouts = imagine(ensemble, policy, starts, members, cfg.horizon, reward_fn,
                               action_scale, params_per_member=None if step == 0 else adapted,
                               generator=gen)
            first = rollouts if first is None else first
            for k in ks:
                batch = to_batch(policy, rollouts.select(members == k), cfg, adapted[k])
                pre_batches[k].append(batch)
                step_k = adapt(policy, adapted[k], [batch], cfg.inner_lr, create_graph=False)
                # A member whose imagination diverged (non-finite returns) keeps what it had:
                # a NaN adaptation published to the arm's policy would stop the data worker.
                if all(bool(torch.isfinite(t).all()) for t in step_k.values()):
                    adapted[k] = step_k
        with torch.no_grad():
            inner_loss = float(torch.stack([log_likelihood_loss(policy, pre_batches[k][0], None)
                                            for k in ks]).mean())
        return adapted, pre_batches, first, inner_loss

    def adapted_params(self, policy: GaussianMLPPolicy, ensemble: Ensemble, k: int,
                       start_obs: Tensor, reward_fn: RewardFn,
                       action_scale: Tensor) -> dict[str, Tensor]:
        """Member k's adapted parameters theta_k' (detached), from fresh imagined rollouts on
        model k; use them as `policy.act(obs, params=...)` to collect real data."""
        if not 0 <= k < ensemble.ensemble_size:
            raise ValueError(f"member {k} is not in 0..{ensemble.ensemble_size - 1}")
        starts = self.start_states(start_obs, self.config.rollouts_per_member)
        members = torch.full((starts.shape[0],), k, dtype=torch.long, device=starts.device)
        adapted, *_ = self._inner_loop(policy, ensemble, starts, members, reward_fn, action_scale)
        return adapted[k]

    def adapted_params_all(self, policy: GaussianMLPPolicy, ensemble: Ensemble,
                           start_obs: Tensor, reward_fn: RewardFn,
                           action_scale: Tensor) -> dict[int, dict[str, Tensor]]:
        """Every member's adapted parameters {k: theta_k'} (detached), from one batch of fresh
        imagined rollouts (rollouts_per_member per member): what the asynchronous policy worker
        publishes so that data workers collect with adapted policies without a model."""
        n_members = ensemble.ensemble_size
        starts = self.start_states(start_obs, n_members * self.config.rollouts_per_member)
        members = torch.arange(n_members, device=starts.device).repeat_interleave(
            self.config.rollouts_per_member)
        adapted, *_ = self._inner_loop(policy, ensemble, starts, members, reward_fn, action_scale)
        return {k: {name: t.detach() for name, t in params.items()}
                for k, params in adapted.items()}

    @staticmethod
    def deployed_params(adapted: dict[int, dict[str, Tensor]]) -> dict[str, Tensor]:
        """The parameters to act with outside training: the mean over members of the adapted
        parameters, i.e. (one inner step) theta - inner_lr * the mean of the members' inner
        gradients, the meta-policy adapted to the whole ensemble. MB-MPO trains theta to be good
        *after* this adaptation, not before: on reach the adapted policy ends 0.022 m from the
        target where theta itself ends 0.029 m (10 episodes, the same run)."""
        return {name: torch.stack([adapted[k][name] for k in adapted]).mean(0)
                for name in adapted[next(iter(adapted))]}

    def acting_params(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
                      reward_fn: RewardFn, action_scale: Tensor) -> Params:
        return self.deployed_params(
            self.adapted_params_all(policy, ensemble, start_obs, reward_fn, action_scale))

    def step(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
             reward_fn: RewardFn, action_scale: Tensor) -> dict[str, float]:
        cfg, n_members = self.config, ensemble.ensemble_size
        starts = self.start_states(start_obs, n_members * cfg.rollouts_per_member)
        members = torch.arange(n_members, device=starts.device).repeat_interleave(
            cfg.rollouts_per_member)

        # 1. Pre-adaptation rollouts on each model k, inner step(s): theta -> theta_k'.
        adapted, pre_batches, pre_rollouts, inner_loss = self._inner_loop(
            policy, ensemble, starts, members, reward_fn, action_scale)

        # 2. Post-adaptation rollouts: member k's trajectories with theta_k' on model k.
        post_rollouts = imagine(ensemble, policy, starts, members, cfg.horizon, reward_fn,
                                action_scale, params_per_member=adapted,
                                generator=self.generator(starts.device))
        post_batches = [to_batch(policy, post_rollouts.select(members == k), cfg, adapted[k])
                        for k in range(n_members)]

        # 3. Outer step: TRPO on the post-adaptation surrogate, through the inner steps.
        pre = [pre_batches[k] for k in range(n_members)]
        stats = trpo_step(policy, lambda create_graph: meta_objective(
            policy, pre, post_batches, cfg.inner_lr, create_graph), cfg)
        return {"imagined_return": float(pre_rollouts.returns.mean()),
                "post_adaptation_return": float(post_rollouts.returns.mean()),
                "inner_loss": inner_loss, "entropy": _entropy(policy, post_batches[0]), **stats}


class _SingleBatchImprover(_Improver):
    """ME-TRPO and ME-PPO: one batch of trajectories, each on a member drawn at random."""

    def sample(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
               reward_fn: RewardFn, action_scale: Tensor) -> tuple[Rollouts, Batch]:
        cfg = self.config
        starts = self.start_states(start_obs, cfg.n_trajectories)
        gen = self.generator(starts.device)
        members = torch.randint(ensemble.ensemble_size, (starts.shape[0],), generator=gen,
                                device=starts.device)
        rollouts = imagine(ensemble, policy, starts, members, cfg.horizon, reward_fn,
                           action_scale, generator=gen)
        return rollouts, to_batch(policy, rollouts, cfg)


class METRPO(_SingleBatchImprover):
    """Model-ensemble TRPO; see the module docstring."""

    def __init__(self, config: METRPOConfig | None = None) -> None:
        super().__init__(config or METRPOConfig())

    def step(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
             reward_fn: RewardFn, action_scale: Tensor) -> dict[str, float]:
        rollouts, batch = self.sample(policy, ensemble, start_obs, reward_fn, action_scale)
        stats = trpo_step(policy, lambda _: (surrogate(policy, batch), mean_kl(policy, batch)),
                          self.config)
        return {"imagined_return": float(rollouts.returns.mean()),
                "entropy": _entropy(policy, batch), **stats}


class MEPPO(_SingleBatchImprover):
    """Model-ensemble PPO: clipped surrogate, `epochs` passes of minibatch Adam per step.

    The Adam state persists across steps while the same policy object is improved.
    """

    def __init__(self, config: MEPPOConfig | None = None) -> None:
        super().__init__(config or MEPPOConfig())
        self._optimizer: torch.optim.Adam | None = None
        self._optimized: GaussianMLPPolicy | None = None

    def step(self, policy: GaussianMLPPolicy, ensemble: Ensemble, start_obs: Tensor,
             reward_fn: RewardFn, action_scale: Tensor) -> dict[str, float]:
        cfg = self.config
        if self._optimized is not policy:
            self._optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr, eps=1e-5)
            self._optimized = policy
        rollouts, batch = self.sample(policy, ensemble, start_obs, reward_fn, action_scale)
        gen = self.generator(batch.obs.device)
        with torch.no_grad():
            loss_before = -float(surrogate(policy, batch))

        for _ in range(cfg.epochs):
            for rows in torch.randperm(batch.obs.shape[0], generator=gen,
                                       device=batch.obs.device).split(cfg.minibatch_size):
                dist = policy.distribution(batch.obs[rows])
                ratio = (dist.log_prob(batch.actions[rows]) - batch.log_probs[rows]).exp()
                adv = batch.advantages[rows]
                clipped = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)
                loss = -torch.min(ratio * adv, clipped * adv).mean()
                loss = loss - cfg.entropy_coef * dist.entropy().mean()
                self._optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                self._optimizer.step()
            if cfg.target_kl is not None:
                with torch.no_grad():
                    if float(mean_kl(policy, batch)) > cfg.target_kl:
                        break

        with torch.no_grad():
            kl, loss_after = float(mean_kl(policy, batch)), -float(surrogate(policy, batch))
        return {"imagined_return": float(rollouts.returns.mean()), "kl": kl,
                "entropy": _entropy(policy, batch), "loss_before": loss_before,
                "loss_after": loss_after}


# --- the registry ---------------------------------------------------------------------------------

IMPROVERS: dict[str, tuple[type[ImaginationConfig], type[_Improver]]] = {
    "mbmpo": (MBMPOConfig, MBMPO), "metrpo": (METRPOConfig, METRPO), "meppo": (MEPPOConfig, MEPPO)}
if tuple(IMPROVERS) != ALGORITHMS:  # the torch-free list the CLI and the configs validate with
    raise ImportError(f"improvers.IMPROVERS {tuple(IMPROVERS)} and algorithms.ALGORITHMS "
                      f"{ALGORITHMS} must name the same algorithms; edit both together")


def check_trust_region(algo: str, max_kl: float | None) -> None:
    """ValueError (a config validator's) when max_kl is set for an algorithm without a trust
    region (ME-PPO)."""
    if max_kl is not None:
        with_trust_region = [n for n, (c, _) in IMPROVERS.items() if "max_kl" in c.model_fields]
        if algo not in with_trust_region:
            raise ValueError(f"policy_max_kl is the trust region of "
                             f"{' and '.join(with_trust_region)}; {algo} has none "
                             f"(leave it unset)")


def trust_region(algo: str, task, requested: float | None = None) -> float | None:
    """The max_kl a run of `algo` on `task` (a robot_app.tasks.Task) takes: the one asked for
    (--max-kl), else the task file's mbmpo_max_kl for MB-MPO, else None (the improver's own
    default). The caller's config checks that the algorithm has a trust region."""
    if requested is not None:
        return requested
    return task.mbmpo_max_kl if algo == "mbmpo" else None


def make_improver(name: str, horizon: int, **overrides) -> _Improver:
    """The improver registered as `name`, imagining `horizon` steps (the task's or the env's).

    overrides: fields of its config (e.g. seed, max_kl). Raises ConfigError for an unknown name
    or a field that algorithm has not (ME-PPO has no max_kl), and pydantic's ValidationError
    for a bad value.
    """
    if name not in IMPROVERS:
        raise ConfigError(f"unknown algorithm {name!r}: use one of {', '.join(IMPROVERS)}")
    config_class, improver_class = IMPROVERS[name]
    unknown = sorted(set(overrides) - set(config_class.model_fields))
    if unknown:
        raise ConfigError(f"{name} has no option {', '.join(unknown)} (its options: "
                          f"{', '.join(config_class.model_fields)})")
    return improver_class(config_class(horizon=horizon, **overrides))
