"""The control loop owns the order: read -> observe -> policy -> safety -> write, at a fixed rate.

Nothing else talks to a backend. Every command passes `SafetyLayer.filter` before `write`, in
every mode (closed-loop `tick`, the gymnasium env's `act`, physical reset). Backend faults are
not exceptions here: the safety layer latches them and sends zero torque, and the loop keeps
running. Any exception (a bug, a lost backend) zeroes the torque, deactivates the backend and
is re-raised as ControlLoopError carrying the flight log of the last ticks.

Every reading is checked by the safety layer: its faults (check_state) and, while ACTIVE, its
measured torques against the commands sent (check_torque); a fault latched by a reading of an
ACTIVE backend sends zero torque at once, as an e-stop does, not with the next command.
When the safety layer latches an e-stop or a fault (or an exception stops the loop), the
flight log of the last `recorder_size` ticks is written to `fault_dir` (if set; a run's
ArmWatch sets RUN/faults/) as <UTC time>-<kind>.json, kind being SafetyLayer.fault_kind (see
robot_app.control.recorder).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot_app.control.recorder import FlightRecorder, state_record, write_fault_log
from robot_app.control.timing import Rate
from robot_app.errors import RobotAppError
from robot_app.hal.base import Backend, BackendState
from robot_app.kinematics import ArmKinematics
from robot_app.live import ArmStatus
from robot_app.safety import SafetyLayer
from robot_app.types import N_JOINTS, JointState, SafeCommand

Policy = Callable[[np.ndarray], np.ndarray]
log = logging.getLogger(__name__)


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
        recorder_size: ticks kept in the flight recorder (and written on a fault).
        fault_dir: where the flight log is written on a safety fault (None: nowhere).
    """

    def __init__(self, backend: Backend, kinematics: ArmKinematics, safety: SafetyLayer, *,
                 rate_hz: float = 10.0, paced: bool = True, time_scale: float = 1.0,
                 recorder_size: int = 200, fault_dir: str | Path | None = None) -> None:
        self.backend, self.kinematics, self.safety = backend, kinematics, safety
        self.period_s = 1.0 / rate_hz
        self.rate = Rate(self.period_s / time_scale if paced else 0.0)
        self.recorder = FlightRecorder(recorder_size)
        self.last_state: JointState | None = None
        self.last_observation: np.ndarray | None = None
        self.last_command: SafeCommand | None = None
        self.skipped_writes = 0  # ticks where the backend was not ACTIVE (fault, e-stop)
        self.fault_dir = None if fault_dir is None else Path(fault_dir)
        self.fault_logs: list[Path] = []  # the flight-log files written, oldest first
        self._logged_reason = ""  # the safety reason whose flight log was written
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
            self.safety.unsent()  # the drives output zero torque from now on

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
        faulted_before = self.safety.faulted
        if not state.ok:
            self.safety.check_state(state)  # a faulty reading latches the fault now
        elif self.backend.state == BackendState.ACTIVE and self.backend.drives_measure_torque:
            self.safety.check_torque(state)  # does the arm apply what we commanded?
        observation = self.observe(state)
        self.last_state, self.last_observation = state, observation
        if self.safety.faulted and not faulted_before and self.backend.state == BackendState.ACTIVE:
            self.act(np.zeros(N_JOINTS), state)  # zero torque on the wire now, as an e-stop
        self._log_new_fault()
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
                self.safety.unsent()
            return command

        for guard in self._guards:
            guard()
        command = self._stopping_on_error(filter_and_write)
        self.last_command = command
        self.recorder.record(state, torques, command)
        self._log_new_fault()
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
            self.safety.unsent()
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
    def _log_new_fault(self) -> None:
        """Write the flight log once per newly latched e-stop or fault (see the module doc)."""
        reason = self.safety.reason
        if reason == self._logged_reason:
            return
        self._logged_reason = reason
        if reason:
            self.write_flight_log(self.safety.fault_kind, reason)

    def write_flight_log(self, kind: str, reason: str) -> Path | None:
        """The last ticks, the newest reading and the counters, to fault_dir/<time>-<kind>.json;
        the path, or None without a fault_dir or when it cannot be written (logged: a full
        disk must not stop the arm's zero-torque commands)."""
        if self.fault_dir is None:
            return None
        try:
            path = write_fault_log(
                self.fault_dir, kind, reason, self.recorder.dump(),
                state=state_record(self.last_state), safety=self.safety.counters,
                backend={"name": self.backend.name, "state": self.backend.state.name,
                         "fault_reason": self.backend.fault_reason,
                         "counters": getattr(self.backend, "counters", {})})
        except Exception as exc:  # noqa: BLE001 - never in the way of the zero-torque path
            log.error("could not write the flight log of %s to %s: %s", kind, self.fault_dir, exc)
            return None
        self.fault_logs.append(path)
        return path

    def _stopping_on_error(self, operation):
        try:
            return operation()
        except Exception as exc:
            try:
                if self.backend.state != BackendState.DISCONNECTED:
                    self.backend.deactivate()  # zero torque and disable at once
            finally:
                self.write_flight_log("exception", f"{type(exc).__name__}: {exc}")
                raise ControlLoopError(
                    f"control loop stopped the arm after {type(exc).__name__}: {exc}\n"
                    f"last ticks:\n{self.recorder.format_tail()}", self.recorder.dump()) from exc
