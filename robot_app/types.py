"""Shared vocabulary of robot_app. SI units throughout: rad, rad/s, N·m, m, s."""

from __future__ import annotations

# The 7 actuated joints of the PR2 left arm, in the order used by every array in robot_app
# (q, qd, torques, calibration, limits). Names as in example-robot-data's pr2.urdf.
ARM_JOINT_NAMES: tuple[str, ...] = (
    "l_shoulder_pan_joint",
    "l_shoulder_lift_joint",
    "l_upper_arm_roll_joint",
    "l_elbow_flex_joint",
    "l_forearm_roll_joint",
    "l_wrist_flex_joint",
    "l_wrist_roll_joint",
)
N_JOINTS = len(ARM_JOINT_NAMES)

# Observation layout: 7 q (rad), 7 qd (rad/s), 9 object-point coordinates (m, base frame).
N_POINTS = 3
OBS_DIM = 2 * N_JOINTS + 3 * N_POINTS  # 23
Q_SLICE = slice(0, N_JOINTS)
QD_SLICE = slice(N_JOINTS, 2 * N_JOINTS)
POINTS_SLICE = slice(2 * N_JOINTS, OBS_DIM)
