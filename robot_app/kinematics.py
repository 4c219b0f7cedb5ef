"""Pinocchio kinematics of the PR2 left arm and the three points of the held object.

The reduced model keeps exactly the 7 left-arm joints; every other joint is locked at the
nominal pose of models/pr2/nominal_pose.toml (the same pose the MuJoCo model bakes in). The two
continuous roll joints have nq = 2 in Pinocchio (cos, sin); this module takes and returns plain
angles in rad, in ARM_JOINT_NAMES order. All positions are in the base frame (base_footprint).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from robot_app.errors import KinematicsError
from robot_app.rewards import TaskReward
from robot_app.robot.assets import nominal_pose
from robot_app.robot.urdf import arm_joint_limits, urdf_path
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS, N_POINTS

if TYPE_CHECKING:
    from robot_app.tasks import Task


@functools.cache
def _reduced_arm_model() -> pin.Model:
    """The PR2 with all joints but the 7 left-arm joints locked at the nominal pose."""
    full = pin.buildModelFromUrdf(str(urdf_path()))
    q_locked = pin.neutral(full)
    pose = nominal_pose()
    locked_ids = []
    for joint_id in range(1, full.njoints):
        name = full.names[joint_id]
        if name in ARM_JOINT_NAMES:
            continue
        joint = full.joints[joint_id]
        value = pose.get(name, 0.0)
        if joint.nq == 2:  # continuous joint: (cos, sin)
            q_locked[joint.idx_q : joint.idx_q + 2] = (np.cos(value), np.sin(value))
        else:
            q_locked[joint.idx_q] = value
        locked_ids.append(joint_id)
    reduced = pin.buildReducedModel(full, locked_ids, q_locked)
    if tuple(reduced.names[1:]) != ARM_JOINT_NAMES:
        raise KinematicsError(f"unexpected reduced joint order {tuple(reduced.names[1:])}")
    return reduced


def se3_from_xyz_rpy(xyz, rpy) -> pin.SE3:
    """Pose from a translation (m) and roll-pitch-yaw (rad, URDF convention: R = Rz Ry Rx)."""
    return pin.SE3(pin.rpy.rpyToMatrix(*np.asarray(rpy, float)), np.asarray(xyz, float))


class ArmKinematics:
    """FK and Jacobians of the held object's 3 points for the PR2 left arm.

    Args:
        parent_frame: URDF link the object is rigidly attached to (e.g. l_gripper_tool_frame).
        object_in_parent: pose of the object frame in the parent link's frame.
        object_points: (3, 3) m, the points in the object frame (row i = point i).
    """

    def __init__(self, parent_frame: str, object_in_parent: pin.SE3, object_points) -> None:
        model = _reduced_arm_model().copy()
        if not model.existFrame(parent_frame):
            raise KinematicsError(f"unknown frame {parent_frame!r}: use a link of pr2.urdf")
        points = np.asarray(object_points, dtype=float)
        if points.shape != (N_POINTS, 3) or not np.all(np.isfinite(points)):
            raise KinematicsError(f"object_points must be a finite (3, 3) array, got {points.shape}")
        parent = model.frames[model.getFrameId(parent_frame)]
        object_pose = parent.placement * object_in_parent  # object frame in the parent joint
        self._joint_id = parent.parentJoint
        self._point_frames = []
        for i, point in enumerate(points):
            placement = object_pose * pin.SE3(np.eye(3), point)
            frame = pin.Frame(f"object_point_{i}", parent.parentJoint, placement, pin.OP_FRAME)
            self._point_frames.append(model.addFrame(frame))
        # The points in the parent joint's frame, (3, 3): FK then needs one joint placement.
        self._points_in_joint = np.array([object_pose.act(p) for p in points])
        self.model = model
        self.data = model.createData()
        self.object_points = points
        # Index maps from the 7 angles to Pinocchio's nq = 9 vector (cos, sin for continuous).
        self._angle_cols, self._cos_cols, self._sin_cols, self._plain_q, self._plain_cols = (
            [], [], [], [], [])
        for column, joint_id in enumerate(range(1, model.njoints)):
            joint = model.joints[joint_id]
            if joint.nq == 2:
                self._cos_cols.append(joint.idx_q)
                self._sin_cols.append(joint.idx_q + 1)
                self._angle_cols.append(column)
            else:
                self._plain_q.append(joint.idx_q)
                self._plain_cols.append(column)
        limits = arm_joint_limits()
        self.lower = np.array([limits[n].lower for n in ARM_JOINT_NAMES])
        self.upper = np.array([limits[n].upper for n in ARM_JOINT_NAMES])

    @classmethod
    def from_task(cls, task: Task) -> ArmKinematics:
        obj = task.object
        return cls(obj.parent_frame, se3_from_xyz_rpy(obj.offset_xyz, obj.offset_rpy), obj.points)

    def _pin_configurations(self, q: np.ndarray) -> np.ndarray:
        """(N, 7) angles (rad) -> (N, 9) Pinocchio configurations."""
        out = np.empty((q.shape[0], self.model.nq))
        out[:, self._plain_q] = q[:, self._plain_cols]
        out[:, self._cos_cols] = np.cos(q[:, self._angle_cols])
        out[:, self._sin_cols] = np.sin(q[:, self._angle_cols])
        return out

    @staticmethod
    def _check_q(q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (N_JOINTS,) or q.ndim not in (1, 2):
            raise KinematicsError(f"q must have shape (7,) or (N, 7) rad, got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise KinematicsError("q contains NaN or inf; joint angles must be finite (rad)")
        return q

    def fk_points(self, q) -> np.ndarray:
        """Object points in the base frame: q (7,) or (N, 7) rad -> (9,) or (N, 9) m."""
        q = self._check_q(q)
        model, data, joint_id = self.model, self.data, self._joint_id
        if q.ndim == 1:  # the control loop's case: skip the batch machinery (~10 µs)
            configuration = np.empty(model.nq)
            configuration[self._plain_q] = q[self._plain_cols]
            configuration[self._cos_cols] = np.cos(q[self._angle_cols])
            configuration[self._sin_cols] = np.sin(q[self._angle_cols])
            pin.forwardKinematics(model, data, configuration)
            placement = data.oMi[joint_id]
            return (self._points_in_joint @ placement.rotation.T + placement.translation).ravel()
        configurations = self._pin_configurations(q)
        # Only the parent joint's placement is read per configuration; the 3 points are then
        # moved in one vectorised step (the Python loop is the cost: ~3 µs per configuration).
        placements = np.empty((configurations.shape[0], 4, 4))
        for row, configuration in enumerate(configurations):
            pin.forwardKinematics(model, data, configuration)
            placements[row] = data.oMi[joint_id].homogeneous
        points = (np.einsum("nij,kj->nki", placements[:, :3, :3], self._points_in_joint)
                  + placements[:, None, :3, 3])
        out = points.reshape(-1, 3 * N_POINTS)
        return out[0] if q.ndim == 1 else out

    def serial_chain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arm as plain arrays, for forward kinematics outside Pinocchio (a batched torch
        version in robot_app.learning.joint_points): (placements (7, 4, 4), the homogeneous pose
        of each joint in its parent's frame at zero angle, m; axes (7, 3), each joint's unit
        rotation axis in its own frame; points (3, 3) m, the object points in the last joint's
        frame). Point i in the base frame is T_1 R_1(q_1) ... T_7 R_7(q_7) points[i].

        Raises KinematicsError when the arm is not a serial chain of revolute joints."""
        model, axes, placements = self.model, [], []
        for joint_id in range(1, model.njoints):
            joint, name = model.joints[joint_id], model.names[joint_id]
            if model.parents[joint_id] != joint_id - 1:
                raise KinematicsError(f"{name}: the arm is not a serial chain")
            kind = joint.shortname()
            if kind in ("JointModelRX", "JointModelRUBX"):
                axes.append((1.0, 0.0, 0.0))
            elif kind in ("JointModelRY", "JointModelRUBY"):
                axes.append((0.0, 1.0, 0.0))
            elif kind in ("JointModelRZ", "JointModelRUBZ"):
                axes.append((0.0, 0.0, 1.0))
            elif kind in ("JointModelRevoluteUnaligned", "JointModelRevoluteUnboundedUnaligned"):
                axes.append(tuple(np.asarray(joint.axis, float)))
            else:
                raise KinematicsError(f"{name} is a {kind}; serial_chain takes revolute joints")
            placements.append(model.jointPlacements[joint_id].homogeneous)
        if self._joint_id != model.njoints - 1:
            raise KinematicsError("the object is not held by the arm's last joint")
        return np.array(placements), np.array(axes), self._points_in_joint.copy()

    def jacobian(self, q) -> np.ndarray:
        """d fk_points / d q at one configuration q (7,) rad -> (9, 7) m/rad."""
        q = self._check_q(q)
        if q.ndim != 1:
            raise KinematicsError(f"jacobian takes one configuration (7,), got {q.shape}")
        qp = self._pin_configurations(q[None])[0]
        pin.computeJointJacobians(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        rows = [
            pin.getFrameJacobian(self.model, self.data, f, pin.LOCAL_WORLD_ALIGNED)[:3]
            for f in self._point_frames
        ]
        return np.vstack(rows)

    def mass_matrix(self, q) -> np.ndarray:
        """Joint-space inertia M(q) of the arm at one configuration (7,) rad -> (7, 7) kg·m²,
        symmetric, in ARM_JOINT_NAMES order (Pinocchio's CRBA on the URDF's link inertias; it
        agrees with the MuJoCo model's within 1 %, which adds only the 0.05 kg held object)."""
        q = self._check_q(q)
        if q.ndim != 1:
            raise KinematicsError(f"mass_matrix takes one configuration (7,), got {q.shape}")
        upper = pin.crba(self.model, self.data, self._pin_configurations(q[None])[0])
        return np.triu(upper) + np.triu(upper, 1).T  # CRBA fills the upper triangle only

    @property
    def joint_damping(self) -> np.ndarray:
        """(7,) N·m·s/rad, the URDF's viscous joint damping (what the MuJoCo model uses too)."""
        return np.array(self.model.damping, dtype=float)

    def inverse_kinematics(self, target_points, q_start, *, tolerance_m: float = 1e-4,
                           max_iterations: int = 500, damping: float = 1e-3) -> tuple[np.ndarray, float]:
        """Damped least-squares IK for the 9 point coordinates within the joint limits.

        Returns (q, residual) where residual is the norm (m) of the 9-vector error. The roll
        joints are continuous and stay unbounded; the others are clipped to the URDF limits.
        """
        target = np.asarray(target_points, float).reshape(3 * N_POINTS)
        q = np.clip(self._check_q(q_start).copy(), self.lower, self.upper)
        error = target - self.fk_points(q)
        for _ in range(max_iterations):
            if np.linalg.norm(error) < tolerance_m:
                break
            jac = self.jacobian(q)
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(3 * N_POINTS), error)
            q = np.clip(q + step, self.lower, self.upper)
            error = target - self.fk_points(q)
        return q, float(np.linalg.norm(error))


def target_points(task: Task) -> np.ndarray:
    """(3, 3) m, base frame: row i is the target of object point i of `task`.

    A joint-space target is the forward kinematics of the task's target angles; a pose target
    is the goal pose applied to the object points (given in the object frame). Kept here, not on
    Task, so that tasks stay plain data with no kinematics (and no import loop)."""
    if task.target_q is not None:
        return ArmKinematics.from_task(task).fk_points(task.target_q).reshape(N_POINTS, 3)
    goal = se3_from_xyz_rpy(task.target.object_xyz, task.target.object_rpy or (0, 0, 0))
    return np.array([goal.act(np.asarray(p, float)) for p in task.object.points])


def task_reward(task: Task) -> TaskReward:
    """The targets and weights the reward of `task` needs (robot_app.rewards.reward)."""
    return TaskReward(target_points=target_points(task), reward=task.reward)
