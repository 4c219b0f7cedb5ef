"""The policy's observation normaliser (robot_app.learning.normaliser), with the shipped tasks'
real kinematics, and what an async run fixes it to."""

from __future__ import annotations

import numpy as np
import pytest

from robot_app.kinematics import ArmKinematics, target_points
import torch

from robot_app.learning.normaliser import (POINT_LOG_SCALE_M, STD_FLOOR, policy_obs_stats,
                                          start_to_target_poses)
from robot_app.learning.policy import OBS_CLIP, GaussianMLPPolicy
from robot_app.tasks import load_task
from robot_app.types import OBS_DIM, POINTS_SLICE, Q_SLICE, QD_SLICE


def first_trajectory_like(task, rng, n=30, spread_rad=0.02) -> np.ndarray:
    """n observations near the task's start pose, as the untrained policy's first trajectory
    gives on a heavily damped shoulder: angles within a few hundredths of a radian."""
    kin = ArmKinematics.from_task(task)
    q = task.initial_q + rng.normal(0.0, spread_rad, (n, 7))
    qd = rng.normal(0.0, 0.3, (n, 7))
    return np.stack([np.concatenate([qi, qdi, kin.fk_points(qi).reshape(-1)])
                     for qi, qdi in zip(q, qd)])


def target_obs(task) -> np.ndarray:
    kin = ArmKinematics.from_task(task)
    q = task.target_q
    if q is None:
        q, _ = kin.inverse_kinematics(target_points(task), task.initial_q, tolerance_m=1e-6)
    return np.concatenate([q, np.zeros(7), target_points(task).reshape(-1)])


def test_first_data_is_the_first_observations_own_statistics():
    task, obs = load_task("reach"), first_trajectory_like(load_task("reach"),
                                                          np.random.default_rng(0))
    mean, std = policy_obs_stats(obs, task, "first_data")
    np.testing.assert_allclose(mean, obs.mean(0))
    np.testing.assert_allclose(std, obs.std(0) + STD_FLOOR)


def test_on_reach_the_first_trajectory_alone_puts_the_target_past_the_policys_input_clip():
    """The defect start_to_target fixes: reach's target pan angle is 0.38 rad from its start,
    and the first trajectory's pan spread is hundredths of a radian."""
    task = load_task("reach")
    obs, goal = first_trajectory_like(task, np.random.default_rng(0)), target_obs(task)
    mean, std = policy_obs_stats(obs, task, "first_data")
    assert np.abs((goal - mean) / std)[Q_SLICE].max() > OBS_CLIP
    mean, std = policy_obs_stats(obs, task, "start_to_target")
    z = (goal - mean) / std
    assert np.abs(z[Q_SLICE]).max() < 3 and np.abs(z[POINTS_SLICE]).max() < 3
    # ... and the start stays inside too
    assert np.abs((obs - mean) / std)[:, Q_SLICE].max() < 3


@pytest.mark.parametrize("name", ["reach", "shape_matching", "lego_stacking"])
def test_the_path_runs_from_the_start_pose_to_the_target_and_leaves_velocities_alone(name):
    task = load_task(name)
    q, points = start_to_target_poses(task, 30)
    assert q.shape == (30, 7) and points.shape == (30, 9)
    np.testing.assert_allclose(q[0], task.initial_q)
    # A pose target (the insertion tasks) is reached by inverse kinematics from the start.
    np.testing.assert_allclose(points[-1], target_points(task).reshape(-1), atol=1e-5)
    obs = first_trajectory_like(task, np.random.default_rng(1))
    mean, std = policy_obs_stats(obs, task, "start_to_target")
    np.testing.assert_allclose(mean[QD_SLICE], obs.mean(0)[QD_SLICE])
    np.testing.assert_allclose(std[QD_SLICE], obs.std(0)[QD_SLICE] + STD_FLOOR)
    assert np.isfinite(mean).all() and (std >= STD_FLOOR).all()
    z = (target_obs(task) - mean) / std
    assert np.abs(z[Q_SLICE]).max() < 3 and np.abs(z[POINTS_SLICE]).max() < 3


def test_bad_first_data_or_kind_is_refused_with_the_shape_or_the_choices():
    task = load_task("reach")
    with pytest.raises(ValueError, match=rf"\(N >= 1, {OBS_DIM}\), got \(0, {OBS_DIM}\)"):
        policy_obs_stats(np.zeros((0, OBS_DIM)), task)
    with pytest.raises(ValueError, match="got \\(3, 7\\)"):
        policy_obs_stats(np.zeros((3, 7)), task)
    with pytest.raises(ValueError, match="'start_to_target', 'first_data', 'target_log'"):
        policy_obs_stats(np.zeros((3, OBS_DIM)), task, "running")  # type: ignore[arg-type]


def test_target_log_puts_the_points_on_their_targets_a_millimetre_apart_and_far_ones_inside():
    """lego: first_data leaves 1 mm at a few hundredths of a std; target_log centres the points
    on their targets on a log scale: 1 mm off is log(1.5) = 0.41 from on target, 12 cm off
    (the start) is log(61) = 4.1, inside the clip; the joint features are first_data's."""
    task = load_task("lego_stacking")
    rng = np.random.default_rng(2)
    obs = first_trajectory_like(task, rng, spread_rad=0.2)  # a flailing first trajectory
    first_mean, first_std = policy_obs_stats(obs, task, "first_data")
    mean, std = policy_obs_stats(obs, task, "target_log")
    for cols in (Q_SLICE, QD_SLICE):
        np.testing.assert_array_equal(mean[cols], first_mean[cols])
        np.testing.assert_array_equal(std[cols], first_std[cols])
    np.testing.assert_allclose(mean[POINTS_SLICE], target_points(task).reshape(-1))
    np.testing.assert_array_equal(std[POINTS_SLICE], -POINT_LOG_SCALE_M)

    goal = torch.as_tensor(target_obs(task))
    one_mm, twelve_cm = goal.clone(), goal.clone()
    one_mm[POINTS_SLICE.start] += 0.001  # point 0, x (m, base frame)
    twelve_cm[POINTS_SLICE][2::3] += 0.12  # every point 12 cm up (the start's height)
    coarse = GaussianMLPPolicy(obs_normalizer=(first_mean, first_std))
    assert float((coarse.normalise(one_mm) - coarse.normalise(goal)).abs().max()) < 0.05
    policy = GaussianMLPPolicy(obs_normalizer=(mean, std))
    at_goal = policy.normalise(goal)
    np.testing.assert_allclose(at_goal[POINTS_SLICE].numpy(), 0.0, atol=1e-4)
    apart = (policy.normalise(one_mm) - at_goal).numpy()
    assert apart[POINTS_SLICE.start] == pytest.approx(np.log1p(0.5), rel=1e-4)  # float32
    assert np.count_nonzero(apart) == 1
    np.testing.assert_allclose(policy.normalise(twelve_cm)[POINTS_SLICE][2::3].numpy(),
                               np.log1p(60.0), rtol=1e-5)
    assert np.log1p(60.0) < OBS_CLIP

    # The sign travels with the flat vector (what workers push) and the state dict.
    copy = GaussianMLPPolicy()
    copy.set_flat_params(policy.get_flat_params())
    np.testing.assert_array_equal(copy.obs_std.numpy(), policy.obs_std.numpy())
    np.testing.assert_array_equal(copy.normalise(one_mm).numpy(), policy.normalise(one_mm).numpy())
