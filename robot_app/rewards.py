"""The reward of the seed paper, as pure batched functions for real, simulated and imagined data.

    r = -w d_k^2 - v log(d_k^2 + alpha) - c_v |qd|^2 - c_u |u|^2

d (m) is the Euclidean norm of the 9-vector difference between the three object points of the
*next* observation and their targets (m, base frame), qd (rad/s) the next joint velocities and u
(N·m) the 7 commanded joint torques. d_k is d with each point's error across the base z axis (its
x and y components) scaled by the lateral weight k; the default k = 1 gives d_k = d, the seed
paper's reward. With lateral fade heights (low, high), a point's k applies in full while the
point is at least `high` above its target (base z) and fades linearly to 1 at `low` and below,
so that inside a hole, where the walls bound the lateral error, depth keeps its plain value (no
shipped task sets them: faded, the insertion tasks seated deeper and jammed more; docs/results.md
0.23). The log term pays for precision near the goal: at d = 0 the defaults give
r = -log(1e-5) = +11.51. The reported distance and every success criterion use d, never d_k.

One implementation serves numpy and torch. Torch tensors are computed with torch ops (dtype,
device and autograd kept; never converted to numpy); anything else with numpy, in the inputs'
float dtype (float64 for integer input). Leading dimensions broadcast like numpy. Non-finite
inputs are not masked: a NaN or inf anywhere in the inputs propagates into the reward.
"""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass
from typing import Annotated, Any, NamedTuple, Protocol

import numpy as np
from pydantic import AfterValidator, Strict, model_validator

from robot_app.config import FrozenModel, PositiveFloat
from robot_app.errors import ShapeError
from robot_app.types import N_JOINTS, N_POINTS, OBS_DIM, POINTS_SLICE, QD_SLICE

POINTS_DIM = 3 * N_POINTS  # 9 coordinates: 3 object points x (x, y, z)
_OBS_LAYOUT = f"{N_JOINTS} q, {N_JOINTS} qd, {POINTS_DIM} points"


def _non_negative(value: float) -> float:
    # Zero switches a penalty off on purpose; a negative or NaN weight is a config error.
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"must be a finite number >= 0, got {value!r}")
    return value


NonNegativeFloat = Annotated[float, AfterValidator(_non_negative)]
# Strict: a list of numbers in a task file, never booleans or strings read as numbers.
_Height = Annotated[float, Strict(), AfterValidator(_non_negative)]


class RewardWeights(FrozenModel):
    """Weights of the reward; the defaults are the seed paper's (no velocity or torque penalty)."""

    w: PositiveFloat = 1.0
    """Weight of the squared distance d^2 (1/m^2)."""
    v: PositiveFloat = 1.0
    """Weight of log(d^2 + alpha) (dimensionless)."""
    alpha: PositiveFloat = 1e-5
    """Offset inside the log (m^2); the smaller, the sharper the bonus for reaching d = 0."""
    velocity_weight: NonNegativeFloat = 0.0
    """c_v, weight of |qd|^2 of the next observation (1/(rad/s)^2); 0 turns the term off."""
    torque_weight: NonNegativeFloat = 0.0
    """c_u, weight of |u|^2 of the commanded torques (1/(N·m)^2); 0 turns the term off."""
    lateral_weight: PositiveFloat = 1.0
    """k (dimensionless): the scale of each point's x and y error (across base z) inside the
    distance cost. 1 is the plain distance. Above 1, for a task that inserts along base z, a
    millimetre off the insertion axis costs k times a millimetre of height, so the policy is
    paid to line up before it descends onto the face around the hole."""
    lateral_fade_heights_m: tuple[_Height, _Height] | None = None
    """(low, high) m, heights of a point above its target along base z, 0 <= low < high: k
    applies in full at `high` and above, fades linearly to 1 at `low` and below. For an insertion
    task, `high` at the hole's mouth: a point inside the hole cannot stray further off the axis
    than the clearance, so k there only makes depth worth less. None: k at every height."""

    @model_validator(mode="after")
    def _fade_heights_ordered(self) -> RewardWeights:
        if self.lateral_fade_heights_m is not None:
            low, high = self.lateral_fade_heights_m
            if not low < high:
                raise ValueError(
                    f"lateral_fade_heights_m must be [low, high] with low < high (m above the "
                    f"target), got [{low}, {high}]")
        return self


