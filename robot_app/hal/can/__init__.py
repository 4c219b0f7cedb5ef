"""The CAN backend of the PR2 left arm: protocol (frames, from models/pr2/pr2_arm.dbc) and driver."""

from robot_app.hal.can.driver import CanBackend
from robot_app.hal.can.frames import ArmCommand, DriveFault, FrameError, MalformedFrame

__all__ = ["ArmCommand", "CanBackend", "DriveFault", "FrameError", "MalformedFrame"]
