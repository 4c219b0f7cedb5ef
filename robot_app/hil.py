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

import contextlib
import dataclasses
import itertools
import os
import threading
import time
from collections import deque
from collections.abc import Iterator

import can
import numpy as np

from robot_app.calibration import Calibration, load_calibration
from robot_app.control import ControlLoop, ControlLoopError
from robot_app.control.pd import PDController
from robot_app.errors import BackendError, ConfigError
from robot_app.hal.base import BackendState
from robot_app.hal.can import CanBackend, frames
from robot_app.hal.can.faults import FAULT_KINDS, FaultInjectingBus, FaultSpec
from robot_app.hal.sim_node import MODES, SimMotorNode
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task, load_task
from robot_app.types import N_JOINTS

# s. Real-bus state timeouts (10-50 ms) assume drives on their own hardware; here drives,
# driver, physics and the control loop share one Python process and its GIL, where a stall of
# a few tens of ms is ordinary on a loaded machine. Below this the driver would report
# scheduling hiccups as stale joints.
SIM_STATE_TIMEOUT_FLOOR_S = 0.1
SWAY_RAD = 0.1  # rad, per joint: the offset of the session policy's second waypoint
SWAY_HALF_PERIOD_S = 1.0  # s, robot time, between the session policy's waypoint switches
DEFAULT_FAULT_ONSET_S = 0.5  # s after the loop started until injected faults begin

_channels = itertools.count()


# -- the wire tap ------------------------------------------------------------------------------
class RoundTripTap(can.BusABC):
    """Wraps the driver's bus and times command set -> fresh state of every joint (see the
    module docstring). `round_trips_s`: one value per answered command set; `writes`: command
    sets sent; a set not fully answered before the next one is counted in `unanswered`.
    `state_latencies_s`: per JointState frame, its send stamp -> its delivery to the driver
    (transport only, injected delays included). Both keep the newest HISTORY values."""

    HISTORY = 100_000

    def __init__(self, bus: can.BusABC, calibration: Calibration, **kwargs) -> None:
        self.inner = bus
        node_ids = calibration.node_ids
        self._first_command_id = frames.frame_id(frames.JOINT_COMMAND, node_ids[0])
        self._joint_of_state_id = {frames.frame_id(frames.JOINT_STATE, n): j
                                   for j, n in enumerate(node_ids)}
        self._lock = threading.Lock()
        self._sent_wall = 0.0  # time.time() of the newest command set (frame stamps are wall)
        self._sent_mono = 0.0  # time.monotonic() of the same instant, for the duration
        self._waiting: set[int] = set()
        self.round_trips_s: deque[float] = deque(maxlen=self.HISTORY)
        self.state_latencies_s: deque[float] = deque(maxlen=self.HISTORY)
        self.writes = 0
        self.unanswered = 0
        self.channel_info = f"tap({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None), **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self._first_command_id and not msg.is_extended_id:
            with self._lock:
                self.unanswered += bool(self._waiting)
                self.writes += 1
                self._sent_wall, self._sent_mono = time.time(), time.monotonic()
                self._waiting = set(range(N_JOINTS))
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        msg = self.inner.recv(timeout=timeout)
        if msg is not None:
            self._on_receive(msg)
        return msg, False

    def _on_receive(self, msg: can.Message) -> None:
        j = self._joint_of_state_id.get(msg.arbitration_id)
        if j is None or msg.is_extended_id:
            return
        self.state_latencies_s.append(time.time() - msg.timestamp)
        with self._lock:
            if j not in self._waiting or msg.timestamp < self._sent_wall:
                return
            try:  # a corrupted frame is no answer
                frames.decode_message(msg)
            except frames.MalformedFrame:
                return
            self._waiting.discard(j)
            if not self._waiting:
                self.round_trips_s.append(time.monotonic() - self._sent_mono)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


