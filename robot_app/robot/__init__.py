"""The PR2 robot model: the URDF of example-robot-data (urdf), the MuJoCo model built from it
(assets), the task scenes around it (scenes) and the simulated arm that steps them (sim).

Nothing here talks to hardware; hal/ and the control loop use these to build the MuJoCo backend
and the simulated CAN drives, kinematics.py uses the same URDF for Pinocchio.
"""
