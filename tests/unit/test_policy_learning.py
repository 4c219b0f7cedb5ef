"""Policy learning on imagined rollouts: the Gaussian policy, baselines and GAE, imagine(), TRPO's
trust region, MB-MPO's meta-gradient, and learning on a 1-D point mass x'' = u.

The stand-in "ensemble" is a real model of a real system: K copies of the exact point-mass
dynamics (optionally with a per-member drift, so members differ visibly), with the ensemble's
`predict(obs, actions, members)` interface. Its reward is the project's own reward formula
(robot_app.rewards) with the point mass's position as the first object-point coordinate.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from robot_app.errors import ShapeError
from robot_app.learning.baselines import LinearFeatureBaseline, discounted_returns, gae
from robot_app.learning.imagine import imagine
from robot_app.learning.improvers import (
    MBMPO,
    MEPPO,
    METRPO,
    MBMPOConfig,
    MEPPOConfig,
    METRPOConfig,
    TRPOConfig,
    adapt,
    mean_kl,
    meta_objective,
    surrogate,
    to_batch,
    trpo_step,
)
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.rewards import RewardWeights, reward_from_weights
from robot_app.types import N_JOINTS, OBS_DIM, POINTS_SLICE

DT, U_MAX = 0.1, 2.0  # s per step; m/s^2 per unit normalised action
ACTION_SCALE = torch.tensor([U_MAX])


class PointMassEnsemble:
    """K members of x'' = u, semi-implicit Euler: v' = v + u dt, x' = x + v' dt (+ drift_k).

    obs (M, 2) = (x m, v m/s); actions (M, 1) normalised (clipped by imagine), u = a * U_MAX.
    """

    def __init__(self, ensemble_size: int = 2, drift: tuple[float, ...] | None = None) -> None:
        self.ensemble_size = ensemble_size
        self.drift = torch.tensor(drift or (0.0,) * ensemble_size)

    def predict(self, obs: torch.Tensor, actions: torch.Tensor,
                members: torch.Tensor) -> torch.Tensor:
        v = obs[:, 1] + DT * U_MAX * actions[:, 0]
        x = obs[:, 0] + DT * v + self.drift.to(obs.dtype)[members]
        return torch.stack([x, v], dim=-1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py: tiny nets


def point_mass_reward(obs: torch.Tensor, torque: torch.Tensor,
                      next_obs: torch.Tensor) -> torch.Tensor:
    """r = -d^2 - log(d^2 + 1e-5), d = |x'|: the project's reward with x' as a point coordinate."""

    def embed(o: torch.Tensor) -> torch.Tensor:
        full = o.new_zeros(o.shape[0], OBS_DIM)
        full[:, POINTS_SLICE.start] = o[:, 0]
        return full

    zero_torque = torque.new_zeros(torque.shape[0], N_JOINTS)
    return reward_from_weights(embed(obs), zero_torque, embed(next_obs), torch.zeros(9),
                               RewardWeights())


def start_states(n: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    """x ~ U(-1, 1) m at rest."""
    gen = torch.Generator().manual_seed(seed)
    x = 2.0 * torch.rand(n, generator=gen, dtype=dtype) - 1.0
    return torch.stack([x, torch.zeros_like(x)], dim=-1)


def small_policy(seed: int = 0, **kwargs) -> GaussianMLPPolicy:
    torch.manual_seed(seed)
    return GaussianMLPPolicy(obs_dim=2, act_dim=1, **{"hidden_sizes": (16, 16), **kwargs})


def gaussian_kl(mean0, std0, mean1, std1) -> torch.Tensor:
    """KL(N0 || N1) for diagonal Gaussians, summed over the last dimension (closed form)."""
    return (torch.log(std1 / std0) + (std0**2 + (mean0 - mean1) ** 2) / (2 * std1**2)
            - 0.5).sum(-1)


# --- policy ---------------------------------------------------------------------------------------


def test_flat_params_round_trip_restores_outputs_and_the_normaliser():
    source = GaussianMLPPolicy(hidden_sizes=(8, 8))
    source.set_obs_normalizer(np.linspace(-1, 1, OBS_DIM), np.linspace(0.5, 2, OBS_DIM))
    target = GaussianMLPPolicy(hidden_sizes=(8, 8))
    assert source.num_flat_params == sum(p.numel() for p in source.parameters()) + 2 * OBS_DIM

    target.set_flat_params(source.get_flat_params())

    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM))
    np.testing.assert_array_equal(target.get_flat_params(), source.get_flat_params())
    np.testing.assert_allclose(target.act(obs, deterministic=True),
                               source.act(obs, deterministic=True), rtol=0, atol=1e-7)
    torch.testing.assert_close(target.obs_std, source.obs_std)
    with pytest.raises(ShapeError, match="flat parameters"):
        target.set_flat_params(np.zeros(3))


