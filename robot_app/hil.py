"""Hardware in the loop, without the hardware: the real CAN driver against simulated drives.

Everything runs in one process (python-can's `virtual` interface does not cross processes):

    ControlLoop -> SafetyLayer -> CanBackend -> [tap] -> [FaultInjectingBus] -> virtual bus
                                                                                    |
                                              SimMotorNode (MuJoCo drives) <- virtual bus

    with simulated_can_arm("reach", "pr2_left_arm.example", mode="lockstep") as (backend, node):
        ...                                  # a connected CanBackend and its running drives
    report = run_hil_session("reach", seconds=5.0, inject="drop=0.1")   # a JSON-able dict
    report = run_hil_session("reach", seconds=5.0, log="hil.blf")  # and a flight log of the bus
    latency = estop_latency(trials=20)   # E-STOP request -> first zero-torque frame on the bus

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
import random
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

from robot_app.calibration import Calibration
from robot_app.control import ControlLoop, ControlLoopError
from robot_app.control.operator import ArmWatch, EventArmSignals
from robot_app.control.pd import PDController
from robot_app.errors import BackendError, ConfigError
from robot_app.hal.base import BackendState
from robot_app.hal.can import frames
from robot_app.hal.can.faults import FaultSpec
from robot_app.hal.can.simulated import simulated_can_arm
from robot_app.kinematics import ArmKinematics, target_points
from robot_app.live import EstopFlag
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


@dataclasses.dataclass
class _TickCounts:
    """What a HIL session counts per tick (kept by _drive even when the loop ends on an error)."""

    ticks: int = 0
    zero_ticks: int = 0  # commands of all-zero torque
    first_fault_tick: int | None = None  # the first tick the safety layer was latched
    nonzero_after_fault: int = 0  # non-zero commands after it (0 expected)


def _drive(loop: ControlLoop, policy, arm, seconds: float, fault_onset_s: float,
           counts: _TickCounts) -> None:
    """Tick `loop` with `policy` for `seconds` of wall time, starting the arm's injected faults
    `fault_onset_s` s in; counts into `counts` as it goes."""
    loop.start()
    started = time.monotonic()
    while (now := time.monotonic()) - started < seconds:
        if not arm.faults_active and now - started >= fault_onset_s:
            arm.start_faults()
        command = loop.tick(policy).command
        counts.ticks += 1
        zero = not np.any(command.torques)
        counts.zero_ticks += zero
        if counts.first_fault_tick is None and loop.safety.faulted:
            counts.first_fault_tick = counts.ticks - 1
        elif counts.first_fault_tick is not None:
            counts.nonzero_after_fault += not zero


def run_hil_session(task: str | Task = "reach", seconds: float = 5.0,
                    inject: str | FaultSpec | None = None, calibration: str | Calibration = "sim",
                    seed: int = 0, *, fault_onset_s: float = DEFAULT_FAULT_ONSET_S,
                    state_timeout_s: float | None = None, log: str | Path | None = None) -> dict:
    """Run the control stack over CAN against realtime simulated drives for `seconds` (wall).

    The policy is a PD sway around the task's initial configuration (SwayPolicy); the loop
    runs at the task rate, paced, through the SafetyLayer. Injected faults (a FaultSpec or
    its text, e.g. "drop=0.1"; its seed defaults to `seed`) begin `fault_onset_s` s after the
    loop started, so detection is measured against a healthy start (and a delay shows as the
    gap it opens). Bus faults are data: the session never raises on them; an activation that
    fails or a ControlLoopError caused by a BackendError ends the run early, named in
    report["error"]. Other exceptions (bugs) propagate. log: the driver records the bus to this
    .blf or .asc file (python-can's writers), and on a safety fault the loop writes the flight
    log of its last ticks beside it, to <log stem>-faults/<time>-<kind>.json.

    Returns a JSON-serialisable dict: ticks, robot_seconds (the drives' simulated time during
    the loop), zero_torque_ticks (commands of all-zero torque), skipped_writes (ticks not
    written, backend in FAULT), first_fault_tick (first tick the safety layer was latched),
    nonzero_after_fault (non-zero commands after it: 0 expected), applied_torques_at_end_nm
    (what the drives output as the loop ended), timing (ControlLoop.timing(), ms),
    round_trip_ms and state_latency_ms (median, p99, max; see the module docstring), driver
    (CanBackend counters), injected (per fault kind), safety (counters, faulted, reason),
    backend (final state and fault reason), node (SimMotorNode counters), error, flight_log
    (the bus log's path or None) and fault_logs (the flight-log files written).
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
    log = None if log is None else Path(log)
    report["flight_log"] = None if log is None else str(log)
    with simulated_can_arm(task, calibration, mode="realtime", inject=spec, faults_active=False,
                           state_timeout_s=state_timeout_s, log_path=log) as arm:
        backend, node = arm
        report["calibration"] = backend.calibration.robot_id
        safety = SafetyLayer(SafetyLimits.from_task(task, backend.calibration))
        loop = ControlLoop(backend, ArmKinematics.from_task(task), safety,
                           rate_hz=task.control.rate_hz, paced=True,
                           fault_dir=None if log is None else log.parent / f"{log.stem}-faults")
        policy = SwayPolicy(task, _sway_offset(task, seed),
                            round(SWAY_HALF_PERIOD_S / task.control_period_s))
        sim_start = node.sim.time_s
        counts = _TickCounts()
        try:
            _drive(loop, policy, arm, seconds, fault_onset_s, counts)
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
        "ticks": counts.ticks, "zero_torque_ticks": counts.zero_ticks,
        "skipped_writes": loop.skipped_writes, "first_fault_tick": counts.first_fault_tick,
        "nonzero_after_fault": counts.nonzero_after_fault,
        "timing": timing,
        "round_trip_ms": {**_percentiles_ms(trips), "answered": len(trips), "writes": writes,
                          "unanswered": unanswered},
        "state_latency_ms": _percentiles_ms(latencies),
        "driver": backend.counters, "injected": arm.injected,
        "safety": {**safety.counters, "faulted": safety.faulted, "reason": safety.reason},
        "node": dict(node.counters), "fault_logs": [str(path) for path in loop.fault_logs],
    })
    return _jsonable(report)


