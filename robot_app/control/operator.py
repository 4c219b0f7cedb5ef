"""The operator's channel to an arm: E-STOP and Reset from the panel, and the arm's live state.

    watch = ArmWatch(env, signals, emit)      # signals: ArmSignals (e.g. two process events)
    watch.hold_while_estopped(should_stop)    # between episodes: wait for the operator's reset
    watch.tick()                              # every control tick, before the policy acts

An e-stop latches the env's safety layer at the next tick and sends zero torque at once
(ControlLoop.estop), so it takes effect within one control period; only the operator's reset
clears it. The arm's state ("arm" records) is published every tick for the panel.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from robot_app.kinematics import target_points
from robot_app.types import N_JOINTS


class ArmSignals(Protocol):
    """The operator's channel to the arms (the panel's E-STOP and Reset)."""

    def estop_requested(self) -> bool: ...  # true from the E-STOP until the operator's reset
    def reset_requested(self) -> bool: ...  # the operator asked to clear a latched e-stop
    def reset_done(self) -> None: ...


class ArmWatch:
    """The operator's side of one arm: latches an e-stop at once (zero torque now, not at the
    next tick), holds the arm between episodes until the reset, and publishes the arm's state
    ("arm" records: q, object points, targets, torques sent, state) for the panel."""

    def __init__(self, env, arm: ArmSignals | None, emit: Callable[[str, dict], None],
                 index: int = 0) -> None:
        self.env, self.arm, self.emit, self.index = env, arm, emit, index
        self._targets = [float(v) for v in target_points(env.task).ravel()]  # m, base frame

    def tick(self) -> None:
        env, arm = self.env, self.arm
        if arm is not None and arm.estop_requested() and not env.safety.estopped:
            env.loop.estop("operator E-STOP")
            self.emit("safety", {"worker": self.index, "event": "estop",
                                 "robot_time_s": float(env.loop.last_state.robot_time)})
        state, command = env.loop.last_state, env.loop.last_command
        if state is None:
            return
        if env.safety.estopped:
            status = "e-stop"
        elif env.safety.faulted or env.backend.state.name == "FAULT":
            status = "fault"
        else:
            status = env.backend.state.name.lower()
        self.emit("arm", {
            "worker": self.index, "state": status, "q": [float(v) for v in state.q],
            "points": [float(v) for v in env.loop.last_observation[14:23]],
            "targets": self._targets,
            "torque_sent": [float(v) for v in (command.torques if command is not None
                                               else np.zeros(N_JOINTS))],
            "robot_time_s": float(state.robot_time)})

    def hold_while_estopped(self, should_stop: Callable[[], bool]) -> bool:
        """Between episodes: while the e-stop is latched, collect nothing and hold zero torque
        until the operator's reset. Returns True when the run was stopped meanwhile."""
        env, arm = self.env, self.arm
        if arm is None:
            return False
        if arm.estop_requested() and not env.safety.estopped:
            if env.loop.last_state is None:  # before the first episode: latch, nothing to send
                env.safety.estop("operator E-STOP")
                env.reset()  # connects (the latch holds: the arm starts at zero torque)
            self.tick()
        while env.safety.estopped:
            if should_stop():
                return True
            if arm.reset_requested() and not arm.estop_requested():
                env.clear_estop()
                arm.reset_done()
                self.emit("safety", {"worker": self.index, "event": "reset",
                                     "robot_time_s": float(env.loop.last_state.robot_time)})
                break
            env.loop.sense()
            self.tick()
            time.sleep(env.loop.period_s)
        return False