def test_state_dict_round_trip_carries_the_normaliser():
    source = GaussianMLPPolicy(obs_normalizer=(np.full(OBS_DIM, 0.3), np.full(OBS_DIM, 2.0)))
    target = GaussianMLPPolicy()
    target.load_state_dict(source.state_dict())
    obs = np.random.default_rng(1).normal(size=(4, OBS_DIM))
    np.testing.assert_array_equal(target.act(obs, deterministic=True),
                                  source.act(obs, deterministic=True))
    assert float(target.obs_mean[0]) == pytest.approx(0.3)


def test_distribution_with_params_equals_the_module_with_those_parameters():
    policy = GaussianMLPPolicy(hidden_sizes=(8,))
    obs = torch.randn(6, OBS_DIM)
    own = policy.distribution(obs)
    same = policy.distribution(obs, params=dict(policy.named_parameters()))
    torch.testing.assert_close(same.mean, own.mean)
    torch.testing.assert_close(same.stddev, own.stddev)

    shifted = {name: p.detach() + 0.1 for name, p in policy.named_parameters()}
    twin = copy.deepcopy(policy)
    twin.load_state_dict({**policy.state_dict(), **shifted})
    functional = policy.distribution(obs, params=shifted)
    torch.testing.assert_close(functional.mean, twin.distribution(obs).mean)
    torch.testing.assert_close(functional.stddev, twin.distribution(obs).stddev)
    assert not torch.allclose(functional.mean, own.mean)


