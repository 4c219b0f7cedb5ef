"""The one mock backend of the tests: an in-memory arm that echoes commands, like ros2_control's
mock system (mock_components/GenericSystem mirrors each command into its state).

It exists to test plumbing that sits above any real backend (the Backend base class's
lifecycle and fault rules). Wherever MuJoCo or the simulated CAN drives can run, tests use
those instead.
"""

from __future__ import annotations

import numpy as np

from robot_app.hal.base import Backend
from robot_app.types import N_JOINTS, JointState


class EchoBackend(Backend):
    """Reads back the last command's torques as the measured torque (N·m), at rest at q = 0.

    Args:
        fail_read: `read()` raises OSError("bus went away"), as a dead bus would (settable
            later through the attribute of the same name).
        faults: fault strings every reading carries (e.g. a stale joint), as a driver that
            names a problem in JointState.faults does.
    """

    name = "echo"

    def __init__(self, fail_read: bool = False, faults: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.fail_read, self.faults = fail_read, tuple(faults)
        self.torque, self.enabled = np.zeros(N_JOINTS), False

    def _connect(self) -> None:
        pass

    def _activate(self) -> None:
        self.enabled = True

    def _deactivate(self) -> None:
        self.torque, self.enabled = np.zeros(N_JOINTS), False

    def _disconnect(self) -> None:
        pass

    def _read(self) -> JointState:
        if self.fail_read:
            raise OSError("bus went away")
        return JointState(np.zeros(N_JOINTS), np.zeros(N_JOINTS), self.torque.copy(), 0.0, 0.0,
                          faults=self.faults)

    def _write(self, command) -> None:
        self.torque = np.array(command.torques)
