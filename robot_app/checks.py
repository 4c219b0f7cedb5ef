"""Static checks of a task: is its target reachable, how far is the start, does the scene load."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from robot_app.kinematics import ArmKinematics, target_points
from robot_app.rewards import distance
from robot_app.robot.sim import ArmSim
from robot_app.tasks import Task

REACH_TOLERANCE_M = 1e-3  # the targets count as reachable within this point distance


@dataclass(frozen=True)
class TaskReport:
    task: str
    target_reachable: bool
    ik_residual_m: float  # norm of the 9-vector error of the best IK solution
    ik_solution_rad: tuple[float, ...]
    start_distance_m: float
    success_threshold_m: float
    contacts_at_start: int  # contacts in the scene at the initial configuration

    def as_dict(self) -> dict:
        return asdict(self)


def solve_target_ik(task: Task, *, restarts: int = 20, seed: int = 0) -> tuple[np.ndarray, float]:
    """An in-limit joint configuration (rad) whose object points best match the targets.

    Damped least squares from the initial configuration, then from random in-limit starts;
    returns (q, residual in m).
    """
    kin = ArmKinematics.from_task(task)
    lower = np.where(np.isfinite(kin.lower), kin.lower, -np.pi)
    upper = np.where(np.isfinite(kin.upper), kin.upper, np.pi)
    rng = np.random.default_rng(seed)
    starts = [task.initial_q] + [rng.uniform(lower, upper) for _ in range(restarts)]
    best_q, best = task.initial_q, np.inf
    for start in starts:
        q, residual = kin.inverse_kinematics(target_points(task), start, tolerance_m=1e-6)
        if residual < best:
            best_q, best = q, residual
        if best < 1e-6:
            break
    return best_q, best


def check_task(task: Task) -> TaskReport:
    """Reachability, start distance and start contacts of a task (builds its scene)."""
    q, residual = solve_target_ik(task)
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    start = float(distance(sim.object_points(), target_points(task).ravel()))
    return TaskReport(
        task=task.name,
        target_reachable=residual <= REACH_TOLERANCE_M,
        ik_residual_m=residual,
        ik_solution_rad=tuple(float(x) for x in q),
        start_distance_m=start,
        success_threshold_m=task.success_threshold_m,
        contacts_at_start=int(sim.data.ncon),
    )