# -- E-STOP latency on the wire --------------------------------------------------------------
REQUEST_MODES = ("timer", "between", "policy")


class CommandWatch:
    """A second node on the virtual bus that sees every JointCommand set the driver sends:
    per set (one seq), the wall time (time.time(), the virtual bus's stamp) of its first frame
    and whether all 7 torques are zero. `sets_after(t)`: the sets whose first frame was sent
    at or after wall time t, oldest first, as (stamp, all_zero)."""

    def __init__(self, channel: str, node_ids: tuple[int, ...]) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._first_id = frames.frame_id(frames.JOINT_COMMAND, node_ids[0])
        self._command_ids = {frames.frame_id(frames.JOINT_COMMAND, n) for n in node_ids}
        self._lock = threading.Lock()
        self._sets: list[list] = []  # [stamp, zero frames, frames]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-command-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.02)
            if msg is None or msg.arbitration_id not in self._command_ids:
                continue
            frame = frames.decode_message(msg)
            zero = frame.signals["torque"] == 0.0
            with self._lock:
                if msg.arbitration_id == self._first_id or not self._sets:
                    self._sets.append([msg.timestamp, 0, 0])
                entry = self._sets[-1]
                entry[1] += zero
                entry[2] += 1

    def sets_after(self, wall: float) -> list[tuple[float, bool]]:
        with self._lock:
            return [(stamp, zeros == n == N_JOINTS) for stamp, zeros, n in self._sets
                    if stamp >= wall]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


