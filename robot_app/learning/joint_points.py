"""The held object's three points from the arm's joint angles, batched in torch.

    chain = ArmKinematics.from_task(task).serial_chain()       # numpy arrays, Pinocchio's model
    points = points_from_angles(q, *map(torch.as_tensor, chain))  # q (M, 7) rad -> (M, 9) m

On the arm the points are exactly this function of the 7 angles (robot_app.kinematics, the
Pinocchio model of the PR2 with every other joint locked). A dynamics model that predicts the
joints and takes the points from here (DynamicsConfig.points_from_joints) cannot predict points
the arm could not be at. The same numbers as ArmKinematics.fk_points to float precision
(tests/unit/test_joint_points.py); no Python loop over rows, so it runs inside imagination.
"""

from __future__ import annotations

import torch

from robot_app.errors import ShapeError
from robot_app.types import N_JOINTS, N_POINTS


def axis_rotations(axes: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axes (J, 3) unit, angles (M, J) rad -> rotations (M, J, 3, 3)."""
    x, y, z = axes.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)  # (J,3,3)
    sin, cos = torch.sin(angles)[..., None, None], torch.cos(angles)[..., None, None]
    eye = torch.eye(3, dtype=axes.dtype, device=axes.device)
    return eye + sin * skew + (1 - cos) * (skew @ skew)


def points_from_angles(q: torch.Tensor, placements: torch.Tensor, axes: torch.Tensor,
                       points: torch.Tensor) -> torch.Tensor:
    """q (M, 7) rad -> (M, 9) m in the base frame: T_1 R_1(q_1) ... T_7 R_7(q_7) points.

    placements (7, 4, 4), axes (7, 3) and points (3, 3) as ArmKinematics.serial_chain returns
    them, in q's dtype and device. Differentiable in q."""
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ShapeError(f"q must be (M, {N_JOINTS}) rad, got {tuple(q.shape)}")
    rotations = axis_rotations(axes, q)  # (M, 7, 3, 3)
    rotation = placements[0, :3, :3].expand(q.shape[0], 3, 3)
    translation = placements[0, :3, 3].expand(q.shape[0], 3)
    for j in range(N_JOINTS):
        if j:  # the joint's fixed placement in its parent's (rotated) frame
            translation = translation + rotation @ placements[j, :3, 3]
            rotation = rotation @ placements[j, :3, :3]
        rotation = rotation @ rotations[:, j]
    moved = points @ rotation.transpose(1, 2) + translation[:, None, :]  # (M, 3, 3)
    return moved.reshape(q.shape[0], 3 * N_POINTS)
