"""The safety layer: the only state of the safety pipeline, and the only maker of SafeCommands.

It holds the last command sent and its time, a latched e-stop and a latched fault (each with
its reason; only `reset()` clears them), the command watchdog, and counters. Every command goes
through `filter()` (or `hold()`), which never raises on a bad policy output: a wrong-shaped or
non-finite command latches a fault and sends zero torque. A wrong-shaped JointState or points
array is a programming error: it latches a fault too, then raises SafetyError.

Forced zero torque (e-stop, fault) is sent at once, not rate-limited, with enable=False (the
drives are asked to disable; the PR2 arm is counterbalanced, so zero torque holds it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from robot_app.errors import SafetyError
from robot_app.safety import pipeline
from robot_app.safety.limits import SafetyLimits
from robot_app.types import N_JOINTS, N_POINTS, JointState, SafeCommand, seal_command

_COUNTERS = (*pipeline.STAGE_NAMES, "watchdog_trips", "holds", "estops", "faults", "zeroed",
             "commands")


class SafetyLayer:
    """Filters every command to the arm. Times (`now`) are seconds on a monotonic clock."""

    def __init__(self, limits: SafetyLimits, clock: Callable[[], float] = time.monotonic) -> None:
        if not isinstance(limits, SafetyLimits):
            raise SafetyError(f"SafetyLayer needs SafetyLimits, got {type(limits).__name__}; "
                              "build them with SafetyLimits.from_task(task, calibration)")
        self.limits = limits
        self._clock = clock
        self._last = np.zeros(N_JOINTS)  # N·m, last command sent
        self._last.flags.writeable = False
        self._last_time: float | None = None  # s, when it was built
        self._last_fresh_time: float | None = None  # s, newest fresh command
        self._estop_reason = ""
        self._fault_reason = ""
        # The latched fault came only from the policy's output (a NaN action): in simulation
        # an episode boundary may clear it (clear_policy_fault). Any fault of the arm itself (a
        # stale joint, a drive fault, a bad state) stays latched until the operator's reset().
        self._fault_from_policy = False
        self._counters = dict.fromkeys(_COUNTERS, 0)

    # -- status --------------------------------------------------------------------------------
    @property
    def estopped(self) -> bool:
        return bool(self._estop_reason)

    @property
    def faulted(self) -> bool:
        return bool(self._fault_reason)

    @property
    def hardware_faulted(self) -> bool:
        """A fault of the arm or its data (not only a bad policy output) is latched."""
        return self.faulted and not self._fault_from_policy

    @property
    def reason(self) -> str:
        """Why the layer sends zero torque ("" when it does not)."""
        parts = []
        if self._estop_reason:
            parts.append(f"e-stop: {self._estop_reason}")
        if self._fault_reason:
            parts.append(f"fault: {self._fault_reason}")
        return "; ".join(parts)

    @property
    def counters(self) -> dict[str, int]:
        """A copy: per stage, how often it changed a command; watchdog_trips, holds, estops,
        faults (latches), zeroed (commands forced to zero) and commands (all built)."""
        return dict(self._counters)

    @property
    def last_command(self) -> tuple[np.ndarray, float | None]:
        """The last torques sent ((7,) N·m, read-only) and their time (s, None before any)."""
        return self._last, self._last_time

    # -- latches -------------------------------------------------------------------------------
    def estop(self, reason: str, now: float | None = None) -> SafeCommand:
        """Latch an e-stop at once (until reset()) and return the zero command to send now."""
        if not self._estop_reason:
            self._counters["estops"] += 1
            self._estop_reason = str(reason) or "unspecified"
        return self._zero(self._now(now), ("estop",))

    def restart(self) -> None:
        """The drives were (re)enabled from zero torque: rate-limit from zero again and restart
        the watchdog. Latches are untouched (only `reset()` clears them)."""
        last = np.zeros(N_JOINTS)
        last.flags.writeable = False
        self._last, self._last_time, self._last_fresh_time = last, None, None

    def reset(self) -> dict[str, str]:
        """Clear the e-stop and the fault; return the reasons cleared ("" where none was).

        The next command ramps up from the zero torque sent meanwhile (rate limit).
        """
        cleared = {"estop": self._estop_reason, "fault": self._fault_reason}
        self._estop_reason = self._fault_reason = ""
        self._fault_from_policy = False
        return cleared

    def clear_policy_fault(self) -> str:
        """Clear the fault latch only if a bad policy output alone set it (an episode boundary
        in simulation does this); return the reason cleared, "" if none. Never touches the
        e-stop or a fault of the arm itself."""
        if not (self._fault_reason and self._fault_from_policy):
            return ""
        cleared, self._fault_reason, self._fault_from_policy = self._fault_reason, "", False
        return cleared

    def _latch_fault(self, reason: str, *, from_policy: bool = False) -> None:
        if not self._fault_reason:  # keep the first cause
            self._counters["faults"] += 1
            self._fault_reason = reason
            self._fault_from_policy = from_policy
        elif not from_policy:
            self._fault_from_policy = False  # the arm faulted too: the operator must reset

    # -- commands ------------------------------------------------------------------------------
    def filter(self, torques: Any, state: JointState, points: Any = None,
               now: float | None = None, fresh: bool = True) -> SafeCommand:
        """The command to send for policy `torques` ((7,) N·m) in `state`.

        points: the object points ((9,) or (3, 3) m, base frame), checked against the workspace
        box if the limits have one. fresh=False marks `torques` as a repeat of an older command:
        it is resent through the pipeline while the newest fresh command is younger than
        watchdog_periods control periods, and replaced by a damping hold after that.
        Raises SafetyError only on a wrong-shaped state or points (a programming error).
        """
        now = self._now(now)
        q, qd = self._read_state(state)
        points = self._read_points(points)
        if self._estop_reason or self._fault_reason:
            return self._zero(now, ("estop",) if self._estop_reason else ("fault",))
        tau = self._read_torques(torques)
        if tau is None:
            return self._zero(now, ("finite",))
        if fresh:
            self._last_fresh_time = now
        elif self._last_fresh_time is None or not now - self._last_fresh_time < self.limits.watchdog_s:
            self._counters["watchdog_trips"] += 1
            return self._hold(q, qd, now, "watchdog")
        ctx = pipeline.StageContext(q, qd, points, self._last, self.limits)
        out, stages = pipeline.run(tau, ctx)
        if stages and stages[0] == "finite":
            self._latch_fault("policy torques are not finite (NaN or inf); check the policy "
                              "output and its inputs", from_policy=True)
            return self._zero(now, stages)
        return self._send(out, stages, now)

    def check_state(self, state: JointState) -> bool:
        """Latch a fault at once for a reading with faults or non-finite values (the control
        loop calls this on every read, so a fault latches when it is seen, not with the next
        command); True when the reading is usable. Raises SafetyError on a wrong-shaped state."""
        faulted_before = self.faulted
        self._read_state(state)
        return not (self.faulted and not faulted_before) and state.ok

    def hold(self, state: JointState, now: float | None = None) -> SafeCommand:
        """A damping hold, -velocity_damping * qd, clamped and rate-limited: the command for
        reset pauses and while no policy is running. Zero torque if e-stopped or faulted."""
        now = self._now(now)
        q, qd = self._read_state(state)
        if self._estop_reason or self._fault_reason:
            return self._zero(now, ("estop",) if self._estop_reason else ("fault",))
        self._counters["holds"] += 1
        return self._hold(q, qd, now, "hold")

    # -- helpers -------------------------------------------------------------------------------
    def _now(self, now: float | None) -> float:
        return self._clock() if now is None else float(now)

    def _hold(self, q: np.ndarray, qd: np.ndarray, now: float, why: str) -> SafeCommand:
        ctx = pipeline.StageContext(q, qd, None, self._last, self.limits)
        out, stages = pipeline.run(pipeline.damping_hold(ctx), ctx, pipeline.HOLD_STAGES)
        return self._send(out, (why, *stages), now)

    def _send(self, tau: np.ndarray, stages: tuple[str, ...], now: float) -> SafeCommand:
        # Defense in depth (libfranka's last step): the stages guarantee this, a bug must not
        # reach the drives. NaN compares False, so this also checks that tau is finite.
        if not (np.abs(tau) <= self.limits.torque_limit_nm).all():
            self._latch_fault(f"internal: the pipeline produced {tau}; report this bug")
            return self._zero(now, ("fault",))
        counters = self._counters
        for name in stages:
            if name in counters:  # "watchdog" and "hold" are counted where they are decided
                counters[name] += 1
        return self._record(tau, stages, "", True, now)

    def _zero(self, now: float, stages: tuple[str, ...]) -> SafeCommand:
        self._counters["zeroed"] += 1
        if "finite" in stages:
            self._counters["finite"] += 1
        return self._record(np.zeros(N_JOINTS), stages, self.reason, False, now)

    def _record(self, tau: np.ndarray, stages: tuple[str, ...], zero_reason: str, enable: bool,
                now: float) -> SafeCommand:
        command = seal_command(tau, stages, zero_reason, enable, self.limits.torque_limit_nm)
        last = command.torques.copy()
        last.flags.writeable = False
        self._last, self._last_time = last, now
        self._counters["commands"] += 1
        return command

    def _read_state(self, state: JointState) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) as float64 (7,) arrays; latches a fault on a faulty or non-finite reading."""
        try:
            q = np.asarray(state.q, dtype=np.float64)
            qd = np.asarray(state.qd, dtype=np.float64)
            faults = state.faults
        except (AttributeError, TypeError, ValueError) as exc:
            self._latch_fault(f"not a JointState: {exc}")
            raise SafetyError(f"SafetyLayer needs a JointState with q and qd of 7 numbers (rad, "
                              f"rad/s); got {type(state).__name__} ({exc}); fix the caller") from None
        if q.shape != (N_JOINTS,) or qd.shape != (N_JOINTS,):
            self._latch_fault(f"wrong-shaped JointState (q {q.shape}, qd {qd.shape})")
            raise SafetyError(f"JointState.q and .qd must have shape ({N_JOINTS},), got q "
                              f"{q.shape} and qd {qd.shape}; fix the backend that built it")
        if faults:
            self._latch_fault(f"joint state faults: {'; '.join(map(str, faults))}")
        elif not (np.isfinite(q).all() and np.isfinite(qd).all()):
            self._latch_fault("joint state q or qd is not finite; check the encoders and the "
                              "backend")
        return q, qd

    def _read_points(self, points: Any) -> np.ndarray | None:
        if points is None:
            return None
        arr = np.asarray(points, dtype=np.float64)
        if arr.shape not in ((3 * N_POINTS,), (N_POINTS, 3)):
            self._latch_fault(f"wrong-shaped object points {arr.shape}")
            raise SafetyError(f"points must be the {N_POINTS} object points as (9,) or (3, 3) m, "
                              f"base frame; got shape {arr.shape}; fix the caller")
        return arr.reshape(N_POINTS, 3)

    def _read_torques(self, torques: Any) -> np.ndarray | None:
        """Policy torques as a float64 (7,) array, or None after latching a fault (never raises)."""
        try:
            arr = np.asarray(torques)
            if arr.dtype.kind not in "iuf" or arr.shape != (N_JOINTS,):
                raise ValueError(f"need {N_JOINTS} real numbers, got dtype {arr.dtype} and "
                                 f"shape {arr.shape}")
            return arr.astype(np.float64)  # a copy: the caller may reuse its buffer
        except Exception as exc:  # noqa: BLE001 - a bad policy output must not crash the loop
            self._latch_fault(f"policy torques are not {N_JOINTS} numbers ({exc}); check the "
                              "policy output", from_policy=True)
            return None