def test_act_returns_unclipped_normalised_actions_of_the_right_shape():
    policy = GaussianMLPPolicy(init_log_std=0.5)
    obs = np.zeros((200, OBS_DIM))
    actions = policy.act(obs, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (200, N_JOINTS) and actions.dtype == np.float64
    assert np.abs(actions).max() > 1.0  # std 1.65: some samples leave [-1, 1]; the env clips
    assert policy.act(obs[0], deterministic=True).shape == (N_JOINTS,)


# --- baselines and GAE ----------------------------------------------------------------------------


def test_gae_matches_a_hand_computed_example():
    rewards = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    values = torch.tensor([[0.5], [1.0], [1.5], [0.0]], dtype=torch.float64)
    # delta = (1 + .9*1 - .5, 2 + .9*1.5 - 1, 3 - 1.5) = (1.4, 2.35, 1.5); gamma*lam = 0.72
    advantages, returns = gae(rewards, values, gamma=0.9, lam=0.8)
    expected = torch.tensor([[1.4 + 0.72 * 3.43], [2.35 + 0.72 * 1.5], [1.5]], dtype=torch.float64)
    torch.testing.assert_close(advantages, expected)
    torch.testing.assert_close(returns, expected + values[:-1])


def test_gae_with_lambda_one_and_no_baseline_gives_the_discounted_returns():
    rewards = torch.randn(7, 3, dtype=torch.float64)
    _, returns = gae(rewards, torch.zeros(8, 3, dtype=torch.float64), gamma=0.95, lam=1.0)
    torch.testing.assert_close(returns, discounted_returns(rewards, 0.95))
    assert float(discounted_returns(rewards, 0.95)[-1, 0]) == float(rewards[-1, 0])


def test_linear_baseline_fits_a_return_that_is_linear_in_its_features():
    gen = torch.Generator().manual_seed(0)
    t = torch.arange(20, dtype=torch.float64)[:, None] / 100.0

    def known_return(obs: torch.Tensor) -> torch.Tensor:
        return 2.0 * obs[..., 0] - 0.5 * obs[..., 1] ** 2 + 3.0 * t - 4.0 * t**3 + 1.0

    obs = torch.randn(20, 50, 3, dtype=torch.float64, generator=gen)
    baseline = LinearFeatureBaseline()
    torch.testing.assert_close(baseline.predict(obs), torch.zeros(20, 50, dtype=torch.float64))

    baseline.fit(obs, known_return(obs))

    # Exact up to the ridge term (reg 1e-5 shrinks the tiny (t/100)^3 feature's coefficient).
    fresh = torch.randn(20, 10, 3, dtype=torch.float64, generator=gen)
    torch.testing.assert_close(baseline.predict(obs), known_return(obs), rtol=0, atol=5e-3)
    torch.testing.assert_close(baseline.predict(fresh), known_return(fresh), rtol=0, atol=5e-3)


def test_linear_baseline_on_non_finite_returns_is_zero_and_does_not_raise():
    # MKL's least squares raises on a NaN input rather than returning one (a diverged model's
    # imagined returns); the baseline then predicts nothing, as it does before its first fit.
    obs = torch.randn(20, 50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    returns = torch.ones(20, 50, dtype=torch.float64)
    returns[3, 7], returns[5, 1] = float("nan"), float("inf")
    baseline = LinearFeatureBaseline().fit(obs, returns)
    torch.testing.assert_close(baseline.predict(obs), torch.zeros(20, 50, dtype=torch.float64))
    baseline.fit(obs, torch.ones(20, 50, dtype=torch.float64))  # and it recovers on finite ones
    torch.testing.assert_close(baseline.predict(obs), torch.ones(20, 50, dtype=torch.float64),
                               rtol=0, atol=1e-3)


# --- imagine --------------------------------------------------------------------------------------


def test_imagine_shapes_and_every_transition_and_reward_recompute_from_the_returned_arrays():
    model, policy = PointMassEnsemble(2, drift=(0.0, 0.5)), small_policy(init_log_std=0.3)
    members = torch.tensor([0, 1, 0, 1, 1])
    rollouts = imagine(model, policy, start_states(5), members, 8, point_mass_reward,
                       ACTION_SCALE, generator=torch.Generator().manual_seed(0))

    assert rollouts.obs.shape == (9, 5, 2) and rollouts.actions.shape == (8, 5, 1)
    assert rollouts.log_probs.shape == rollouts.rewards.shape == (8, 5)
    assert torch.equal(rollouts.members, members) and not rollouts.obs.requires_grad
    for t in range(8):
        clipped = rollouts.actions[t].clamp(-1, 1)
        torch.testing.assert_close(rollouts.obs[t + 1], model.predict(rollouts.obs[t], clipped,
                                                                      members))
        torch.testing.assert_close(rollouts.rewards[t], point_mass_reward(
            rollouts.obs[t], clipped * ACTION_SCALE, rollouts.obs[t + 1]))
        torch.testing.assert_close(rollouts.log_probs[t], policy.distribution(
            rollouts.obs[t]).log_prob(rollouts.actions[t]))
    assert (rollouts.actions.abs() > 1).any()  # the unclipped actions are the ones kept


def test_imagine_runs_each_trajectory_on_its_own_member():
    model, policy = PointMassEnsemble(2, drift=(0.0, 0.5)), small_policy()
    members = torch.tensor([0, 1] * 4)
    rollouts = imagine(model, policy, start_states(8), members, 5, point_mass_reward,
                       ACTION_SCALE, generator=torch.Generator().manual_seed(1))
    # x' - x - dt v' is member k's drift: 0 on member 0's rows, 0.5 on member 1's.
    x, v = rollouts.obs[..., 0], rollouts.obs[..., 1]
    drift = x[1:] - x[:-1] - DT * v[1:]
    torch.testing.assert_close(drift[:, members == 0], torch.zeros(5, 4), rtol=0, atol=1e-6)
    torch.testing.assert_close(drift[:, members == 1], torch.full((5, 4), 0.5), rtol=0, atol=1e-6)


def test_imagine_uses_each_members_own_policy_parameters_when_given():
    model, policy = PointMassEnsemble(2), small_policy()
    own = {name: p.detach().clone() for name, p in policy.named_parameters()}
    pushed = {**own, "mean_net.4.bias": own["mean_net.4.bias"] + 3.0}  # output bias +3
    members = torch.tensor([1, 0, 1, 0, 0, 1])
    rollouts = imagine(model, policy, start_states(6), members, 4, point_mass_reward,
                       ACTION_SCALE, params_per_member={0: own, 1: pushed}, deterministic=True)

    for t in range(4):
        for k, params in ((0, own), (1, pushed)):
            rows = members == k
            expected = policy.distribution(rollouts.obs[t, rows], params)
            torch.testing.assert_close(rollouts.actions[t, rows], expected.mean)
            torch.testing.assert_close(rollouts.log_probs[t, rows],
                                       expected.log_prob(rollouts.actions[t, rows]))
    assert (rollouts.actions[:, members == 1] > 2.0).all()
    assert (rollouts.actions[:, members == 0].abs() < 1.0).all()
    with pytest.raises(ValueError, match="no parameters for members"):
        imagine(model, policy, start_states(6), members, 4, point_mass_reward, ACTION_SCALE,
                params_per_member={0: own})


def test_imagine_is_reproducible_with_a_seeded_generator():
    model, policy = PointMassEnsemble(2), small_policy()
    runs = [imagine(model, policy, start_states(4), torch.tensor([0, 1, 0, 1]), 6,
                    point_mass_reward, ACTION_SCALE, generator=torch.Generator().manual_seed(7))
            for _ in range(2)]
    assert torch.equal(runs[0].actions, runs[1].actions)
    assert torch.equal(runs[0].rewards, runs[1].rewards)


# --- TRPO and MB-MPO's meta-gradient --------------------------------------------------------------


def test_a_trpo_update_keeps_the_measured_kl_within_the_trust_region():
    model, policy = PointMassEnsemble(2), small_policy(init_log_std=0.0)
    improver = METRPO(METRPOConfig(n_trajectories=64, horizon=15))
    _, batch = improver.sample(policy, model, start_states(64), point_mass_reward, ACTION_SCALE)
    old = copy.deepcopy(policy)
    cfg = TRPOConfig(max_kl=0.02)

    stats = trpo_step(policy, lambda _: (surrogate(policy, batch), mean_kl(policy, batch)), cfg)

    with torch.no_grad():
        before, after = old.distribution(batch.obs), policy.distribution(batch.obs)
        measured = gaussian_kl(before.mean, before.stddev, after.mean, after.stddev).mean()
        improved = float(surrogate(policy, batch)) - float(surrogate(old, batch))
    assert stats["accepted"] == 1.0
    assert 0.0 < float(measured) <= 1.5 * cfg.max_kl
    assert float(measured) > 0.1 * cfg.max_kl  # the step used the trust region, not a sliver
    assert improved > 0.0


def test_the_mbmpo_meta_gradient_matches_finite_differences():
    torch.manual_seed(3)
    policy = GaussianMLPPolicy(obs_dim=2, act_dim=1, hidden_sizes=(3,)).double()
    model, cfg = PointMassEnsemble(2, drift=(0.0, 0.05)), MBMPOConfig(horizon=6)
    members = torch.tensor([0] * 5 + [1] * 5)
    starts, gen, inner_lr = start_states(10, dtype=torch.float64), torch.Generator(), 0.5
    gen.manual_seed(0)
    # Fixed samples: pre-adaptation rollouts with theta, post-adaptation with each theta_k'.
    pre_rollouts = imagine(model, policy, starts, members, 6, point_mass_reward, ACTION_SCALE,
                           generator=gen)
    pre = [[to_batch(policy, pre_rollouts.select(members == k), cfg)] for k in (0, 1)]
    theta = dict(policy.named_parameters())
    adapted = {k: adapt(policy, theta, pre[k], inner_lr, create_graph=False) for k in (0, 1)}
    post_rollouts = imagine(model, policy, starts, members, 6, point_mass_reward, ACTION_SCALE,
                            params_per_member=adapted, generator=gen)
    post = [to_batch(policy, post_rollouts.select(members == k), cfg, adapted[k]) for k in (0, 1)]
    params = list(policy.parameters())

    def objective() -> torch.Tensor:
        return meta_objective(policy, pre, post, inner_lr)[0]

    meta_grad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(objective(), params)])
    flat = torch.nn.utils.parameters_to_vector(params).detach().clone()
    numeric, eps = torch.zeros_like(flat), 1e-6
    for i, basis in enumerate(torch.eye(flat.numel(), dtype=flat.dtype)):
        values = []
        for sign in (1.0, -1.0):
            with torch.no_grad():
                torch.nn.utils.vector_to_parameters(flat + sign * eps * basis, params)
            values.append(float(objective().detach()))
        numeric[i] = (values[0] - values[1]) / (2 * eps)
    with torch.no_grad():
        torch.nn.utils.vector_to_parameters(flat, params)

    torch.testing.assert_close(meta_grad, numeric, rtol=1e-5, atol=1e-7)
    # The first-order approximation (no Hessian through the inner step) is measurably different,
    # so this test sees the second-order term.
    first_order = sum(_first_order_grad(policy, post[k], adapted[k]) for k in (0, 1)) / 2
    assert (first_order - numeric).norm() > 0.1 * numeric.norm()  # 27% on this seed


