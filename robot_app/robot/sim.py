"""The MuJoCo arm of a task scene: joint-indexed access to one MjData, nothing else.

This is the physics core that the MuJoCo backend and the simulated CAN motor controllers
wrap; it does no safety checking of its own (the control stack's safety layer sits above it)
and only holds the torques it is given within the actuators' ctrlrange (±URDF effort, N·m).
"""

from __future__ import annotations

import mujoco
import numpy as np

from robot_app.errors import ShapeError
from robot_app.robot.scenes import load_scene_model
from robot_app.tasks import Task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS, N_POINTS


class ArmSim:
    """A task scene in MuJoCo with q, qd and torques in ARM_JOINT_NAMES order (rad, rad/s, N·m)."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.model = load_scene_model(task)
        self.data = mujoco.MjData(self.model)
        self._qpos = np.array([self.model.joint(n).qposadr[0] for n in ARM_JOINT_NAMES])
        self._qvel = np.array([self.model.joint(n).dofadr[0] for n in ARM_JOINT_NAMES])
        self._ctrl = np.array([self.model.actuator(n.removesuffix("_joint")).id
                               for n in ARM_JOINT_NAMES])
        self._object_sites = [self.model.site(f"object_point_{i}").id for i in range(N_POINTS)]
        self._target_sites = [self.model.site(f"target_point_{i}").id for i in range(N_POINTS)]
        period = task.control_period_s / self.model.opt.timestep
        self.substeps = int(round(period))
        if abs(period - self.substeps) > 1e-9 or self.substeps < 1:
            raise ShapeError(f"control period {task.control_period_s} s is not a whole number of "
                             f"{self.model.opt.timestep} s physics steps")

    def reset(self, q, qd=None) -> None:
        """Teleport to joint angles q (rad) and velocities qd (rad/s, default 0); zero torque."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos] = self._check(q, "q")
        self.data.qvel[self._qvel] = 0.0 if qd is None else self._check(qd, "qd")
        mujoco.mj_forward(self.model, self.data)

    def step(self, torques, n_steps: int | None = None) -> None:
        """Hold `torques` (N·m) for one control period, or for `n_steps` physics steps."""
        self.data.ctrl[self._ctrl] = self._check(torques, "torques")
        mujoco.mj_step(self.model, self.data, nstep=self.substeps if n_steps is None else n_steps)

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qpos].copy()

    @property
    def qd(self) -> np.ndarray:
        return self.data.qvel[self._qvel].copy()

    @property
    def applied_torques(self) -> np.ndarray:
        """Actuator forces actually applied (N·m), after MuJoCo's ctrlrange clamp."""
        return self.data.actuator_force[self._ctrl].copy()

    @property
    def joint_damping(self) -> np.ndarray:
        """Viscous joint damping from the URDF (N·m·s/rad)."""
        return self.model.dof_damping[self._qvel].copy()

    def joint_inertia(self) -> np.ndarray:
        """Diagonal of the joint-space mass matrix at the current state (kg·m²)."""
        full = np.empty((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full)
        return np.diag(full)[self._qvel].copy()

    def object_points(self) -> np.ndarray:
        """(9,) m, base frame: the object_point_0..2 sites."""
        return self.data.site_xpos[self._object_sites].ravel().copy()

    def target_points(self) -> np.ndarray:
        return self.data.site_xpos[self._target_sites].ravel().copy()

    def observation(self) -> np.ndarray:
        """23 numbers: q (rad), qd (rad/s), object points (m, base frame)."""
        return np.concatenate([self.q, self.qd, self.object_points()])

    @staticmethod
    def _check(values, what: str) -> np.ndarray:
        values = np.asarray(values, dtype=float)
        if values.shape != (N_JOINTS,):
            raise ShapeError(f"{what} must have shape (7,), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ShapeError(f"{what} contains NaN or inf: {values}")
        return values
