"""Hardware in the loop, without the hardware: the real CAN driver against simulated drives.

Everything runs in one process (python-can's `virtual` interface does not cross processes):

    ControlLoop -> SafetyLayer -> CanBackend -> [tap] -> [FaultInjectingBus] -> virtual bus
                                                                                    |
                                              SimMotorNode (MuJoCo drives) <- virtual bus

    with simulated_can_arm("reach", "pr2_left_arm.example", mode="lockstep") as (backend, node):
        ...                                  # a connected CanBackend and its running drives
    report = run_hil_session("reach", seconds=5.0, inject="drop=0.1")   # a JSON-able dict

The calibration keeps its node ids, directions, gear ratios and limits; only its bus moves to
a fresh virtual channel (and its state timeout gets a floor, see SIM_STATE_TIMEOUT_FLOOR_S).

Round trip (`round_trip_ms` of the report): measured at the wire by a tap on the driver's bus,
from just before the first JointCommand frame of a command set is sent, to the moment the
driver's bus has delivered, for every joint, a valid JointState frame that the drive sent
after that instant (the virtual bus stamps each frame with its send time; the tap sits above
the fault injector, so it sees what the driver sees and a frame held back by an injected delay
does not count as fresh). From then on a read() holds only states newer than the write. In
lockstep it is command -> one physics step -> states. In realtime the drives publish on their
own 100 Hz clock, as real drives do, so it is mostly the wait for the next publication: the
loop's phase against that clock is set when activate() returns on a state, so a session sees
a nearly constant 10 ms minus the tick's work before its write. `state_latency_ms` is the
transport alone: each JointState frame's send stamp -> its delivery to the driver.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from robot_app.calibration import Calibration
from robot_app.control import ControlLoop, ControlLoopError
from robot_app.control.pd import PDController
from robot_app.errors import BackendError, ConfigError
from robot_app.hal.base import BackendState
from robot_app.hal.can.faults import FaultSpec
from robot_app.hal.can.simulated import simulated_can_arm
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task, load_task
from robot_app.types import N_JOINTS

SWAY_RAD = 0.1  # rad, per joint: the offset of the session policy's second waypoint
SWAY_HALF_PERIOD_S = 1.0  # s, robot time, between the session policy's waypoint switches
DEFAULT_FAULT_ONSET_S = 0.5  # s after the loop started until injected faults begin


# -- the session -------------------------------------------------------------------------------
class SwayPolicy:
    """PD (PDController) towards task.initial_q + offset, then task.initial_q (rad), switching
    every `half_period_ticks` ticks: a hold with non-trivial torques from the first tick."""

    def __init__(self, task: Task, offset: np.ndarray, half_period_ticks: int) -> None:
        q0 = task.initial_q
        self.pd = PDController(task, [q0 + np.asarray(offset, dtype=float), q0])
        self.half_period_ticks = max(1, int(half_period_ticks))
        self.ticks = 0

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        self.pd.index = (self.ticks // self.half_period_ticks) % 2
        self.ticks += 1
        return self.pd(observation)


def _sway_offset(task: Task, seed: int) -> np.ndarray:
    """SWAY_RAD per joint with random signs, flipped where it would leave the joint's range."""
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], N_JOINTS)
    offset = SWAY_RAD * signs
    kin = ArmKinematics.from_task(task)
    q0 = task.initial_q
    outside = (q0 + offset > kin.upper - 2 * SWAY_RAD) | (q0 + offset < kin.lower + 2 * SWAY_RAD)
    return np.where(outside, -offset, offset)


def _fault_spec(inject: str | FaultSpec | None, seed: int) -> FaultSpec | None:
    if inject is None or isinstance(inject, FaultSpec):
        return inject
    spec = FaultSpec.parse(inject)
    has_seed = any(part.strip().startswith("seed=") for part in inject.split(","))
    return spec if has_seed else dataclasses.replace(spec, seed=seed)


def _percentiles_ms(values_s: list[float]) -> dict[str, float | None]:
    if not values_s:
        return {"median": None, "p99": None, "max": None}
    ms = np.asarray(values_s) * 1e3
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max())}