# -- the rig -----------------------------------------------------------------------------------
class SimulatedArm:
    """What `simulated_can_arm` yields. Unpacks as (backend, node); also holds the channel,
    the fault injector (None without `inject`) and the round-trip tap."""

    def __init__(self, backend: CanBackend, node: SimMotorNode, channel: str,
                 fault_bus: FaultInjectingBus | None, tap: RoundTripTap) -> None:
        self.backend, self.node, self.channel = backend, node, channel
        self.fault_bus, self.tap = fault_bus, tap
        self._armed: tuple[FaultSpec, object] | None = None

    def __iter__(self) -> Iterator:
        return iter((self.backend, self.node))

    @property
    def injected(self) -> dict[str, int]:
        """Faults injected so far, per kind (all zero without an injector)."""
        counts = self.fault_bus.injected if self.fault_bus is not None else {}
        return {kind: int(counts.get(kind, 0)) for kind in FAULT_KINDS}

    @property
    def faults_active(self) -> bool:
        return self.fault_bus is not None and self._armed is None

    def _hold_faults(self) -> None:
        bus = self.fault_bus
        self._armed = (bus.spec, bus.silenced_id)
        bus.spec, bus.silenced_id = FaultSpec(seed=bus.spec.seed), None  # passes frames through

    def start_faults(self) -> None:
        """Begin injecting (for an arm opened with faults_active=False); no-op otherwise."""
        if self.fault_bus is not None and self._armed is not None:
            self.fault_bus.spec, self.fault_bus.silenced_id = self._armed
            self._armed = None


def sim_calibration(calibration: str | Calibration, channel: str,
                    state_timeout_s: float | None = None) -> Calibration:
    """`calibration` (a name, path or Calibration) with its bus on virtual `channel`; node ids,
    directions, gear ratios and limits unchanged. state_timeout_s (s): None keeps the
    calibration's, raised to at least SIM_STATE_TIMEOUT_FLOOR_S."""
    cal = load_calibration(calibration) if not isinstance(calibration, Calibration) else calibration
    timeout = (max(cal.bus.state_timeout_s, SIM_STATE_TIMEOUT_FLOOR_S) if state_timeout_s is None
               else float(state_timeout_s))
    if not (np.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"state_timeout_s must be a finite number > 0 s, got {state_timeout_s!r}")
    bus = cal.bus.model_copy(update={"interface": "virtual", "channel": channel,
                                     "state_timeout_s": timeout})
    return cal.model_copy(update={"bus": bus})


@contextlib.contextmanager
def simulated_can_arm(task: Task | str, calibration: str | Calibration = "sim", *,
                      mode: str = "realtime", inject: FaultSpec | str | None = None,
                      channel: str | None = None, faults_active: bool = True,
                      state_timeout_s: float | None = None, **node_options) -> Iterator[SimulatedArm]:
    """A connected CanBackend talking to started SimMotorNode drives over a virtual bus.

    Args:
        task: the task (or its name) whose scene the drives simulate.
        calibration: a calibration name, path or Calibration, used by both sides; its bus is
            moved to the virtual `channel` (see `sim_calibration`).
        mode: the node's mode, "realtime" or "lockstep" (lockstep: the driver's read() waits
            for the states that answer the last write, sync_states=True).
        inject: faults to inject into the frames the driver receives (FaultInjectingBus), a
            FaultSpec or its text ("drop=0.1,silence=l_wrist_roll_joint").
        channel: the virtual channel; None picks a unique one.
        faults_active: False keeps the injector dormant until `SimulatedArm.start_faults()`.
        state_timeout_s: the driver's state timeout (s); None: see `sim_calibration`.
        node_options: passed to SimMotorNode (watchdog_s, state_rate_hz).

    Yields a SimulatedArm, which unpacks as (backend, node); the backend is connected (not
    active). On exit the backend is disconnected (zero torque, disabled), the node stopped and
    every bus shut down. Raises ConfigError on a bad mode, calibration or fault text.
    """
    if isinstance(inject, str):
        inject = FaultSpec.parse(inject)
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    task = load_task(task) if isinstance(task, str) else task
    channel = channel or f"robot_app_hil_{os.getpid()}_{next(_channels)}"
    cal = sim_calibration(calibration, channel, state_timeout_s)
    with contextlib.ExitStack() as stack:
        def open_bus() -> can.BusABC:
            bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            stack.callback(bus.shutdown)  # runs after the backend and node callbacks below
            return bus

        node_bus = open_bus()
        driver_bus: can.BusABC = open_bus()
        fault_bus = None
        if inject is not None:
            driver_bus = fault_bus = FaultInjectingBus(driver_bus, inject, cal)
            stack.callback(fault_bus.shutdown)
        tap = RoundTripTap(driver_bus, cal)
        stack.callback(tap.shutdown)
        node = SimMotorNode(task, cal, node_bus, mode=mode, **node_options)
        stack.callback(node.stop)
        node.start()
        backend = CanBackend(cal, tap, sync_states=(mode == "lockstep"))
        arm = SimulatedArm(backend, node, channel, fault_bus, tap)
        if fault_bus is not None and not faults_active:
            arm._hold_faults()  # before the first frame reaches the driver
        stack.callback(backend.disconnect)
        backend.connect()
        yield arm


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
