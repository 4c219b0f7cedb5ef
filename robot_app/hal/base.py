"""The backend lifecycle (after ros2_control): DISCONNECTED -> INACTIVE -> ACTIVE, plus FAULT.

    connect()     DISCONNECTED -> INACTIVE   states become readable; torques stay off
    activate()    INACTIVE -> ACTIVE         drives enabled; write() accepted
    deactivate()  ACTIVE|FAULT -> INACTIVE   zero torque, drives disabled
    disconnect()  any -> DISCONNECTED        (deactivates first)
    read()        INACTIVE|ACTIVE|FAULT -> JointState (its `faults` name what is wrong)
    write(cmd)    ACTIVE only; cmd must be a SafeCommand issued by the safety layer

Any error inside an implementation drives the backend to FAULT with zero torque requested; a
FAULT clears only through deactivate() (then activate() again).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod

import numpy as np

from robot_app.errors import BackendFault, BackendStateError
from robot_app.types import N_JOINTS, JointState, SafeCommand


class BackendState(enum.Enum):
    DISCONNECTED = "disconnected"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"


class Backend(ABC):
    """Base of every backend. Subclasses implement the `_underscored` hooks only."""

    name = "backend"
    # True for a simulator whose physics advances only when the loop commands it (MuJoCo in
    # fast pacing): its state cannot go stale while the process waits for the CPU, so the
    # safety layer's state-age check (wall time) does not apply; False for a real arm, and for
    # MuJoCo in realtime pacing, whose physics goes on with the wall clock.
    physics_waits_for_commands = False
    # True where drives measure the torque they apply, which can disagree with the command (a
    # real arm, or simulated drives behind a CAN bus): the safety layer then checks it
    # (torque_mismatch). MuJoCo applies exactly what it is sent, except when its own drive
    # watchdog zeroed a late command, which is counted there (watchdog_trips), not a fault.
    drives_measure_torque = False

    def __init__(self) -> None:
        self.state = BackendState.DISCONNECTED
        self.fault_reason = ""
        self.writes = 0  # commands accepted by write()

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        self._require({BackendState.DISCONNECTED}, "connect")
        self._guarded(self._connect)
        self.state = BackendState.INACTIVE

    def activate(self) -> None:
        self._require({BackendState.INACTIVE}, "activate")
        self._guarded(self._activate)
        self.state = BackendState.ACTIVE

    def deactivate(self) -> None:
        self._require({BackendState.ACTIVE, BackendState.FAULT, BackendState.INACTIVE}, "deactivate")
        self._deactivate()  # must not raise: zero torque and disable, best effort
        self.state = BackendState.INACTIVE
        self.fault_reason = ""

    def disconnect(self) -> None:
        if self.state == BackendState.DISCONNECTED:
            return
        self.deactivate()
        self._disconnect()
        self.state = BackendState.DISCONNECTED

    # -- data ------------------------------------------------------------------------------
    def read(self) -> JointState:
        self._require({BackendState.INACTIVE, BackendState.ACTIVE, BackendState.FAULT}, "read")
        reading = self._guarded(self._read)
        if reading.faults and self.state == BackendState.ACTIVE:
            self._enter_fault("; ".join(reading.faults))
        return reading

    def write(self, command: SafeCommand) -> None:
        """Send torques that passed the safety layer. Refused unless ACTIVE."""
        if not isinstance(command, SafeCommand) or not command.sealed:
            raise TypeError("Backend.write takes only a SafeCommand issued by the safety layer "
                            f"(robot_app.safety.SafetyLayer.filter); got {type(command).__name__}")
        if self.state == BackendState.FAULT:
            raise BackendFault(f"{self.name}: write refused, backend in FAULT ({self.fault_reason}); "
                               "deactivate() clears it, then activate()")
        self._require({BackendState.ACTIVE}, "write")
        torques = np.asarray(command.torques, dtype=float)
        if torques.shape != (N_JOINTS,) or not np.all(np.isfinite(torques)):
            raise TypeError(f"SafeCommand torques must be 7 finite values, got {torques}")
        # Defense in depth: the limits the safety layer sealed into the command, checked again
        # at the last step before the wire (NaN limits compare False and refuse too).
        if not (np.abs(torques) <= np.asarray(command.torque_limit_nm, dtype=float)).all():
            raise TypeError(f"SafeCommand torques {torques} N·m exceed the limits sealed into it "
                            f"({command.torque_limit_nm} N·m); refused")
        self._guarded(lambda: self._write(command))
        self.writes += 1

    @property
    def period_s(self) -> float | None:
        """The backend's own control period (s) if it dictates one, else None."""
        return None

    # -- implementation hooks ----------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _activate(self) -> None: ...

    @abstractmethod
    def _deactivate(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _read(self) -> JointState: ...

    @abstractmethod
    def _write(self, command: SafeCommand) -> None: ...

    # -- helpers ---------------------------------------------------------------------------
    def _require(self, allowed: set[BackendState], action: str) -> None:
        if self.state not in allowed:
            wanted = " or ".join(sorted(s.name for s in allowed))
            hint = {"write": "call activate() first", "read": "call connect() first",
                    "activate": "connect() first (or deactivate() after a fault)"}.get(action, "")
            raise BackendStateError(f"{self.name}: {action}() needs state {wanted}, "
                                    f"but the backend is {self.state.name}; {hint}".rstrip("; "))

    def _enter_fault(self, reason: str) -> None:
        self.fault_reason = reason
        self.state = BackendState.FAULT
        try:
            self._deactivate()  # zero torque at once
        except Exception:  # noqa: BLE001 - already failing; the fault reason is what matters
            pass

    def _guarded(self, operation):
        try:
            return operation()
        except (BackendStateError, TypeError):
            raise
        except Exception as exc:
            if self.state in (BackendState.ACTIVE, BackendState.INACTIVE):
                self._enter_fault(f"{type(exc).__name__}: {exc}")
            raise
