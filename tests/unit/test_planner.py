"""The act-time planner (robot_app.learning.planner.PolicyMPPI) on a real, fitted ensemble of a
known system: the object points move by 0.02 m x (M a) per step for action a, nothing else
moves, so the best offset is known to point along M's row space toward the target."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robot_app import rewards
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.learning.planner import PlannerConfig, PolicyMPPI
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.types import N_JOINTS, OBS_DIM

STEP_M = 0.02  # points' motion per step per unit of M a (m)
RNG = np.random.default_rng(0)
M = RNG.normal(0.0, 1.0, (9, N_JOINTS)) / np.sqrt(N_JOINTS)
START = np.concatenate([np.zeros(2 * N_JOINTS), [0.6, 0.2, 0.7, 0.55, 0.2, 0.7, 0.6, 0.2, 0.75]])


def step(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    nxt = obs.copy()
    nxt[..., 14:] += STEP_M * np.clip(action, -1, 1) @ M.T
    return nxt


@pytest.fixture(scope="module")
def ensemble():
    """A 2-member (64, 64) ensemble fitted to 3000 transitions of `step` around START."""
    obs = START + np.concatenate([np.zeros((3000, 14)), RNG.normal(0, 0.05, (3000, 9))], 1)
    actions = RNG.uniform(-1, 1, (3000, N_JOINTS))
    buffer = TransitionBuffer(10_000, seed=0)
    buffer.add(obs, actions, step(obs, actions))
    trainer = EnsembleTrainer(DynamicsConfig(ensemble_size=2, hidden_sizes=(64, 64), seed=0,
                                             max_epochs_per_data=10_000, ema_weight=0.0))
    trainer.set_data(buffer)
    for _ in range(60):
        trainer.fit_one_epoch()
    model = trainer.model.eval()
    test_obs = torch.as_tensor(obs[:200], dtype=torch.float32)
    test_act = torch.as_tensor(actions[:200], dtype=torch.float32)
    with torch.no_grad():
        predicted = model.predict(test_obs, test_act, torch.zeros(200, dtype=torch.long)).numpy()
    error = np.abs(predicted - step(obs[:200], actions[:200])).max()
    assert error < 5e-3, f"the ensemble did not learn the system ({error * 1e3:.1f} mm)"
    return model


def reward_to(target_points: np.ndarray):
    task = rewards.TaskReward(target_points=target_points.reshape(3, 3),
                              reward=rewards.RewardWeights())
    return lambda obs, torque, nxt: rewards.reward(obs, torque, nxt, task)


def planner_for(ensemble, target_points, **config) -> PolicyMPPI:
    policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)  # its mean is ~0: it does not move the points
    return PolicyMPPI(policy, ensemble, reward_to(target_points), np.ones(N_JOINTS),
                      PlannerConfig(**config))


def test_the_planner_finds_the_offset_that_takes_the_points_to_the_target(ensemble):
    a_star = np.full(N_JOINTS, 0.3)
    target = START[14:] + 10 * STEP_M * (M @ a_star)  # 10 steps of a_star away
    planner = planner_for(ensemble, target)
    obs, d0 = START.copy(), np.linalg.norm(START[14:] - target)
    for _ in range(15):  # the real system, closed loop
        action = planner.act(obs)
        assert action.shape == (N_JOINTS,) and np.all(np.abs(action) <= 1.0)
        obs = step(obs, action)
    d = np.linalg.norm(obs[14:] - target)
    assert d < 0.25 * d0, (d, d0)
    # The policy alone stays where it started.
    alone = START.copy()
    for _ in range(15):
        alone = step(alone, planner.policy.act(alone, deterministic=True))
    assert np.linalg.norm(alone[14:] - target) > 0.9 * d0


def test_at_the_target_the_planner_leaves_the_policy_nearly_alone(ensemble):
    planner = planner_for(ensemble, START[14:].copy())
    policy_action = planner.policy.act(START, deterministic=True)
    action = planner.act(START)
    # Any offset moves the points off the target: the offset stays within the candidates' noise.
    assert np.abs(action - policy_action).max() < planner.config.noise


def test_reset_forgets_the_offset_and_a_seed_repeats_the_plan(ensemble):
    target = START[14:] + 0.1
    a, b = planner_for(ensemble, target, seed=3), planner_for(ensemble, target, seed=3)
    b.policy.load_state_dict(a.policy.state_dict())
    first = [a.act(START) for _ in range(3)]
    np.testing.assert_allclose(first, [b.act(START) for _ in range(3)])
    assert np.abs(a.offset.numpy()).max() > 0
    a.reset()
    assert not a.offset.any()


def test_bad_planner_settings_are_refused():
    for bad in ({"horizon": 0}, {"samples": 2}, {"noise": 0.0}, {"temperature": -1.0}):
        with pytest.raises(ValueError):
            PlannerConfig(**bad)