def _wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def estop_latency(task: str | Task = "reach", trials: int = 10,
                  calibration: str | Calibration = "sim", seed: int = 0, *,
                  request: str = "timer", channel: str = "signals",
                  state_timeout_s: float = 1.0) -> dict:
    """Measure the operator's E-STOP in HIL: from the request to the first zero-torque command
    set on the virtual bus, against realtime simulated drives, the loop paced at the task rate.

    Each trial enables the arm, sways it (non-zero torques from the first tick), posts one
    E-STOP request, ticks until the loop is e-stopped and a zero-torque set is on the bus, then
    resets (the operator's reset: clear_estop, then start enables the drives again). The
    request goes the way an operator's does: channel "signals" (EventArmSignals, the panel's
    own runs) or "flag" (the run folder's EstopFlag, any other process), read by the ArmWatch
    guard before every command. request: "timer" posts it from another thread at a random
    instant of a random tick (the realistic case, and the benchmark's); "between" after a tick
    returned, before the next; "policy" inside the policy call, while the tick is being
    computed (both deterministic: the next command set must be zero). A trial in which the arm
    faulted before the request (a stall of this loaded process beyond state_timeout_s, s: the
    driver's state timeout, generous so that it is rare) measures nothing: it is discarded,
    counted in "discarded", and run again (at most `trials` times over).

    Returns a JSON-able dict: period_ms, trials (each: latency_ms from the request to the
    first zero-torque set's first frame, nonzero_sets_after_request (sets sent after the
    request before the first zero one: 0, or 1 when a "timer" request came between a tick's
    guard and its write), ticks_begun_after_request (loop ticks begun after the request up to
    the one that sent zero torque: 0 when the tick in progress did, 1 when the next one did)),
    latency_ms (median, p95, max), and the worst nonzero_sets_after_request and
    ticks_begun_after_request over the trials. The zero-torque set is the one CanBackend sends when
    the loop's e-stop trips the drives' own ESTOP (ArmControl estop, then zero torque, then
    disable), on the tick whose guard saw the request.
    Raises ConfigError on a bad request, channel or trials.
    """
    if request not in REQUEST_MODES:
        raise ConfigError(f"request must be one of {REQUEST_MODES}, got {request!r}")
    if channel not in ("signals", "flag"):
        raise ConfigError(f"channel must be 'signals' or 'flag', got {channel!r}")
    if not (isinstance(trials, int) and trials >= 1):
        raise ConfigError(f"trials must be a whole number >= 1, got {trials!r}")
    task = load_task(task) if isinstance(task, str) else task
    rng = random.Random(seed)
    results = []
    with tempfile.TemporaryDirectory(prefix="robot_app_estop_") as folder, \
            simulated_can_arm(task, calibration, mode="realtime",
                              state_timeout_s=state_timeout_s) as arm:
        backend = arm.backend
        loop = ControlLoop(backend, ArmKinematics.from_task(task),
                           SafetyLayer(SafetyLimits.from_task(task, backend.calibration)),
                           rate_hz=task.control.rate_hz, paced=True)
        signals = EventArmSignals() if channel == "signals" else None
        flag = EstopFlag.open(folder) if channel == "flag" else None
        ArmWatch(loop, target_points(task), arm=signals, estop_flag=flag)
        watch = CommandWatch(arm.channel, backend.calibration.node_ids)
        discarded = 0
        try:
            while len(results) < trials:
                if discarded > trials:
                    raise RuntimeError(f"estop_latency: the arm faulted in {discarded} trials "
                                       f"before the request (last: {loop.safety.reason}); is "
                                       f"the machine overloaded?")
                result = _estop_trial(loop, task, watch, signals, flag, request, rng,
                                      seed + len(results) + discarded)
                if result is None:
                    discarded += 1
                else:
                    results.append(result)
        finally:
            watch.close()
            loop.stop()
    latencies = [r["latency_ms"] for r in results]
    return _jsonable({
        "task": task.name, "request": request, "channel": channel, "discarded": discarded,
        "period_ms": task.control_period_s * 1e3, "trials": results,
        "latency_ms": {"median": float(np.median(latencies)),
                       "p95": float(np.percentile(latencies, 95)), "max": float(max(latencies))},
        "nonzero_sets_after_request": max(r["nonzero_sets_after_request"] for r in results),
        "ticks_begun_after_request": max(r["ticks_begun_after_request"] for r in results)})


def _estop_trial(loop: ControlLoop, task: Task, watch: CommandWatch, signals, flag,
                 request: str, rng: random.Random, seed: int) -> dict | None:
    """One E-STOP trial of estop_latency (see there); None when the arm faulted first."""
    policy = SwayPolicy(task, _sway_offset(task, seed),
                        round(SWAY_HALF_PERIOD_S / task.control_period_s))
    posted: dict = {}

    def post() -> None:  # ticks: those ended so far; in_tick: one is in progress
        posted["wall"], posted["ticks"], posted["in_tick"] = time.time(), ticks, in_tick
        if signals is not None:
            signals.set(estop=True, reset=False)
        else:
            flag.set("estop latency trial", who="robot_app.hil")

    def acting(observation):
        if request == "policy" and ticks == at and not posted:
            post()
        return policy(observation)

    loop.start()
    at, ticks, in_tick = 3 + rng.randrange(4), 0, False
    timer = None
    def zero_seen() -> bool:
        return any(zero for _, zero in watch.sets_after(posted["wall"]))

    while True:
        if ticks == at and request == "timer" and timer is None:
            timer = threading.Timer(rng.uniform(0.0, loop.wall_period_s), post)
            timer.start()
        in_tick = True
        loop.tick(acting)
        ticks, in_tick = ticks + 1, False
        if ticks == at and request == "between":
            post()
        # the e-stop latched: wait (briefly) for the watcher to see its zero set on the bus
        if posted and loop.estopped and _wait_for(zero_seen, 1.0):
            break
        if loop.fault_latched:  # a fault stopped the arm first: this trial measures nothing
            if timer is not None:
                timer.cancel()
            _operator_reset(loop, signals, flag)
            return None
        if ticks > at + 50:
            raise RuntimeError("estop_latency: no zero-torque command set 50 ticks after the "
                               "request; the E-STOP path is broken")
    sets = watch.sets_after(posted["wall"])
    first_zero = next(i for i, (_, zero) in enumerate(sets) if zero)
    result = {"latency_ms": (sets[first_zero][0] - posted["wall"]) * 1e3,
              "nonzero_sets_after_request": first_zero,
              "ticks_begun_after_request": ticks - posted["ticks"] - posted["in_tick"]}
    _operator_reset(loop, signals, flag)
    return result


def _operator_reset(loop: ControlLoop, signals, flag) -> None:
    if signals is not None:
        signals.set(estop=False, reset=True)
    else:
        flag.reset(who="robot_app.hil")
    loop.clear_estop()
    if signals is not None:
        signals.reset_done()


def _jsonable(value):
    """numpy scalars -> Python numbers, recursively (json.dumps then works, allow_nan aside)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
