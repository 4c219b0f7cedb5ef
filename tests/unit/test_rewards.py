"""Unit tests of robot_app.rewards: values, numpy/torch parity, broadcasting, shapes, weights."""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from robot_app.errors import ShapeError
from robot_app.rewards import (
    RewardWeights,
    distance,
    reward,
    reward_from_weights,
    reward_terms,
)
from robot_app.types import N_JOINTS, OBS_DIM, POINTS_SLICE, QD_SLICE

TARGET = np.array([[0.6, 0.1, 0.8], [0.7, 0.1, 0.8], [0.6, 0.2, 0.8]])  # m, base frame


def make_task(**weights: float) -> SimpleNamespace:
    return SimpleNamespace(target_points=TARGET, reward=RewardWeights(**weights))


def random_batch(rng: np.random.Generator, *leading: int) -> tuple[np.ndarray, ...]:
    obs = rng.normal(size=(*leading, OBS_DIM))
    action = rng.normal(size=(*leading, N_JOINTS))
    next_obs = rng.normal(size=(*leading, OBS_DIM))
    next_obs[..., POINTS_SLICE] = TARGET.reshape(9) + 0.1 * rng.normal(size=(*leading, 9))
    return obs, action, next_obs


def obs_at_target(offset: np.ndarray | None = None) -> np.ndarray:
    obs = np.zeros(OBS_DIM)
    obs[POINTS_SLICE] = TARGET.reshape(9) + (0.0 if offset is None else offset)
    return obs


def test_default_weights_are_the_seed_papers():
    weights = RewardWeights()
    assert (weights.w, weights.v, weights.alpha) == (1.0, 1.0, 1e-5)
    assert (weights.velocity_weight, weights.torque_weight) == (0.0, 0.0)
    assert weights.lateral_weight == 1.0


@pytest.mark.parametrize("field", ["w", "v", "alpha", "velocity_weight", "torque_weight",
                                   "lateral_weight"])
@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_weights_reject_negative_and_non_finite_values(field, bad):
    with pytest.raises(ValidationError, match=field):
        RewardWeights(**{field: bad})


@pytest.mark.parametrize("field", ["w", "v", "alpha", "lateral_weight"])
def test_distance_weights_reject_zero(field):
    with pytest.raises(ValidationError, match="> 0"):
        RewardWeights(**{field: 0.0})


def test_penalty_weights_accept_zero_and_positive_values():
    weights = RewardWeights(velocity_weight=0.0, torque_weight=2.5)
    assert (weights.velocity_weight, weights.torque_weight) == (0.0, 2.5)


def test_reward_at_the_target_is_minus_v_log_alpha():
    obs = obs_at_target()
    r = reward(obs, np.zeros(N_JOINTS), obs, make_task())
    assert r == pytest.approx(-math.log(1e-5), abs=1e-12)
    assert r == pytest.approx(11.5129, abs=1e-4)


def test_reward_at_a_known_distance_matches_the_formula():
    offset = np.zeros(9)
    offset[[0, 4]] = [0.03, 0.04]  # d = 0.05 m
    next_obs = obs_at_target(offset)
    task = make_task(w=2.0, v=0.5, alpha=1e-4)
    expected = -2.0 * 0.0025 - 0.5 * math.log(0.0025 + 1e-4)
    r = reward(next_obs, np.zeros(N_JOINTS), next_obs, task)
    assert r == pytest.approx(expected, abs=1e-12)
    assert distance(next_obs[POINTS_SLICE], TARGET.reshape(9)) == pytest.approx(0.05, abs=1e-12)


def test_distance_accepts_targets_as_three_by_three_or_nine():
    points = np.arange(18.0).reshape(2, 9)
    np.testing.assert_array_equal(distance(points, TARGET), distance(points, TARGET.reshape(9)))


@given(
    direction=st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9).filter(
        lambda x: np.linalg.norm(x) > 1e-3
    ),
    near=st.floats(0.0, 1.0),
    step=st.floats(1e-3, 1.0),
)
def test_reward_decreases_as_the_distance_grows(direction, near, step):
    unit = np.asarray(direction) / np.linalg.norm(direction)
    obs = np.stack([obs_at_target(near * unit), obs_at_target((near + step) * unit)])
    r = reward(obs, np.zeros((2, N_JOINTS)), obs, make_task())
    assert r[1] < r[0]


