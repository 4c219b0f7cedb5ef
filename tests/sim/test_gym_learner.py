"""The model-based learner on a gymnasium env that is not ours (Reacher-v5, real MuJoCo)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from robot_app import cli
from robot_app.learning.gym_learner import (GymConfig, GymEnvError, action_bound,
                                            check_reward_fn, evaluate_saved, learn,
                                            reacher_v5_reward, resolve_reward_fn)
from robot_app.learning.dynamics import DynamicsConfig


@pytest.fixture
def reacher():
    env = gym.make("Reacher-v5")
    yield env
    env.close()


def test_reacher_reward_reproduces_the_envs_reward(reacher):
    assert check_reward_fn(reacher, reacher_v5_reward, steps=300) < 1e-6


def test_a_wrong_reward_function_is_refused_before_learning(reacher):
    def with_the_v2_control_weight(obs, action, next_obs):  # Reacher-v2 weighted it 0.1
        return -torch.linalg.vector_norm(next_obs[..., 8:10], dim=-1) - 0.1 * (action ** 2).sum(-1)

    with pytest.raises(GymEnvError, match="does not reproduce the env's reward"):
        check_reward_fn(reacher, with_the_v2_control_weight)
    with pytest.raises(GymEnvError, match="does not reproduce"):  # NaN is a mismatch too
        check_reward_fn(reacher, lambda o, a, n: torch.full(o.shape[:1], float("nan")))


def test_a_reward_function_that_raises_is_reported(reacher):
    with pytest.raises(GymEnvError, match="reward function failed"):
        check_reward_fn(reacher, lambda o, a, n: o[..., 99])


def test_action_space_must_be_symmetric(reacher):
    assert np.allclose(action_bound(reacher), [1.0, 1.0])
    rescaled = gym.wrappers.RescaleAction(reacher, 0.0, 1.0)
    with pytest.raises(GymEnvError, match="symmetric about 0"):
        action_bound(rescaled)


def test_reward_lookup():
    assert resolve_reward_fn("Reacher-v5") is reacher_v5_reward
    assert resolve_reward_fn("Reacher-v5", "robot_app.learning.gym_learner:reacher_v5_reward") \
        is reacher_v5_reward
    with pytest.raises(GymEnvError, match="no built-in reward function"):
        resolve_reward_fn("Hopper-v5")
    with pytest.raises(GymEnvError, match="module:function"):
        resolve_reward_fn("Hopper-v5", "nocolon")
    with pytest.raises(GymEnvError, match="cannot import"):
        resolve_reward_fn("Hopper-v5", "robot_app.nowhere:fn")


def test_unknown_env_is_a_clear_error():
    with pytest.raises(GymEnvError, match="cannot make gymnasium env 'Reacher-v99'"):
        learn("Reacher-v99", reacher_v5_reward)


def test_a_short_run_learns_and_saves(tmp_path):
    config = GymConfig(env_steps=300, rollouts_per_iteration=3, max_epochs=5, policy_steps=2,
                       eval_episodes=2, dynamics=DynamicsConfig(hidden_sizes=(64, 64)))
    seen = []
    history = learn("Reacher-v5", reacher_v5_reward, config, out=tmp_path, on_iteration=seen.append)
    assert seen == history and len(history) == 2  # 150 env steps per iteration (3 x 50)
    assert [h.env_steps for h in history] == [150, 300]
    for h in history:
        assert np.isfinite([h.train_return, h.eval_return, h.model_val_loss,
                            h.imagined_return]).all()
        assert -200 < h.eval_return < 0  # Reacher's reward is a negative distance and effort
    saved = json.loads((tmp_path / "history.json").read_text())
    assert saved["env"] == "Reacher-v5" and len(saved["iterations"]) == 2
    checkpoint = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert checkpoint["task"] == "Reacher-v5"
    # MB-MPO saves the adaptation it acts with next to the meta-policy, and they differ
    assert checkpoint["deployed_theta"].shape == checkpoint["theta"].shape
    assert not torch.equal(checkpoint["deployed_theta"], checkpoint["theta"])
    returns = evaluate_saved(tmp_path, episodes=3)
    assert len(returns) == 3 and all(-200 < r < 0 for r in returns)
    assert evaluate_saved(tmp_path, episodes=3) == returns  # fixed reset seeds


def test_cli_refuses_bad_input_clearly(capsys):
    assert cli.main(["gym", "Hopper-v5"]) == cli.EXIT_BAD_INPUT
    assert "no built-in reward function for 'Hopper-v5'" in capsys.readouterr().err
    assert cli.main(["gym", "Reacher-v99"]) == cli.EXIT_BAD_INPUT
    assert "unknown gymnasium env 'Reacher-v99'; did you mean Reacher-v2, Reacher-v4, Reacher-v5" \
        in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["gym", "Reacher-v5", "--env-steps", "0"])
    assert "must be > 0" in capsys.readouterr().err


def test_cli_runs_reacher(tmp_path, capsys):
    assert cli.main(["gym", "Reacher-v5", "--env-steps", "250", "--eval-episodes", "1",
                     "--out", str(tmp_path), "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["env_steps"] for line in lines] == [250]
    assert (tmp_path / "policy.pt").exists()


@pytest.mark.slow
def test_reacher_improves_over_the_first_iteration():
    """MB-MPO on Reacher-v5 over 3000 env steps (about 80 s): the deterministic policy's return
    rises from about -10 (the initial policy) towards SAC's converged -4 to -5."""
    history = learn("Reacher-v5", reacher_v5_reward, GymConfig(env_steps=3000))
    first, last = history[0].eval_return, np.mean([h.eval_return for h in history[-4:]])
    assert last > first + 2, [round(h.eval_return, 1) for h in history]
