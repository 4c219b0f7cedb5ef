"""The fixed-rate control loop: read -> observe -> policy -> safety -> write."""

from robot_app.control.loop import ControlLoop, ControlLoopError, TickRecord

__all__ = ["ControlLoop", "ControlLoopError", "TickRecord"]
