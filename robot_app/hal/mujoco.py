"""The MuJoCo backend: the task scene's arm behind the Backend lifecycle.

Pacing decides how robot time relates to wall time:
  - "realtime": physics follows the wall clock (robot time = wall time x time_scale). The state
    evolves while the caller computes, and a command acts from the moment it is written, as on
    the real arm; asynchronous learning depends on this. A drive-side watchdog zeroes the torque
    when no command arrives for `watchdog_s` of robot time, as real drives do.
  - "fast": robot time advances exactly one control period per write(), as fast as the CPU
    allows (robot time is still counted, so budgets in robot seconds stay meaningful).
Reset is a teleport (set q, qd); a physical reset goes through the control loop and the
safety layer (robot_app.control.reset).
"""

from __future__ import annotations

import time

import numpy as np

from robot_app.errors import BackendStateError, ConfigError
from robot_app.hal.base import Backend, BackendState
from robot_app.robot.sim import ArmSim
from robot_app.tasks import Task
from robot_app.types import N_JOINTS, JointState, SafeCommand

PACINGS = ("realtime", "fast")
MAX_CATCH_UP_S = 1.0  # robot s simulated at most per call; beyond that the lag is counted


class MujocoBackend(Backend):
    """A simulated PR2 left arm on a task scene.

    Args:
        task: the task whose scene to simulate.
        pacing: "realtime" or "fast" (see the module docstring).
        time_scale: robot seconds per wall second in realtime pacing (2.0 = twice as fast).
        watchdog_s: robot seconds without a command after which the drives zero the torque.
    """

    name = "mujoco"

    @property
    def physics_waits_for_commands(self) -> bool:
        """Fast pacing steps the simulation only on the loop's command; realtime pacing follows
        the wall clock, so there a state ages as on the real arm."""
        return self.pacing == "fast"

    def __init__(self, task: Task, *, pacing: str = "realtime", time_scale: float = 1.0,
                 watchdog_s: float = 0.25) -> None:
        super().__init__()
        if pacing not in PACINGS:
            raise ConfigError(f"pacing must be one of {PACINGS}, got {pacing!r}")
        if not (np.isfinite(time_scale) and time_scale > 0):
            raise ConfigError(f"time_scale must be a finite number > 0, got {time_scale!r}")
        if not (np.isfinite(watchdog_s) and watchdog_s > 0):
            raise ConfigError(f"watchdog_s must be a finite number > 0, got {watchdog_s!r}")
        self.task, self.pacing, self.time_scale, self.watchdog_s = task, pacing, time_scale, watchdog_s
        self.sim: ArmSim | None = None
        self._torque = np.zeros(N_JOINTS)
        self._enabled = False
        self._wall_origin = 0.0  # monotonic s at robot time 0 (realtime pacing)
        self._last_command_time = 0.0  # robot s
        self.lag_s = 0.0  # robot time the simulation fell behind the wall clock (realtime)
        self.watchdog_trips = 0

    @property
    def period_s(self) -> float:
        return self.task.control_period_s

    # -- lifecycle hooks -------------------------------------------------------------------
    def _connect(self) -> None:
        self.sim = ArmSim(self.task)
        self.sim.reset(self.task.initial_q)
        self._wall_origin = time.monotonic()

    def _activate(self) -> None:
        self._advance()
        self._torque[:] = 0.0
        self._enabled = True
        self._last_command_time = self.sim.time_s

    def _deactivate(self) -> None:
        self._torque[:] = 0.0
        self._enabled = False
        if self.sim is not None:
            self.sim.data.ctrl[:] = 0.0

    def _disconnect(self) -> None:
        self.sim = None

    # -- data hooks ------------------------------------------------------------------------
    def _read(self) -> JointState:
        self._advance()
        sim = self.sim
        return JointState(q=sim.q, qd=sim.qd, tau=sim.applied_torques, stamp=time.monotonic(),
                          robot_time=sim.time_s)

    def _write(self, command: SafeCommand) -> None:
        self._advance()  # what happened up to now happened under the previous command
        self._torque = np.array(command.torques, dtype=float) if command.enable else np.zeros(N_JOINTS)
        self._last_command_time = self.sim.time_s
        if self.pacing == "fast":
            self.sim.step(self._torque)

    # -- simulation-only operations --------------------------------------------------------
    def teleport(self, q, qd=None) -> None:
        """Set the arm's state (rad, rad/s) with zero torque; not while ACTIVE."""
        if self.state == BackendState.ACTIVE:
            raise BackendStateError("mujoco: teleport while ACTIVE would jerk a running arm; "
                                    "deactivate() first")
        if self.state == BackendState.DISCONNECTED:
            raise BackendStateError("mujoco: teleport needs connect() first")
        self.sim.reset(q, qd)
        self._torque[:] = 0.0
        self._wall_origin = time.monotonic() - self.sim.time_s / self.time_scale

    def object_points(self) -> np.ndarray:
        """(9,) m: the object_point sites (MuJoCo's own view, for tests and rendering)."""
        return self.sim.object_points()

    # -- pacing ----------------------------------------------------------------------------
    def _advance(self) -> None:
        """Realtime pacing: simulate up to the wall clock, holding the current torque."""
        if self.pacing != "realtime" or self.sim is None:
            return
        sim = self.sim
        dt = sim.model.opt.timestep
        target = (time.monotonic() - self._wall_origin) * self.time_scale
        behind = target - sim.time_s
        if behind > MAX_CATCH_UP_S:
            self.lag_s += behind - MAX_CATCH_UP_S
            self._wall_origin += (behind - MAX_CATCH_UP_S) / self.time_scale
            behind = MAX_CATCH_UP_S
        steps = int(behind / dt + 1e-9)
        while steps > 0:
            # The drives' watchdog: zero torque once no command came for watchdog_s.
            until_watchdog = self._last_command_time + self.watchdog_s - sim.time_s
            if self._enabled and self._torque.any() and until_watchdog <= 0:
                self._torque[:] = 0.0
                self.watchdog_trips += 1
            chunk = steps if until_watchdog <= 0 else min(steps, max(1, int(until_watchdog / dt + 1e-9)))
            sim.step(self._torque, n_steps=chunk)
            steps -= chunk