def test_velocity_and_torque_penalties_reduce_the_reward_by_exactly_their_cost():
    obs, action, next_obs = random_batch(np.random.default_rng(0), 16)
    base = reward(obs, action, next_obs, make_task())
    penalised = reward(obs, action, next_obs, make_task(velocity_weight=0.3, torque_weight=0.02))
    qd2 = (next_obs[..., QD_SLICE] ** 2).sum(-1)
    u2 = (action**2).sum(-1)
    np.testing.assert_allclose(base - penalised, 0.3 * qd2 + 0.02 * u2, rtol=1e-12, atol=1e-12)


def test_reward_terms_sum_to_the_reward_and_report_the_distance():
    obs, action, next_obs = random_batch(np.random.default_rng(1), 8)
    task = make_task(velocity_weight=0.1, torque_weight=0.01)
    terms = reward_terms(obs, action, next_obs, task)
    np.testing.assert_allclose(terms.reward, reward(obs, action, next_obs, task), atol=1e-12)
    np.testing.assert_allclose(terms.distance, distance(next_obs[..., POINTS_SLICE], TARGET))
    np.testing.assert_allclose(terms.torque_cost, 0.01 * (action**2).sum(-1), rtol=1e-12)


def test_task_reward_equals_reward_from_weights():
    obs, action, next_obs = random_batch(np.random.default_rng(2), 4)
    task = make_task(w=3.0)
    np.testing.assert_array_equal(
        reward(obs, action, next_obs, task),
        reward_from_weights(obs, action, next_obs, TARGET, task.reward),
    )


def test_lateral_weight_scales_only_the_error_across_base_z_in_the_cost():
    task, lateral = make_task(), make_task(lateral_weight=3.0)
    across = np.zeros(9)
    across[[0, 4, 6]] = [0.002, -0.001, 0.004]  # x of point 0, y of point 1, x of point 2 (m)
    along = np.zeros(9)
    along[[2, 5, 8]] = [0.04, 0.04, 0.04]  # z of each point (m): 4 cm above the target
    zero_u = np.zeros(N_JOINTS)
    for offset, same_as in ((across, 3.0 * across), (along, along), (across + along,
                                                                    3.0 * across + along)):
        obs = obs_at_target(offset)
        assert reward(obs, zero_u, obs, lateral) == pytest.approx(
            reward(obs_at_target(same_as), zero_u, obs_at_target(same_as), task), abs=1e-12)
        # The distance reported (and judged against the threshold) stays the plain one.
        assert reward_terms(obs, zero_u, obs, lateral).distance == pytest.approx(
            np.linalg.norm(offset), abs=1e-15)


def test_numpy_and_torch_agree_with_a_lateral_weight():
    obs, action, next_obs = random_batch(np.random.default_rng(7), 64)
    task = make_task(lateral_weight=2.5, torque_weight=0.05)
    expected = reward(obs, action, next_obs, task)
    got = reward(*(torch.from_numpy(a) for a in (obs, action, next_obs)), task)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-12)
    np32 = reward(*(a.astype(np.float32) for a in (obs, action, next_obs)), task)
    assert np32.dtype == np.float32
    np.testing.assert_allclose(np32, expected, rtol=1e-4, atol=1e-4)


def test_numpy_and_torch_agree_in_float64():
    obs, action, next_obs = random_batch(np.random.default_rng(3), 64)
    task = make_task(velocity_weight=0.2, torque_weight=0.05)
    expected = reward(obs, action, next_obs, task)
    got = reward(*(torch.from_numpy(a) for a in (obs, action, next_obs)), task)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-12)


def test_numpy_and_torch_agree_closely_in_float32():
    obs, action, next_obs = random_batch(np.random.default_rng(4), 64)
    task = make_task(velocity_weight=0.2, torque_weight=0.05)
    expected = reward(obs, action, next_obs, task)
    got32 = reward(*(torch.from_numpy(a).float() for a in (obs, action, next_obs)), task)
    np32 = reward(*(a.astype(np.float32) for a in (obs, action, next_obs)), task)
    assert got32.dtype == torch.float32 and np32.dtype == np.float32
    np.testing.assert_allclose(got32.numpy(), expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np32, got32.numpy(), rtol=1e-5, atol=1e-5)


