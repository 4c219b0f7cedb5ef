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
from robot_app.live import ArmStatus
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
        # Called before every command is filtered, in every mode (policy step, physical reset,
        # replay, HIL): the operator's E-STOP and the run's stop act on the tick they are seen
        # (robot_app.control.operator.ArmWatch registers one). A guard may latch the safety
        # e-stop (this tick's command is then zero torque) or raise to abandon the move.
        self._guards: list[Callable[[], None]] = []

    def add_guard(self, guard: Callable[[], None]) -> None:
        """Run guard() before every command of this loop (see __init__)."""
        self._guards.append(guard)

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
        if not state.ok:
            self.safety.check_state(state)  # a faulty reading latches the fault now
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

        for guard in self._guards:
            guard()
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
        first = not self.safety.estopped
        self.safety.estop(reason)
        if self.last_state is not None and self.backend.state == BackendState.ACTIVE:
            self.act(np.zeros(7), self.last_state)  # zero torque on the wire first
        if first:
            self._hardware_estop()

    def latch_estop(self, reason: str) -> None:
        """Latch the safety e-stop (every command from now on is zero torque) and trip the
        backend's own e-stop where it has one (the CAN drives' latched ArmControl ESTOP)."""
        first = not self.safety.estopped
        self.safety.estop(reason)
        if first:
            self._hardware_estop()

    def _hardware_estop(self) -> None:
        hardware = getattr(self.backend, "hardware_estop", None)
        if hardware is not None and self.backend.state != BackendState.DISCONNECTED:
            hardware()

    def timing(self) -> dict[str, float]:
        return self.rate.stats.summary()

    # -- what an observer reads (robot_app.control.operator.ArmWatch) -----------------------
    @property
    def estopped(self) -> bool:
        """The safety layer's e-stop is latched (zero torque until clear_estop())."""
        return self.safety.estopped

    def clear_estop(self) -> dict[str, str]:
        """The operator's explicit reset of a latched e-stop or fault; the reasons cleared. A
        backend in FAULT is deactivated (zero torque, drives disabled); the next start()
        enables it again. Nothing else clears a fault (robot_app.env's reset does not)."""
        if self.backend.state == BackendState.FAULT:
            self.backend.deactivate()
        return self.safety.reset()

    @property
    def fault_latched(self) -> bool:
        """A fault of the arm is latched (the safety layer's, not a bad policy output alone,
        or the backend's FAULT state): only the operator's reset (clear_estop) clears it."""
        return self.safety.hardware_faulted or self.backend.state == BackendState.FAULT

    def arm_status(self) -> ArmStatus:
        """E-stop first, then a fault (safety layer or backend), else the backend's state."""
        if self.safety.estopped:
            return ArmStatus.ESTOP
        if self.safety.faulted or self.backend.state == BackendState.FAULT:
            return ArmStatus.FAULT
        return ArmStatus[self.backend.state.name]

    @property
    def wall_period_s(self) -> float:
        """Wall seconds between ticks when paced; the control period (s) when not."""
        return self.rate.period_s or self.period_s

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
