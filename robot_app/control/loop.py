"""The control loop owns the order: read -> observe -> policy -> safety -> write, at a fixed rate.

Nothing else talks to a backend. Every command passes `SafetyLayer.filter` before `write`, in
every mode (closed-loop `tick`, the gymnasium env's `act`, physical reset). Backend faults are
not exceptions here: the safety layer latches them and sends zero torque, and the loop keeps
running. Any exception (a bug, a lost backend) zeroes the torque, deactivates the backend and
is re-raised as ControlLoopError carrying the flight log of the last ticks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robot_app.control.recorder import FlightRecorder
from robot_app.control.timing import Rate
from robot_app.errors import RobotAppError
from robot_app.hal.base import Backend, BackendState
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer
from robot_app.types import JointState, SafeCommand

Policy = Callable[[np.ndarray], np.ndarray]


class ControlLoopError(RobotAppError):
    """An exception inside the loop; the arm was stopped. `flight_log` holds the last ticks."""

    def __init__(self, message: str, flight_log: list[dict]) -> None:
        super().__init__(message)
        self.flight_log = flight_log


@dataclass(frozen=True)
class TickRecord:
    observation: np.ndarray  # (23,) the observation the policy saw
    state: JointState
    command: SafeCommand | None  # None when the backend was not ACTIVE (nothing written)


class ControlLoop:
    """Runs one arm at `rate_hz` through `safety` on `backend`.

    Args:
        backend: a connected or disconnected Backend; `start()` connects and activates it.
        kinematics: computes the object points of the observation from q (Pinocchio).
        safety: the SafetyLayer every command passes.
        rate_hz: control rate (Hz).
        paced: sleep to hold the rate (True on a real arm and for realtime simulation).
        time_scale: robot seconds per wall second; the wall period is 1 / (rate_hz * time_scale).
    """

    def __init__(self, backend: Backend, kinematics: ArmKinematics, safety: SafetyLayer, *,
                 rate_hz: float = 10.0, paced: bool = True, time_scale: float = 1.0,
                 recorder_size: int = 200) -> None:
        self.backend, self.kinematics, self.safety = backend, kinematics, safety
        self.period_s = 1.0 / rate_hz
        self.rate = Rate(self.period_s / time_scale if paced else 0.0)
        self.recorder = FlightRecorder(recorder_size)
        self.last_state: JointState | None = None
        self.last_observation: np.ndarray | None = None
        self.last_command: SafeCommand | None = None
        self.skipped_writes = 0  # ticks where the backend was not ACTIVE (fault, e-stop)

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> np.ndarray:
        """Connect and activate the backend; return the first observation."""
        if self.backend.state == BackendState.DISCONNECTED:
            self.backend.connect()
        if self.backend.state == BackendState.FAULT:
            self.backend.deactivate()
        if self.backend.state == BackendState.INACTIVE:
            self.backend.activate()
            self.safety.restart()  # the drives start from zero torque
        self.rate.restart()
        return self.sense()[1]

    def stop(self) -> None:
        """Zero torque and deactivate (the backend stays connected)."""
        if self.backend.state in (BackendState.ACTIVE, BackendState.FAULT):
            self.backend.deactivate()

    # -- the two halves of a tick ----------------------------------------------------------
    def observe(self, state: JointState) -> np.ndarray:
        """23 numbers: q (rad), qd (rad/s), object points (m, base frame) from Pinocchio FK."""
        if not np.all(np.isfinite(state.q)):
            points = np.full(9, np.nan)  # the safety layer latches a fault on this state
        else:
            points = self.kinematics.fk_points(state.q)
        return np.concatenate([state.q, state.qd, points])

    def sense(self) -> tuple[JointState, np.ndarray]:
        """read -> observe."""
        state = self._stopping_on_error(self.backend.read)
        observation = self.observe(state)
        self.last_state, self.last_observation = state, observation
        return state, observation

    def act(self, torques, state: JointState | None = None, *, fresh: bool = True) -> SafeCommand:
        """safety -> write for policy torques (N·m) decided from `state` (default: the last)."""
        state = state if state is not None else self.last_state
        if state is None:
            raise RobotAppError("ControlLoop.act before any state was read; call start()")

        def filter_and_write() -> SafeCommand:
            observation = (self.last_observation if state is self.last_state
                           else self.observe(state))
            points = observation[14:]
            command = self.safety.filter(torques, state, points=points, now=time.monotonic(),
                                         fresh=fresh)
            if self.backend.state == BackendState.ACTIVE:
                self.backend.write(command)
            else:
                self.skipped_writes += 1
            return command

        command = self._stopping_on_error(filter_and_write)
        self.last_command = command
        self.recorder.record(state, torques, command)
        return command

    def wait(self) -> None:
        """Sleep to the next tick (no-op when not paced)."""
        self.rate.wait()

    def tick(self, policy: Policy) -> TickRecord:
        """One closed-loop tick: read -> observe -> policy -> safety -> write, then wait."""
        state, observation = self.sense()
        torques = self._stopping_on_error(lambda: policy(observation))
        command = self.act(torques, state)
        self.wait()
        return TickRecord(observation, state, command)

    def estop(self, reason: str = "operator") -> None:
        """Latch the safety e-stop and send zero torque now (not at the next tick)."""
        self.safety.estop(reason)
        if self.last_state is not None and self.backend.state == BackendState.ACTIVE:
            self.act(np.zeros(7), self.last_state)

    def timing(self) -> dict[str, float]:
        return self.rate.stats.summary()

    # -- failure handling --------------------------------------------------------------------
    def _stopping_on_error(self, operation):
        try:
            return operation()
        except Exception as exc:
            try:
                if self.backend.state != BackendState.DISCONNECTED:
                    self.backend.deactivate()  # zero torque and disable at once
            finally:
                log = self.recorder.dump()
                raise ControlLoopError(
                    f"control loop stopped the arm after {type(exc).__name__}: {exc}\n"
                    f"last ticks:\n{self.recorder.format_tail()}", log) from exc