def run_hil_session(task: str | Task = "reach", seconds: float = 5.0,
                    inject: str | FaultSpec | None = None, calibration: str | Calibration = "sim",
                    seed: int = 0, *, fault_onset_s: float = DEFAULT_FAULT_ONSET_S,
                    state_timeout_s: float | None = None) -> dict:
    """Run the control stack over CAN against realtime simulated drives for `seconds` (wall).

    The policy is a PD sway around the task's initial configuration (SwayPolicy); the loop
    runs at the task rate, paced, through the SafetyLayer. Injected faults (a FaultSpec or
    its text, e.g. "drop=0.1"; its seed defaults to `seed`) begin `fault_onset_s` s after the
    loop started, so detection is measured against a healthy start (and a delay shows as the
    gap it opens). Bus faults are data: the session never raises on them; an activation that
    fails or a ControlLoopError caused by a BackendError ends the run early, named in
    report["error"]. Other exceptions (bugs) propagate.

    Returns a JSON-serialisable dict: ticks, robot_seconds (the drives' simulated time during
    the loop), zero_torque_ticks (commands of all-zero torque), skipped_writes (ticks not
    written, backend in FAULT), first_fault_tick (first tick the safety layer was latched),
    nonzero_after_fault (non-zero commands after it: 0 expected), applied_torques_at_end_nm
    (what the drives output as the loop ended), timing (ControlLoop.timing(), ms),
    round_trip_ms and state_latency_ms (median, p99, max; see the module docstring), driver
    (CanBackend counters), injected (per fault kind), safety (counters, faulted, reason),
    backend (final state and fault reason), node (SimMotorNode counters), error.
    Raises ConfigError on a bad task, calibration, fault text, seconds or fault_onset_s.
    """
    task = load_task(task) if isinstance(task, str) else task
    spec = _fault_spec(inject, seed)
    if not (np.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"seconds must be a finite number > 0, got {seconds!r}")
    if not (np.isfinite(fault_onset_s) and fault_onset_s >= 0):
        raise ConfigError(f"fault_onset_s must be a finite number >= 0 s, got {fault_onset_s!r}")
    report: dict = {"task": task.name, "seconds": float(seconds),
                    "inject": None if spec is None else dataclasses.asdict(spec),
                    "fault_onset_s": float(fault_onset_s), "error": None}
    zero_ticks = nonzero_after_fault = ticks = 0
    first_fault_tick = None
    with simulated_can_arm(task, calibration, mode="realtime", inject=spec, faults_active=False,
                           state_timeout_s=state_timeout_s) as arm:
        backend, node = arm
        report["calibration"] = backend.calibration.robot_id
        safety = SafetyLayer(SafetyLimits.from_task(task, backend.calibration))
        loop = ControlLoop(backend, ArmKinematics.from_task(task), safety,
                           rate_hz=task.control.rate_hz, paced=True)
        policy = SwayPolicy(task, _sway_offset(task, seed),
                            round(SWAY_HALF_PERIOD_S / task.control_period_s))
        sim_start = node.sim.time_s
        try:
            loop.start()
            started = time.monotonic()
            while (now := time.monotonic()) - started < seconds:
                if not arm.faults_active and now - started >= fault_onset_s:
                    arm.start_faults()
                command = loop.tick(policy).command
                ticks += 1
                zero = not np.any(command.torques)
                zero_ticks += zero
                if first_fault_tick is None and safety.faulted:
                    first_fault_tick = ticks - 1
                elif first_fault_tick is not None:
                    nonzero_after_fault += not zero
        except BackendError as exc:  # activate(): the drives never became ready
            report["error"] = f"{type(exc).__name__}: {exc}"
        except ControlLoopError as exc:
            if not isinstance(exc.__cause__, BackendError):
                raise
            report["error"] = f"ControlLoopError: {exc.__cause__}"
        report["backend"] = {"state": backend.state.name, "fault_reason": backend.fault_reason}
        trips, writes, unanswered = list(arm.tap.round_trips_s), arm.tap.writes, arm.tap.unanswered
        latencies = list(arm.tap.state_latencies_s)
        report["applied_torques_at_end_nm"] = [float(t) for t in node.applied_torques]
        report["robot_seconds"] = node.sim.time_s - sim_start
        if backend.state != BackendState.DISCONNECTED:
            loop.stop()
        timing = loop.timing()
    # After exit: the receive threads have stopped, so counters and injections are final.
    report.update({
        "ticks": ticks, "zero_torque_ticks": zero_ticks, "skipped_writes": loop.skipped_writes,
        "first_fault_tick": first_fault_tick, "nonzero_after_fault": nonzero_after_fault,
        "timing": timing,
        "round_trip_ms": {**_percentiles_ms(trips), "answered": len(trips), "writes": writes,
                          "unanswered": unanswered},
        "state_latency_ms": _percentiles_ms(latencies),
        "driver": backend.counters, "injected": arm.injected,
        "safety": {**safety.counters, "faulted": safety.faulted, "reason": safety.reason},
        "node": dict(node.counters),
    })
    return _jsonable(report)


def _jsonable(value):
    """numpy scalars -> Python numbers, recursively (json.dumps then works, allow_nan aside)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