def test_integer_numpy_input_is_computed_in_float64():
    obs = np.zeros(OBS_DIM, dtype=np.int64)
    r = reward(obs, np.zeros(N_JOINTS, dtype=np.int64), obs, make_task())
    assert np.asarray(r).dtype == np.float64


def test_reward_broadcasts_over_leading_dimensions():
    obs, action, next_obs = random_batch(np.random.default_rng(5), 3, 5)  # (N, T, ...)
    task = make_task(torque_weight=0.1)
    r = reward(obs, action, next_obs, task)
    assert r.shape == (3, 5)
    np.testing.assert_allclose(r[2, 4], reward(obs[2, 4], action[2, 4], next_obs[2, 4], task))
    shared_action = reward(obs, action[0, 0], next_obs, task)  # one action for all
    assert shared_action.shape == (3, 5)
    single = reward(obs[1, 2], action[0, 0], next_obs[1, 2], task)
    np.testing.assert_allclose(shared_action[1, 2], single)
    assert reward(obs, action[0, 0], next_obs[0, 0], task).shape == (3, 5)  # obs sets the batch


def test_torch_reward_gives_finite_gradients_wrt_action_and_next_obs():
    obs, action, next_obs = random_batch(np.random.default_rng(6), 4, 3)
    next_obs[0, 0, POINTS_SLICE] = TARGET.reshape(9)  # d = 0 exactly: still a finite gradient
    action_t = torch.tensor(action, requires_grad=True)
    next_obs_t = torch.tensor(next_obs, requires_grad=True)
    task = make_task(velocity_weight=0.1, torque_weight=0.1)
    reward(torch.tensor(obs), action_t, next_obs_t, task).sum().backward()
    assert torch.isfinite(action_t.grad).all() and torch.isfinite(next_obs_t.grad).all()
    torch.testing.assert_close(action_t.grad, -0.2 * action_t.detach())
    assert next_obs_t.grad[..., POINTS_SLICE].abs().sum() > 0


def test_nan_inputs_propagate_instead_of_being_masked():
    obs, action, next_obs = random_batch(np.random.default_rng(7), 3)
    next_obs[1, POINTS_SLICE.start] = np.nan
    r = reward(obs, action, next_obs, make_task())
    assert np.isnan(r[1]) and np.isfinite(r[[0, 2]]).all()


LAYOUT = "7 q, 7 qd, 9 points"
TORQUES = "7 joint torques, N·m"


@pytest.mark.parametrize(
    ("index", "shape", "message"),
    [
        (2, (5, 22), f"next_obs must have trailing dimension 23 ({LAYOUT}), got shape (5, 22)"),
        (0, (5, 24), f"obs must have trailing dimension 23 ({LAYOUT}), got shape (5, 24)"),
        (1, (5, 6), f"action must have trailing dimension 7 ({TORQUES}), got shape (5, 6)"),
        (1, (), f"action must have trailing dimension 7 ({TORQUES}), got shape ()"),
    ],
)
def test_wrong_trailing_dimensions_raise_shape_error_naming_both_shapes(index, shape, message):
    arrays = [np.zeros((5, OBS_DIM)), np.zeros((5, N_JOINTS)), np.zeros((5, OBS_DIM))]
    arrays[index] = np.zeros(shape)
    with pytest.raises(ShapeError, match=re.escape(message)):
        reward(*arrays, make_task())
    with pytest.raises(ShapeError, match=re.escape(message)):
        reward(*(torch.from_numpy(a) for a in arrays), make_task())


def test_leading_dimensions_that_do_not_broadcast_raise_shape_error():
    with pytest.raises(ShapeError, match="do not broadcast"):
        reward(np.zeros((4, OBS_DIM)), np.zeros((3, N_JOINTS)), np.zeros((4, OBS_DIM)), make_task())


def test_wrong_target_shape_raises_shape_error():
    task = SimpleNamespace(target_points=np.zeros((2, 3)), reward=RewardWeights())
    expected = r"target_points must have shape \(3, 3\).*got shape \(2, 3\)"
    with pytest.raises(ShapeError, match=expected):
        reward(np.zeros(OBS_DIM), np.zeros(N_JOINTS), np.zeros(OBS_DIM), task)
    with pytest.raises(ShapeError, match=r"points must have trailing dimension 9"):
        distance(np.zeros((2, 8)), TARGET)


