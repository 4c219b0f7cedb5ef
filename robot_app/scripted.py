"""A scripted (non-learned) episode per task: proof that each task is feasible at 10 Hz within
its torque limits and horizon, and the main job until the learner lands.

The controller tracks joint-space waypoints with a PD law whose gains come from the arm's
inertia at the start (critically damped at `bandwidth_rad_s`, minus the joint's own damping):
    tau = Kp (q_waypoint - q) - Kd qd,  Kp = I w^2,  Kd = max(2 I w - b, 0)   [N·m]
Insertion tasks approach from above along a vertical line of IK waypoints, so the peg or brick
enters straight down. Torques are clipped to the task's limits before they reach the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_app.kinematics import ArmKinematics
from robot_app.rewards import distance
from robot_app.sim import ArmSim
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
    max_abs_torque_nm: tuple[float, ...]


def waypoints(task: Task, kin: ArmKinematics) -> list[np.ndarray]:
    """Joint-space waypoints (rad): the target, or a vertical approach for insertion tasks."""
    if task.target_q is not None:
        return [task.target_q]
    path, q = [], task.initial_q
    for height in APPROACH_HEIGHTS_M:
        q, _ = kin.inverse_kinematics(task.target_points + [0.0, 0.0, height], q, tolerance_m=1e-6)
        path.append(q)
    return path


def run_scripted_episode(task: Task, *, seed: int | None = None,
                         bandwidth_rad_s: float = 4.0) -> EpisodeResult:
    """Run one episode from the task's initial configuration (plus reset noise if seeded)."""
    sim, kin = ArmSim(task), ArmKinematics.from_task(task)
    q0 = task.initial_q
    if seed is not None and task.initial.noise_rad > 0:
        noise = np.random.default_rng(seed).uniform(-1, 1, q0.shape) * task.initial.noise_rad
        q0 = np.clip(q0 + noise, kin.lower, kin.upper)
    sim.reset(q0)
    joint_inertia = sim.joint_inertia()  # kg·m²
    kp = joint_inertia * bandwidth_rad_s**2
    kd = np.maximum(2.0 * joint_inertia * bandwidth_rad_s - sim.joint_damping, 0.0)

    target = task.target_points.ravel()
    path, index = waypoints(task, kin), 0
    start = float(distance(sim.object_points(), target))
    max_torque = np.zeros(7)
    limits = task.torque_limits
    for _ in range(task.control.horizon_steps):
        while (index < len(path) - 1 and
               np.linalg.norm(kin.fk_points(path[index]) - sim.object_points()) < WAYPOINT_TOLERANCE_M):
            index += 1
        torque = np.clip(kp * (path[index] - sim.q) - kd * sim.qd, -limits, limits)
        sim.step(torque)
        max_torque = np.maximum(max_torque, np.abs(torque))
    final = float(distance(sim.object_points(), target))
    return EpisodeResult(
        task=task.name,
        steps=task.control.horizon_steps,
        start_distance_m=start,
        final_distance_m=final,
        success=final < task.success_threshold_m,
        robot_time_s=task.control.horizon_steps * task.control_period_s,
        max_abs_torque_nm=tuple(float(x) for x in max_torque),
    )
