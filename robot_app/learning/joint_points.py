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


def chain_factors(placements: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """The fixed part of each joint's step, placements (J, 4, 4) and unit axes (J, 3) -> (J, 3,
    10): [A_j | A_j K_j | A_j K_j^2 | p_j], A_j the placement's rotation, p_j its translation (m)
    and K_j the axis' cross-product matrix. By Rodrigues' formula the joint's rotation is
    R_j(q) = I + sin(q) K_j + (1 - cos(q)) K_j^2, so R_{j-1} A_j R_j(q) is one product of the
    parent's rotation with this block and three scaled sums: no per-row 3x3 product."""
    x, y, z = axes.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)  # (J,3,3)
    rotation = placements[:, :3, :3]
    once = rotation @ skew
    return torch.cat([rotation, once, once @ skew, placements[:, :3, 3:]], dim=-1)


def points_from_angles(q: torch.Tensor, placements: torch.Tensor, axes: torch.Tensor,
                       points: torch.Tensor) -> torch.Tensor:
    """q (M, 7) rad -> (M, 9) m in the base frame: T_1 R_1(q_1) ... T_7 R_7(q_7) points.

    placements (7, 4, 4), axes (7, 3) and points (3, 3) as ArmKinematics.serial_chain returns
    them, in q's dtype and device. Differentiable in q.

    The rows run along the last axis: the running rotation is held transposed as (3, 3, M)
    (column, row, sample), so each joint is one (10, 3) x (3, 3M) matrix product with
    chain_factors' block and a few contiguous sums scaled by (M,) sines. Holding it as (M, 3, 3)
    and multiplying M 3x3 rotations per joint ran 2.4x slower at 1,000 rows and 5.5x at 8,000
    (docs/results.md 0.17 item 3)."""
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ShapeError(f"q must be (M, {N_JOINTS}) rad, got {tuple(q.shape)}")
    rows = q.shape[0]
    factors = chain_factors(placements, axes).transpose(1, 2)  # (7, 10, 3): block^T per joint
    sin, versine = torch.sin(q).T, (1 - torch.cos(q)).T  # (7, M)

    def turned(block: torch.Tensor, j: int) -> torch.Tensor:
        # (10, 3, M) or (10, 3, 1) -> the joint's rotation, transposed, (3, 3, M)
        return block[0:3] + sin[j] * block[3:6] + versine[j] * block[6:9]

    # Joint 1's parent is the base frame (identity rotation, zero translation): its block as is.
    block = factors[0][..., None]  # (10, 3, 1)
    translation = block[9].expand(3, rows)  # (3, M), m
    rotation_t = turned(block, 0)  # (3, 3, M)
    for j in range(1, N_JOINTS):
        block = (factors[j] @ rotation_t.reshape(3, 3 * rows)).reshape(10, 3, rows)
        translation = translation + block[9]
        rotation_t = turned(block, j)
    moved = (points @ rotation_t.reshape(3, 3 * rows)).reshape(N_POINTS, 3, rows)
    moved = moved + translation  # (point, xyz, M)
    return moved.permute(2, 0, 1).reshape(rows, 3 * N_POINTS)