def test_mixing_numpy_and_torch_inputs_raises_type_error_naming_them():
    expected = r"torch tensors \(action\) with non-tensors \(obs, next_obs\)"
    with pytest.raises(TypeError, match=expected):
        reward(np.zeros(OBS_DIM), torch.zeros(N_JOINTS), np.zeros(OBS_DIM), make_task())
    torch_targets = SimpleNamespace(target_points=torch.zeros(3, 3), reward=RewardWeights())
    with pytest.raises(TypeError, match="target_points is a torch tensor"):
        reward(np.zeros(OBS_DIM), np.zeros(N_JOINTS), np.zeros(OBS_DIM), torch_targets)


def _cost_at(offset: np.ndarray, task) -> float:
    obs = obs_at_target(offset)
    return float(reward(obs, np.zeros(N_JOINTS), obs, task))


@pytest.mark.parametrize("height_m, k_there", [(0.05, 10.0), (0.04, 10.0), (0.035, 5.5),
                                               (0.03, 1.0), (0.01, 1.0), (-0.002, 1.0)])
def test_fade_heights_apply_the_lateral_weight_in_full_above_high_and_not_below_low(
        height_m, k_there):
    plain = make_task()
    faded = make_task(lateral_weight=10.0, lateral_fade_heights_m=(0.03, 0.04))
    across = np.zeros(9)
    across[[0, 1]] = [0.002, -0.001]  # x, y of point 0 (m)
    along = np.zeros(9)
    along[[2, 5, 8]] = height_m  # every point `height_m` above its target (base z)
    # k between the heights is linear in the point's height: 1 + (10 - 1) * 0.5 at 35 mm.
    assert _cost_at(across + along, faded) == pytest.approx(
        _cost_at(k_there * across + along, plain), abs=1e-12)


def test_fade_heights_use_each_points_own_height():
    plain = make_task()
    faded = make_task(lateral_weight=4.0, lateral_fade_heights_m=(0.0, 0.01))
    offset = np.zeros(9)
    offset[[0, 2]] = [0.003, 0.02]   # point 0: 3 mm across, 20 mm up: k = 4
    offset[[3, 5]] = [0.003, 0.0]    # point 1: 3 mm across, at the target's height: k = 1
    offset[[7, 8]] = [0.003, 0.005]  # point 2: 3 mm across, 5 mm up: k = 2.5
    scaled = offset.copy()
    scaled[[0, 3, 7]] = [0.012, 0.003, 0.0075]
    assert _cost_at(offset, faded) == pytest.approx(_cost_at(scaled, plain), abs=1e-12)


def test_numpy_and_torch_agree_with_fade_heights_and_the_gradient_is_finite():
    obs, action, next_obs = random_batch(np.random.default_rng(11), 64)
    task = make_task(lateral_weight=6.0, lateral_fade_heights_m=(0.02, 0.05))
    expected = reward(obs, action, next_obs, task)
    tensors = [torch.from_numpy(a).requires_grad_(True) for a in (obs, action, next_obs)]
    got = reward(*tensors, task)
    np.testing.assert_allclose(got.detach().numpy(), expected, rtol=1e-12, atol=1e-12)
    got.sum().backward()
    assert torch.isfinite(tensors[2].grad).all() and tensors[2].grad.abs().sum() > 0


@pytest.mark.parametrize("bad, problem", [
    ((0.04, 0.03), "low < high"), ((0.03, 0.03), "low < high"), ((-0.01, 0.03), ">= 0"),
    ((0.0, float("inf")), "finite"), ((True, 0.04), "valid number"),
    (("0.03", 0.04), "valid number"), ((0.03,), "required"), ((0.01, 0.02, 0.03), "at most 2"),
])
def test_fade_heights_refuse_what_is_not_two_ordered_heights(bad, problem):
    with pytest.raises(ValidationError, match="lateral_fade_heights_m") as info:
        RewardWeights(lateral_weight=6.0, lateral_fade_heights_m=bad)
    assert problem in str(info.value)
