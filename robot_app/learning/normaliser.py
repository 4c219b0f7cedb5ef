"""The policy's observation normaliser: per-feature mean and std, fixed once, from the first data.

    mean, std = policy_obs_stats(first_obs, task, "start_to_target")   # each (23,)

Fixed once because a moving normaliser would shift the trust region under the policy. Fitted to
what, is the question this module answers:

- "first_data" (the default): the first trajectory's observations alone. That trajectory is
  the untrained policy's random torques around the start pose, so a heavily damped joint
  hardly moves in it: on reach the shoulder pan's std came out at 0.026 rad, and the target,
  0.38 rad away, sat 5-15 std out (seeds 0-3), past the policy's +-10 std input clip
  (policy.OBS_CLIP) on seed 0.
- "start_to_target": the same first trajectory, plus as many states on the way from the start
  pose to the target: the joint-space straight line from the initial joint angles to the
  target's (the task's target angles, or inverse kinematics of its target points from the
  start), with the points by forward kinematics (Pinocchio). It only widens the joint-angle
  and point features (rad, m, base frame); the velocity features (rad/s) keep the first
  trajectory's statistics, since a path of poses says nothing about speed. Every state between
  the start and the target then lies within a few std (reach seed 0: the target pan at -2.2
  std instead of -15). Measured on reach seeds 0-3 (docs/results.md 0.10): no better than the
  default beyond the run-to-run spread, so it is an option (`robot-app run --obs-normalizer`).
- "target_log": the first trajectory's statistics for the joint features, and the object's
  points centred on their targets and scaled logarithmically (GaussianMLPPolicy: a negative
  std): z = sign(e) log(1 + |e| / 2 mm) for a point error e (m, base frame). A point 1 mm off
  its target is then 0.41 apart from one on it, where "first_data" puts lego's 1 mm at
  0.008-0.034 std (its points' std is 2.9-12 cm: the first trajectory flails over half a metre),
  and 12 cm off is 4.1, not past the input clip. Lego stacking's task file sets it: on seeds
  0-9 every run passed, median 170 s against 257 s (docs/results.md 0.27). A task file's
  `obs_normalizer` picks the kind; `robot-app run --obs-normalizer` overrides it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from robot_app.kinematics import ArmKinematics, target_points
from robot_app.tasks import Task
from robot_app.types import OBS_DIM, POINTS_SLICE, Q_SLICE

ObsNormalizer = Literal["start_to_target", "first_data", "target_log"]
OBS_NORMALIZERS: tuple[str, ...] = ObsNormalizer.__args__
STD_FLOOR = 1e-3  # added to every std (rad, rad/s, m): a feature that never moved stays finite
POINT_LOG_SCALE_M = 0.002  # "target_log": the point error (m) at which the scale turns logarithmic


def start_to_target_poses(task: Task, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n >= 2 evenly spaced poses from the task's initial joint angles to its target's:
    (q (n, 7) rad, points (n, 9) m in the base frame)."""
    kin = ArmKinematics.from_task(task)
    q_start = task.initial_q
    q_target = task.target_q
    if q_target is None:  # a pose target: the joint angles that reach it from the start
        q_target, _ = kin.inverse_kinematics(target_points(task), q_start, tolerance_m=1e-6)
    q = q_start + np.linspace(0.0, 1.0, max(n, 2))[:, None] * (q_target - q_start)
    return q, np.stack([kin.fk_points(qi).reshape(-1) for qi in q])


def policy_obs_stats(first_obs: np.ndarray, task: Task | None,
                     kind: ObsNormalizer = "first_data") -> tuple[np.ndarray, np.ndarray]:
    """(mean, std), each (23,) float64, of the policy's observation normaliser.

    first_obs (N, 23): the observations of the first data. task: the task (None, or kind
    "first_data": first_obs alone). Raises ValueError on an empty or wrongly shaped first_obs.
    """
    obs = np.asarray(first_obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != OBS_DIM or len(obs) == 0:
        raise ValueError(f"first_obs must have shape (N >= 1, {OBS_DIM}), got {obs.shape}")
    mean, std = obs.mean(0), obs.std(0)
    if kind == "start_to_target" and task is not None:
        q, points = start_to_target_poses(task, len(obs))
        for cols, path in ((Q_SLICE, q), (POINTS_SLICE, points)):
            both = np.concatenate([obs[:, cols], path])
            mean[cols], std[cols] = both.mean(0), both.std(0)
    elif kind == "target_log" and task is not None:
        std = std + STD_FLOOR
        mean[POINTS_SLICE] = target_points(task).reshape(-1)
        std[POINTS_SLICE] = -POINT_LOG_SCALE_M  # negative: logarithmic (GaussianMLPPolicy)
        return mean, std
    elif kind not in OBS_NORMALIZERS:
        raise ValueError(f"unknown obs normaliser {kind!r}: use one of {list(OBS_NORMALIZERS)}")
    return mean, std + STD_FLOOR
