"""The gymnasium environments: API conformance, safety on every step, the batched reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import robot_app.env  # noqa: F401  (registers the envs)
from robot_app.env import ENV_IDS, PR2Env
from robot_app.hal.base import BackendState
from robot_app.kinematics import target_points


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_each_registered_env_passes_the_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert env.observation_space.shape == (23,) and env.observation_space.dtype == np.float32
        assert env.action_space.shape == (7,)
        np.testing.assert_allclose(env.action_space.high, env.unwrapped.task.torque_limits)
    finally:
        env.close()


def test_a_step_reports_distance_success_the_torque_sent_and_the_safety_report():
    env = PR2Env("reach")
    observation, info = env.reset(seed=0)
    assert set(info) >= {"distance", "is_success", "torque_sent", "safety", "robot_time"}
    observation, reward, terminated, truncated, info = env.step(np.full(7, 0.5, dtype=np.float32))
    assert np.isfinite(reward) and not terminated and not truncated
    np.testing.assert_allclose(info["torque_sent"], env.backend.sim.data.ctrl)
    assert info["distance"] == pytest.approx(
        np.linalg.norm(observation[14:] - target_points(env.task).ravel()), abs=1e-5)
    env.close()


def test_every_torque_that_reaches_the_simulated_arm_is_within_the_limits_and_rate_limit():
    env = PR2Env("shape_matching")
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    limits = env.safety.limits
    previous = np.zeros(7)
    wild = [np.nan, np.inf, -np.inf, 1e300, -1e300]
    for step in range(40):
        action = rng.normal(0, 50, 7)  # far outside the limits
        if step % 7 == 3:
            action[rng.integers(7)] = wild[step % len(wild)]
        env.step(action)
        if env.safety.faulted:
            env.clear_estop()
        applied = env.backend.sim.data.ctrl.copy()
        assert np.all(np.abs(applied) <= limits.torque_limit_nm + 1e-12)
        rate_bound = limits.torque_rate_limit_nm_per_s * limits.control_period_s + 1e-9
        assert np.all((np.abs(applied - previous) <= rate_bound) | (applied == 0.0))
        previous = applied
    env.close()


def test_a_nan_action_stops_the_arm_and_ends_the_episode():
    env = PR2Env("reach")
    env.reset(seed=2)
    env.step(np.full(7, 1.0))
    _, _, terminated, _, info = env.step(np.full(7, np.nan))
    assert terminated and info["safety"]["faulted"]
    np.testing.assert_array_equal(info["torque_sent"], np.zeros(7))
    np.testing.assert_array_equal(env.backend.sim.data.ctrl, np.zeros(7))
    env.reset(seed=3)  # a new episode clears a fault latch (not an e-stop)
    assert not env.safety.faulted
    env.close()


def test_an_estop_latches_across_resets_until_the_operator_clears_it():
    env = PR2Env("reach")
    env.reset(seed=4)
    env.loop.estop("test")
    _, _, terminated, _, info = env.step(np.full(7, 1.0))
    assert terminated and info["safety"]["estopped"]
    np.testing.assert_array_equal(env.backend.sim.data.ctrl, np.zeros(7))
    env.reset(seed=5)
    assert env.safety.estopped
    env.clear_estop()
    assert not env.safety.estopped
    env.close()


def test_the_episode_is_truncated_at_the_task_horizon():
    env = PR2Env("reach")
    env.reset(seed=6)
    horizon = env.task.control.horizon_steps
    for step in range(horizon):
        *_, truncated, info = env.step(np.zeros(7))
        assert truncated == (step == horizon - 1)
    assert info["robot_time"] == pytest.approx(horizon * env.task.control_period_s)
    env.close()


def test_the_reward_fn_scores_numpy_and_torch_batches_like_the_env_steps():
    env = PR2Env("lego_stacking")
    obs, _ = env.reset(seed=7)
    # within every joint's limit: the env scores the torque clipped to the limits, reward_fn
    # the torque it is given (the learners clip before they score, as the env does)
    action = 0.3 * env.task.torque_limits
    next_obs, reward, *_ = env.step(action)
    batch = env.reward_fn(np.stack([obs, obs]).astype(float), np.stack([action, action]),
                          np.stack([next_obs, next_obs]).astype(float))
    assert batch.shape == (2,)
    assert batch[0] == pytest.approx(reward, rel=1e-5)
    as_torch = env.reward_fn(torch.tensor(obs[None], dtype=torch.float64),
                             torch.tensor(action[None]), torch.tensor(next_obs[None], dtype=torch.float64))
    assert float(as_torch[0]) == pytest.approx(reward, rel=1e-5)
    env.close()


def test_a_physical_reset_moves_the_arm_back_through_the_safety_layer_taking_robot_time():
    env = PR2Env("reach", reset_mode="physical")
    env.reset(seed=8)
    for _ in range(10):
        env.step(np.array([3.0, -3.0, 1.0, 1.0, 0.5, 0.5, 0.5]))
    moved_away = np.max(np.abs(env.loop.last_state.q - env.task.initial_q))
    writes_before, time_before = env.backend.writes, env.loop.last_state.robot_time
    _, info = env.reset(options={"initial_q": env.task.initial_q})
    assert moved_away > 0.05
    # The move's robot time is reported, so learners can count resets in their robot time.
    assert info["reset_robot_time_s"] == pytest.approx(env.loop.last_state.robot_time - time_before,
                                                       abs=0.11)
    assert info["reset_robot_time_s"] > 0.1
    assert np.max(np.abs(env.loop.last_state.q - env.task.initial_q)) < 0.02
    assert env.backend.writes > writes_before  # it moved under command, not by teleport
    assert env.loop.last_state.robot_time > time_before
    assert env.backend.state == BackendState.ACTIVE
    env.close()


@pytest.mark.parametrize("noise", [-0.01, 0.51, float("nan"), True, "0.1"])
def test_a_bad_reset_noise_is_refused_before_the_arm_opens(noise):
    from robot_app.errors import ConfigError

    with pytest.raises(ConfigError, match="reset_noise_rad must be a number of rad in"):
        PR2Env("reach", reset_noise_rad=noise)


def test_the_reset_noise_can_be_set_per_arm_and_zero_starts_exactly_at_the_initial_pose():
    env = PR2Env("reach", reset_noise_rad=0.0)
    try:
        observation, _ = env.reset(seed=3)
        assert env.reset_noise_rad == 0.0
        np.testing.assert_array_equal(observation[:7], env.task.initial_q.astype(np.float32))
    finally:
        env.close()


# Where random exploration on shape matching left the arm (rad, from the task's start): the
# upper-arm roll spun 2.4 rad away and the forearm and fingers resting on the table. Computed
# torque clipped joint by joint pressed the forearm down there for the whole 10 s timeout.
EXPLORED_OFF_THE_TABLE_RAD = np.array([-0.32, 0.206, 2.422, 0.252, 0.08, 1.055, 0.651])


@pytest.mark.parametrize("task_name, start_offset", [
    ("reach", None),  # from the reach target: what every late, successful episode ends at
    ("shape_matching", EXPLORED_OFF_THE_TABLE_RAD),
])
def test_a_physical_reset_settles_well_inside_its_timeout_within_the_torque_limits(task_name,
                                                                                   start_offset):
    env = PR2Env(task_name, reset_mode="teleport")
    task = env.task
    start = (task.initial_q + start_offset if start_offset is not None
             else np.array(list(task.target.joint_positions.values())))
    env.reset(options={"initial_q": start})
    env.reset_mode = "physical"
    sent = []
    write = env.backend.write
    env.backend.write = lambda command: (sent.append(np.array(command.torques)), write(command))[1]
    _, info = env.reset(options={"initial_q": task.initial_q})
    env.close()
    # Robot time is simulated time (no CPU speed in it). A PD move at 10 Hz cannot beat the
    # shoulders' 1 rad/s (10 N·m against 10 N·m·s/rad of damping); the timeout is 10 s.
    assert 0.3 < info["reset_robot_time_s"] < 5.0
    assert np.max(np.abs(env.loop.last_state.q - task.initial_q)) < 0.02
    assert np.max(np.abs(env.loop.last_state.qd)) < 0.05
    assert sent and np.all(np.abs(np.array(sent)) <= task.torque_limits + 1e-9)


def test_stable_baselines3_ppo_runs_on_pr2_reach():
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    env = gym.make("robot_app/PR2Reach-v0")
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    # A logger with no outputs: sb3's default one leaves an empty /tmp/SB3-<date> folder per run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=128)
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    assert env.action_space.shape == action.shape
    assert model.num_timesteps >= 128
    env.close()


def test_gym_make_with_the_module_prefix_registers_the_envs_in_a_fresh_interpreter():
    import subprocess
    import sys

    code = ("import gymnasium as gym; e = gym.make('robot_app.env:robot_app/PR2LegoStacking-v0'); "
            "o, _ = e.reset(seed=0); print(o.shape)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "(23,)"


def test_a_simulated_state_never_goes_stale_while_the_process_waits_for_the_cpu():
    """MuJoCo's physics advances only on the loop's commands, so a state read 0.45 s ago (a
    descheduled process on a loaded machine) is still the arm's state: no stale-state zero
    torque, which made simulated runs depend on CPU load. A real arm's layer checks the age."""
    import time

    env = PR2Env("reach", pacing="fast")
    try:
        assert env.backend.physics_waits_for_commands and not env.safety.check_state_age
        env.reset(seed=0)
        time.sleep(1.5 * env.safety.limits.max_state_age_s)  # older than the CAN arm allows
        _, _, _, _, info = env.step(np.full(7, 0.5))
        assert info["safety"]["zero_reason"] == "" and np.any(info["torque_sent"] != 0)
        assert env.safety.counters["stale_states"] == 0
    finally:
        env.close()