def _first_order_grad(policy, batch, adapted):
    """The gradient of the post-adaptation surrogate w.r.t. theta_k' itself (first-order MAML)."""
    leaves = {n: p.detach().requires_grad_() for n, p in adapted.items()}
    grads = torch.autograd.grad(surrogate(policy, batch, leaves), list(leaves.values()))
    return torch.cat([g.reshape(-1) for g in grads])


def test_mbmpo_adapted_params_are_one_inner_step_away_and_drive_act():
    model, policy = PointMassEnsemble(2), small_policy()
    improver = MBMPO(MBMPOConfig(rollouts_per_member=16, horizon=10, inner_lr=0.1))
    adapted = improver.adapted_params(policy, model, 1, start_states(16), point_mass_reward,
                                      ACTION_SCALE)
    assert set(adapted) == {name for name, _ in policy.named_parameters()}
    moved = sum(float((adapted[n] - p.detach()).abs().sum()) for n, p in policy.named_parameters())
    assert moved > 0.0 and not any(t.requires_grad for t in adapted.values())
    obs = np.zeros((3, 2))
    assert not np.allclose(policy.act(obs, deterministic=True, params=adapted),
                           policy.act(obs, deterministic=True))


def test_mbmpo_with_two_inner_steps_on_three_members_takes_a_step_inside_the_trust_region():
    model, policy = PointMassEnsemble(3, drift=(0.0, 0.02, -0.02)), small_policy()
    cfg = MBMPOConfig(rollouts_per_member=16, horizon=8, inner_steps=2, inner_lr=0.05)
    before = policy.get_flat_params()
    stats = MBMPO(cfg).step(policy, model, start_states(32), point_mass_reward, ACTION_SCALE)
    assert stats["accepted"] == 1.0 and 0.0 < stats["kl"] <= cfg.max_kl
    assert stats["loss_after"] < stats["loss_before"]
    assert not np.array_equal(policy.get_flat_params(), before)