class RewardTask(Protocol):
    """What `reward` needs of a task: the targets and the weights."""

    target_points: Any  # (3, 3) m, base frame; row i is the target of object point i
    reward: RewardWeights


@dataclass(frozen=True)
class TaskReward:
    """A RewardTask: a task's targets (3, 3) m, base frame, and its reward weights
    (robot_app.kinematics.task_reward builds it from a Task)."""

    target_points: np.ndarray
    reward: RewardWeights


class RewardTerms(NamedTuple):
    """The separate terms of the reward, each of shape (...,), for logging."""

    distance: Any  # d (m)
    distance_cost: Any  # w d_k^2 + v log(d_k^2 + alpha); negative near the goal
    velocity_cost: Any  # c_v |qd|^2
    torque_cost: Any  # c_u |u|^2

    @property
    def reward(self) -> Any:
        """r = -(distance_cost + velocity_cost + torque_cost)."""
        return -(self.distance_cost + self.velocity_cost + self.torque_cost)


def _as_arrays(named: dict[str, Any]) -> tuple[list[Any], Any]:
    """The inputs in one float dtype, and the array module (`torch` or `numpy`) to compute with.

    Raises TypeError if torch tensors and non-tensors are mixed.
    """
    torch = sys.modules.get("torch")  # no tensor can exist unless torch has been imported
    is_tensor = {n: torch is not None and isinstance(a, torch.Tensor) for n, a in named.items()}
    if any(is_tensor.values()) and not all(is_tensor.values()):
        tensors = ", ".join(name for name, flag in is_tensor.items() if flag)
        others = ", ".join(name for name, flag in is_tensor.items() if not flag)
        raise TypeError(
            f"reward inputs mix torch tensors ({tensors}) with non-tensors ({others}); "
            "pass all of them as torch tensors or all as numpy arrays"
        )
    if torch is not None and all(is_tensor.values()):
        dtype = functools.reduce(torch.promote_types, (a.dtype for a in named.values()))
        dtype = dtype if dtype.is_floating_point else torch.get_default_dtype()
        return [a.to(dtype) for a in named.values()], torch
    arrays = [np.asarray(a) for a in named.values()]
    dtype = np.result_type(*arrays)
    dtype = dtype if np.issubdtype(dtype, np.floating) else np.dtype(np.float64)
    return [a.astype(dtype, copy=False) for a in arrays], np


def _check_trailing(name: str, array: Any, size: int, layout: str) -> None:
    if array.ndim < 1 or array.shape[-1] != size:
        raise ShapeError(
            f"{name} must have trailing dimension {size} ({layout}), got shape {tuple(array.shape)}"
        )


def _target_like(target_points: Any, like: Any, xp: Any) -> Any:
    """The targets as a (9,) array of `like`'s dtype and device; raises ShapeError, TypeError."""
    if xp is np:
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(target_points, torch.Tensor):
            raise TypeError("target_points is a torch tensor but the other inputs are not")
        target = np.asarray(target_points, dtype=like.dtype)
    else:
        target = xp.as_tensor(target_points, dtype=like.dtype, device=like.device)
    if tuple(target.shape) not in ((N_POINTS, 3), (POINTS_DIM,)):
        raise ShapeError(
            f"target_points must have shape ({N_POINTS}, 3) or ({POINTS_DIM},) "
            f"(m, base frame), got shape {tuple(target.shape)}"
        )
    return target.reshape(POINTS_DIM)


