"""The safety layer: a pure, ordered pipeline outside the policy, applied to every command.

    limits = SafetyLimits.from_task(task, calibration)
    layer = SafetyLayer(limits)
    command = layer.filter(policy_torques, state, points, now)  # a sealed SafeCommand
    backend.write(command)

See `pipeline` for the stages and their order, `limits` for the default numbers and why.
"""

from robot_app.safety.layer import SafetyLayer
from robot_app.safety.limits import SafetyLimits
from robot_app.safety.pipeline import STAGE_NAMES, StageContext

__all__ = ["STAGE_NAMES", "SafetyLayer", "SafetyLimits", "StageContext"]
