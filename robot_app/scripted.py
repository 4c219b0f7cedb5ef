"""A scripted (non-learned) episode per task, run through the whole control stack (gymnasium
env -> control loop -> safety layer -> MuJoCo backend): proof that each task is feasible at
10 Hz within its torque limits and horizon, and the main job until the learner lands.

The policy is robot_app.control.pd.PDController tracking joint-space waypoints. Insertion tasks
approach from above along a vertical line of IK waypoints, so the peg or brick enters straight
down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_app.control.pd import PDController
from robot_app.kinematics import ArmKinematics, target_points
from robot_app.tasks import Task

APPROACH_HEIGHTS_M = (0.06, 0.05, 0.045, 0.04, 0.035, 0.03, 0.025, 0.02, 0.015, 0.01, 0.005, 0.0)
WAYPOINT_TOLERANCE_M = 0.01  # advance to the next waypoint within this point distance


@dataclass(frozen=True)
class EpisodeResult:
    task: str
    steps: int
    start_distance_m: float
    final_distance_m: float
    success: bool
    robot_time_s: float
    max_abs_torque_sent_nm: tuple[float, ...]
    safety_stages_acted: int  # ticks where the safety layer changed the command


def waypoints(task: Task, kin: ArmKinematics) -> list[np.ndarray]:
    """Joint-space waypoints (rad): the target, or a vertical approach for insertion tasks."""
    if task.target_q is not None:
        return [task.target_q]
    path, q = [], task.initial_q
    for height in APPROACH_HEIGHTS_M:
        q, _ = kin.inverse_kinematics(target_points(task) + [0.0, 0.0, height], q, tolerance_m=1e-6)
        path.append(q)
    return path


def run_scripted_episode(task: Task, *, seed: int | None = None, **env_kwargs) -> EpisodeResult:
    """One episode from the task's initial configuration (plus reset noise when seeded)."""
    from robot_app.env import PR2Env

    env = PR2Env(task, **env_kwargs)
    try:
        options = None if seed is not None else {"initial_q": task.initial_q}
        observation, info = env.reset(seed=seed, options=options)
        start = info["distance"]
        policy = PDController(task, waypoints(task, env.kinematics), kinematics=env.kinematics,
                              tolerance_m=WAYPOINT_TOLERANCE_M)
        max_torque, acted, steps = np.zeros(7), 0, 0
        done = False
        while not done:
            observation, _, terminated, truncated, info = env.step(policy(observation.astype(float)))
            max_torque = np.maximum(max_torque, np.abs(info["torque_sent"]))
            acted += bool(info["safety"]["stages"])
            steps += 1
            done = terminated or truncated
        return EpisodeResult(
            task=task.name, steps=steps, start_distance_m=start,
            final_distance_m=info["distance"], success=info["is_success"],
            robot_time_s=info["robot_time"],
            max_abs_torque_sent_nm=tuple(float(x) for x in max_torque),
            safety_stages_acted=acted)
    finally:
        env.close()