def test_improver_configs_have_the_reference_defaults_and_refuse_nonsense():
    mbmpo, ppo = MBMPOConfig(), MEPPOConfig()
    assert (mbmpo.inner_lr, mbmpo.inner_steps, mbmpo.max_kl) == (1e-3, 1, 0.03)  # tuned KL
    assert (mbmpo.gamma, mbmpo.gae_lambda, METRPOConfig().gae_lambda) == (0.99, 1.0, 1.0)
    assert (ppo.clip, ppo.gae_lambda) == (0.2, 0.95)
    for bad in ({"inner_lr": 0.0}, {"max_kl": -0.01}, {"gamma": 1.5}, {"inner_stpes": 2}):
        with pytest.raises(ValidationError):
            MBMPOConfig(**bad)


# --- learning on the point mass -------------------------------------------------------------------


def imagined_return(policy: GaussianMLPPolicy, model: PointMassEnsemble, horizon: int) -> float:
    """Mean return of 400 trajectories from fixed starts with fixed noise (common numbers)."""
    members = torch.zeros(400, dtype=torch.long)
    rollouts = imagine(model, policy, start_states(400, seed=99), members, horizon,
                       point_mass_reward, ACTION_SCALE, generator=torch.Generator().manual_seed(5))
    return float(rollouts.returns.mean())


@pytest.mark.parametrize("name", ["MB-MPO", "ME-TRPO", "ME-PPO"])
def test_each_improver_clearly_improves_the_imagined_return_on_the_point_mass(name):
    horizon, iterations = 20, 15
    model, policy = PointMassEnsemble(2), small_policy(seed=1)
    # A wider trust region / a larger Adam step than the defaults, to learn within 15 steps.
    improver = {
        "MB-MPO": lambda: MBMPO(MBMPOConfig(horizon=horizon, rollouts_per_member=50,
                                            max_kl=0.05)),
        "ME-TRPO": lambda: METRPO(METRPOConfig(horizon=horizon, n_trajectories=100,
                                               max_kl=0.05)),
        "ME-PPO": lambda: MEPPO(MEPPOConfig(horizon=horizon, n_trajectories=100, lr=3e-3,
                                            minibatch_size=500)),
    }[name]()
    starts = start_states(256, seed=2)
    before = imagined_return(policy, model, horizon)
    for _ in range(iterations):
        stats = improver.step(policy, model, starts, point_mass_reward, ACTION_SCALE)
        assert all(math.isfinite(v) for v in stats.values()), stats
    after = imagined_return(policy, model, horizon)
    print(f"{name}: imagined return {before:.1f} -> {after:.1f}")
    # Standing still earns ~30 here; reaching the target (within 1 cm: ~9 per step) and holding
    # it earns up to ~230. Every improver gets past 130 in 15 steps on this seed.
    assert after > before + 60.0, (before, after)
