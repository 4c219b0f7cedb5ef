"""The simulated CAN arm: the real CAN driver against simulated drives on a virtual bus.

Everything runs in one process (python-can's `virtual` interface does not cross processes):

    CanBackend -> [RoundTripTap] -> [FaultInjectingBus] -> virtual bus <- SimMotorNode (MuJoCo)

    with simulated_can_arm("reach", "pr2_left_arm.example", mode="lockstep") as (backend, node):
        ...                                  # a connected CanBackend and its running drives

The calibration keeps its node ids, directions, gear ratios and limits; only its bus moves to
a fresh virtual channel (and its state timeout gets a floor, see SIM_STATE_TIMEOUT_FLOOR_S).
The round-trip tap's timing is described in robot_app.hil (the HIL session reports it).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
from collections import deque
from collections.abc import Iterator

import can
import numpy as np

from robot_app.calibration import Calibration, load_calibration
from robot_app.errors import ConfigError
from robot_app.hal.can import frames
from robot_app.hal.can.driver import CanBackend
from robot_app.hal.can.faults import FAULT_KINDS, FaultInjectingBus, FaultSpec
from robot_app.hal.can.sim_node import MODES, SimMotorNode
from robot_app.tasks import Task, load_task
from robot_app.types import N_JOINTS

# s. Real-bus state timeouts (10-50 ms) assume drives on their own hardware; here drives,
# driver, physics and the control loop share one Python process and its GIL, where a stall of
# a few tens of ms is ordinary on a loaded machine. Below this the driver would report
# scheduling hiccups as stale joints.
SIM_STATE_TIMEOUT_FLOOR_S = 0.1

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
                      state_timeout_s: float | None = None, log_path=None,
                      **node_options) -> Iterator[SimulatedArm]:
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
        log_path: the driver records the bus to this .blf or .asc file (CanBackend.start_log).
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
        backend = CanBackend(cal, tap, sync_states=(mode == "lockstep"), log_path=log_path)
        arm = SimulatedArm(backend, node, channel, fault_bus, tap)
        if fault_bus is not None and not faults_active:
            arm._hold_faults()  # before the first frame reaches the driver
        stack.callback(backend.disconnect)
        backend.connect()
        yield arm
