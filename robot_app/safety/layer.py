"""The safety layer: the only state of the safety pipeline, and the only maker of SafeCommands.

It holds the last command sent and its time, a latched e-stop and a latched fault (each with
its reason; only `reset()` clears them), the command watchdog, and counters. Every command goes
through `filter()` (or `hold()`), which never raises on a bad policy output: a wrong-shaped or
non-finite command latches a fault and sends zero torque. A wrong-shaped JointState or points
array is a programming error: it latches a fault too, then raises SafetyError.

Two checks of the arm's data besides the pipeline:
- a command is built only from a state younger than limits.max_state_age_s (its `stamp` vs
  `now`): an older (or future-stamped) state gets zero torque, stage "stale_state". This is a
  hold, not a latch: the loop was late, the data is not wrong, and the next fresh state is used
  again (ramping up from zero). The drives' command watchdog covers a loop that stops.
- `check_torque(state)`, on every reading: a measured torque outside the envelope of the
  recent commands (see SafetyLimits) in torque_mismatch_periods consecutive readings latches a
  fault of the arm ("torque_mismatch"): a drive applies a torque we did not command.
Each latched fault has a kind (`fault_kind`): policy_output, joint_state, torque_mismatch,
internal; the control loop names its flight-log files after it.

Forced zero torque (e-stop, fault) is sent at once, not rate-limited, with enable=False (the
drives are asked to disable; the PR2 arm is counterbalanced, so zero torque holds it).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from robot_app.errors import SafetyError
from robot_app.safety import pipeline
from robot_app.safety.limits import SafetyLimits
from robot_app.types import (ARM_JOINT_NAMES, N_JOINTS, N_POINTS, JointState, SafeCommand,
                             seal_command)

_COUNTERS = (*pipeline.STAGE_NAMES, "watchdog_trips", "holds", "estops", "faults", "zeroed",
             "commands", "stale_states", "torque_mismatches")
# Commands whose envelope a measured torque is checked against: the newest and the two before,
# as a state read at one tick may have been measured before the last one or two commands
# reached a drive (a drive thread late under load; a real drive publishing on its own clock).
RECENT_COMMANDS = 3


class SafetyLayer:
    """Filters every command to the arm. Times (`now`) are seconds on a monotonic clock."""

    def __init__(self, limits: SafetyLimits, clock: Callable[[], float] = time.monotonic, *,
                 check_state_age: bool = True) -> None:
        """check_state_age: False for a backend whose physics waits for the commands (a
        simulator: Backend.physics_waits_for_commands), where a state's wall-clock age says
        nothing about the arm (a loaded CPU would otherwise zero torques at random)."""
        if not isinstance(limits, SafetyLimits):
            raise SafetyError(f"SafetyLayer needs SafetyLimits, got {type(limits).__name__}; "
                              "build them with SafetyLimits.from_task(task, calibration)")
        self.limits = limits
        self._clock = clock
        self.check_state_age = check_state_age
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
        self._fault_kind = ""
        # The newest commands sent, oldest first ((7,) N·m each): a measured torque is checked
        # against their envelope (a state may predate the newest commands' arrival).
        self._recent: deque[np.ndarray] = deque([self._last], maxlen=RECENT_COMMANDS)
        self._mismatch_run = np.zeros(N_JOINTS, dtype=int)  # consecutive disagreeing readings
        self._checked_time: float | None = None  # robot_time of the newest reading checked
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
    def fault_kind(self) -> str:
        """What latched: "estop" while e-stopped, else the fault's kind (policy_output,
        joint_state, torque_mismatch, internal), "" when nothing is latched."""
        return "estop" if self._estop_reason else self._fault_kind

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
        self._recent.clear()
        self._recent.append(last)
        self._mismatch_run[:] = 0

    def unsent(self) -> None:
        """The last command was not written (the backend was not ACTIVE: its drives output
        zero torque): compare measured torques, and rate-limit, from zero again."""
        last = np.zeros(N_JOINTS)
        last.flags.writeable = False
        self._last = last
        self._recent.clear()
        self._recent.append(last)

    def reset(self) -> dict[str, str]:
        """Clear the e-stop and the fault; return the reasons cleared ("" where none was).

        The next command ramps up from the zero torque sent meanwhile (rate limit).
        """
        cleared = {"estop": self._estop_reason, "fault": self._fault_reason}
        self._estop_reason = self._fault_reason = self._fault_kind = ""
        self._fault_from_policy = False
        self._mismatch_run[:] = 0
        return cleared

    def clear_policy_fault(self) -> str:
        """Clear the fault latch only if a bad policy output alone set it (an episode boundary
        in simulation does this); return the reason cleared, "" if none. Never touches the
        e-stop or a fault of the arm itself."""
        if not (self._fault_reason and self._fault_from_policy):
            return ""
        cleared, self._fault_reason, self._fault_from_policy = self._fault_reason, "", False
        self._fault_kind = ""
        return cleared

    def _latch_fault(self, reason: str, *, from_policy: bool = False,
                     kind: str = "joint_state") -> None:
        if not self._fault_reason:  # keep the first cause
            self._counters["faults"] += 1
            self._fault_reason = reason
            self._fault_from_policy = from_policy
            self._fault_kind = "policy_output" if from_policy else kind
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
        if not np.isfinite(tau).all():  # a bad policy output latches, stale state or not
            return self._policy_not_finite(now)
        stale = self._stale(state, now)
        if stale:
            return self._zero(now, ("stale_state",), stale)
        if fresh:
            self._last_fresh_time = now
        elif self._last_fresh_time is None or not now - self._last_fresh_time < self.limits.watchdog_s:
            self._counters["watchdog_trips"] += 1
            return self._hold(q, qd, now, "watchdog")
        ctx = pipeline.StageContext(q, qd, points, self._last, self.limits)
        out, stages = pipeline.run(tau, ctx)
        if stages and stages[0] == "finite":
            return self._policy_not_finite(now)
        return self._send(out, stages, now)

    def _policy_not_finite(self, now: float) -> SafeCommand:
        self._latch_fault("policy torques are not finite (NaN or inf); check the policy "
                          "output and its inputs", from_policy=True)
        return self._zero(now, ("finite",))

    def check_state(self, state: JointState) -> bool:
        """Latch a fault at once for a reading with faults or non-finite values (the control
        loop calls this on every read, so a fault latches when it is seen, not with the next
        command); True when the reading is usable. Raises SafetyError on a wrong-shaped state."""
        faulted_before = self.faulted
        self._read_state(state)
        return not (self.faulted and not faulted_before) and state.ok

    def check_torque(self, state: JointState) -> bool:
        """Compare the measured torques (state.tau, N·m) with the commands sent; the control
        loop calls this once per reading while the backend is ACTIVE. A joint whose measured
        torque lies outside the envelope of the last RECENT_COMMANDS commands (a state may
        predate the newest commands' arrival: drives publish on their own clock) by more than
        limits.torque_tolerance_nm, in limits.torque_mismatch_periods consecutive new readings,
        latches a fault of the arm (kind "torque_mismatch"). A reading whose robot_time did not
        advance (no new measurement), with faults (they latch on their own) or without a
        measured torque (NaN: no torque sensing) counts nothing. True while no such fault is
        latched."""
        try:
            tau = np.asarray(state.tau, dtype=np.float64)
            robot_time = float(state.robot_time)
        except (AttributeError, TypeError, ValueError):
            return True
        if (tau.shape != (N_JOINTS,) or state.faults or not np.isfinite(tau).all()
                or robot_time == self._checked_time):
            return not self._fault_kind == "torque_mismatch"
        self._checked_time = robot_time
        tolerance = self.limits.torque_tolerance_nm
        recent = np.array(self._recent)
        off = (tau < recent.min(axis=0) - tolerance) | (tau > recent.max(axis=0) + tolerance)
        self._mismatch_run = np.where(off, self._mismatch_run + 1, 0)
        self._counters["torque_mismatches"] += int(off.any())
        bad = np.flatnonzero(self._mismatch_run >= self.limits.torque_mismatch_periods)
        if bad.size:
            joints = "; ".join(f"{ARM_JOINT_NAMES[j]}: measured {tau[j]:+.3f} N·m, commanded "
                               f"{self._last[j]:+.3f} N·m" for j in bad)
            self._latch_fault(f"measured torque disagrees with the command in "
                              f"{self.limits.torque_mismatch_periods} readings ({joints}; "
                              f"tolerance {', '.join(f'{tolerance[j]:.2f}' for j in bad)} N·m): a "
                              "drive applies a torque we did not command (a second commander, "
                              "a drive fault or a wrong calibration); check the drive and its "
                              "wiring before the reset", kind="torque_mismatch")
        return not self._fault_kind == "torque_mismatch"

    def hold(self, state: JointState, now: float | None = None) -> SafeCommand:
        """A damping hold, -velocity_damping * qd, clamped and rate-limited: the command for
        reset pauses and while no policy is running. Zero torque if e-stopped or faulted."""
        now = self._now(now)
        q, qd = self._read_state(state)
        if self._estop_reason or self._fault_reason:
            return self._zero(now, ("estop",) if self._estop_reason else ("fault",))
        stale = self._stale(state, now)
        if stale:
            return self._zero(now, ("stale_state",), stale)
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
            self._latch_fault(f"internal: the pipeline produced {tau}; report this bug",
                              kind="internal")
            return self._zero(now, ("fault",))
        counters = self._counters
        for name in stages:
            if name in counters:  # "watchdog" and "hold" are counted where they are decided
                counters[name] += 1
        return self._record(tau, stages, "", True, now)

    def _zero(self, now: float, stages: tuple[str, ...], why: str = "") -> SafeCommand:
        self._counters["zeroed"] += 1
        if "finite" in stages:
            self._counters["finite"] += 1
        return self._record(np.zeros(N_JOINTS), stages, why or self.reason, False, now)

    def _stale(self, state: JointState, now: float) -> str:
        """Why the state is too old to build a command from ("" when it is fresh enough)."""
        if not self.check_state_age:
            return ""
        limit = self.limits.max_state_age_s
        try:
            age = now - float(state.stamp)
        except (TypeError, ValueError):
            age = float("nan")
        if -limit <= age <= limit:  # NaN compares False: a state without a stamp is stale
            return ""
        self._counters["stale_states"] += 1
        when = (f"{age:.3f} s old" if age > 0 else
                f"stamped {-age:.3f} s in the future (another clock?)" if age < 0 else "no stamp")
        return (f"stale state: {when}, limit {limit:g} s; the control loop was late (or the "
                "backend stamps states with another clock than time.monotonic())")

    def _record(self, tau: np.ndarray, stages: tuple[str, ...], zero_reason: str, enable: bool,
                now: float) -> SafeCommand:
        command = seal_command(tau, stages, zero_reason, enable, self.limits.torque_limit_nm)
        last = command.torques.copy()
        last.flags.writeable = False
        self._last, self._last_time = last, now
        self._recent.append(last)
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
