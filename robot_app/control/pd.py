"""A joint-space PD controller with gains from the arm's inertia, for scripted motion and
physical resets. Its torques are policy outputs like any other: they pass the safety layer.

    tau = Kp (q_goal - q) - Kd qd,  Kp = I w^2,  Kd = max(2 I w - b, 0)   [N·m]

I is the diagonal of the joint-space inertia at the task's initial configuration (kg·m², from
the MuJoCo model of the task), b the URDF joint damping, w the bandwidth (rad/s): a critically
damped response that stays stable at a 10 Hz zero-order hold for w around 4 rad/s.
"""

from __future__ import annotations

import functools

import numpy as np

from robot_app.tasks import Task
from robot_app.types import POINTS_SLICE, Q_SLICE, QD_SLICE


@functools.lru_cache(maxsize=16)
def _gains(task_json: str, bandwidth_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
    from robot_app.robot.sim import ArmSim

    task = Task.model_validate_json(task_json)
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    inertia = sim.joint_inertia()
    kp = inertia * bandwidth_rad_s**2
    kd = np.maximum(2.0 * inertia * bandwidth_rad_s - sim.joint_damping, 0.0)
    return kp, kd


class PDController:
    """Tracks joint waypoints (rad); advances when the object points are within `tolerance_m`."""

    def __init__(self, task: Task, waypoints, *, kinematics=None, bandwidth_rad_s: float = 4.0,
                 tolerance_m: float = 0.01) -> None:
        self.kp, self.kd = _gains(task.model_dump_json(), bandwidth_rad_s)
        self.limits = task.torque_limits
        self.waypoints = [np.asarray(w, dtype=float) for w in waypoints]
        self.kinematics, self.tolerance_m = kinematics, tolerance_m
        self.index = 0
        self._waypoint_points = ([kinematics.fk_points(w) for w in self.waypoints]
                                 if kinematics is not None else None)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        q, qd = observation[Q_SLICE], observation[QD_SLICE]
        if self._waypoint_points is not None:
            points = observation[POINTS_SLICE]
            while (self.index < len(self.waypoints) - 1 and
                   np.linalg.norm(self._waypoint_points[self.index] - points) < self.tolerance_m):
                self.index += 1
        goal = self.waypoints[self.index]
        return np.clip(self.kp * (goal - q) - self.kd * qd, -self.limits, self.limits)