def _distance_cost_squared(error: Any, weights: RewardWeights, xp: Any) -> Any:
    """d_k^2 (...,) m^2 of the point errors (..., 9) m, base frame (see the module docstring)."""
    lateral2 = error[..., 0::3] ** 2 + error[..., 1::3] ** 2  # (..., 3) per point, across base z
    height = error[..., 2::3]  # (..., 3) m above the target, along base z
    k = weights.lateral_weight
    if weights.lateral_fade_heights_m is not None:
        low, high = weights.lateral_fade_heights_m
        k = 1.0 + (k - 1.0) * xp.clip((height - low) / (high - low), 0.0, 1.0)
    return (k * k * lateral2 + height * height).sum(-1)


def _squared_norm(x: Any) -> Any:
    return (x * x).sum(-1)


def distance(points: Any, target_points: Any) -> Any:
    """Euclidean distance (m) of the 9 point coordinates to their targets.

    points: (..., 9) m, base frame (3 points x (x, y, z)). target_points: (9,) or (3, 3) m.
    Returns (...,). Raises ShapeError on a wrong trailing shape, TypeError on mixed numpy/torch.
    """
    (points,), xp = _as_arrays({"points": points})
    _check_trailing("points", points, POINTS_DIM, f"{N_POINTS} points x (x, y, z), m")
    return xp.sqrt(_squared_norm(points - _target_like(target_points, points, xp)))


def _terms(
    obs: Any, action: Any, next_obs: Any, target_points: Any, weights: RewardWeights
) -> RewardTerms:
    (obs, action, next_obs), xp = _as_arrays({"obs": obs, "action": action, "next_obs": next_obs})
    _check_trailing("obs", obs, OBS_DIM, _OBS_LAYOUT)
    _check_trailing("action", action, N_JOINTS, f"{N_JOINTS} joint torques, N·m")
    _check_trailing("next_obs", next_obs, OBS_DIM, _OBS_LAYOUT)
    leading = [tuple(a.shape[:-1]) for a in (obs, action, next_obs)]
    try:
        shape = tuple(np.broadcast_shapes(*leading))
    except ValueError:
        raise ShapeError(
            f"leading dimensions of obs {leading[0]}, action {leading[1]} and next_obs "
            f"{leading[2]} do not broadcast together"
        ) from None
    target = _target_like(target_points, next_obs, xp)
    error = next_obs[..., POINTS_SLICE] - target
    # d^2, not d: the gradient of sqrt is infinite at d = 0, that of d^2 is 0.
    d2 = _squared_norm(error)
    dk2 = d2 if weights.lateral_weight == 1.0 else _distance_cost_squared(error, weights, xp)
    terms = RewardTerms(
        distance=xp.sqrt(d2),
        distance_cost=weights.w * dk2 + weights.v * xp.log(dk2 + weights.alpha),
        velocity_cost=weights.velocity_weight * _squared_norm(next_obs[..., QD_SLICE]),
        torque_cost=weights.torque_weight * _squared_norm(action),
    )
    # obs takes no part in r, but its leading dimensions still shape the batch.
    return RewardTerms(*(t if t.shape == shape else xp.broadcast_to(t, shape) for t in terms))


def reward_from_weights(
    obs: Any, action: Any, next_obs: Any, target_points: Any, weights: RewardWeights
) -> Any:
    """The reward r (...,) of transitions obs --action--> next_obs.

    obs, next_obs: (..., 23) observations (7 q rad, 7 qd rad/s, 9 point coordinates m, base
    frame); action: (..., 7) joint torques (N·m); leading dimensions broadcast. target_points:
    (3, 3) or (9,) m, base frame. All numpy or all torch (then dtype, device and autograd are
    kept). Raises ShapeError on wrong shapes, TypeError on mixed numpy and torch inputs.
    """
    return _terms(obs, action, next_obs, target_points, weights).reward


def reward(obs: Any, action: Any, next_obs: Any, task: RewardTask) -> Any:
    """`reward_from_weights` with the targets and weights of `task` (see it for shapes)."""
    return reward_from_weights(obs, action, next_obs, task.target_points, task.reward)


def reward_terms(obs: Any, action: Any, next_obs: Any, task: RewardTask) -> RewardTerms:
    """The separate terms of `reward` (each (...,)); their `.reward` equals `reward(...)`."""
    return _terms(obs, action, next_obs, task.target_points, task.reward)
