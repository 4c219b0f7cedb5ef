"""Simulated motor drives: the MuJoCo arm of a task behind the PR2 CAN protocol.

`SimMotorNode` answers `CanBackend` as the 7 real drives would (models/pr2/pr2_arm.dbc): it
decodes JointCommand frames (motor -> joint torque with the calibration), holds each torque
(zero-order hold) on the MuJoCo arm, and publishes JointState frames. Each drive:
  - clamps its torque to the calibration's torque_limit_nm (fault bit1 while the newest command
    exceeded it by more than one quantization step);
  - applies torque only when enabled (ArmControl enable) and the frame's enable bit is set;
  - trips its command watchdog when enabled and no JointCommand came for `watchdog_s`: zero
    torque, disabled, bit0 latched (realtime mode only: in lockstep no time passes between
    commands);
  - on ArmControl estop: zero torque, disabled, bit2 latched; clear_fault clears latched bits;
    bit3 is set whenever the drive is not enabled.
  - `torque_error_nm` (a test hook, joint N·m, zero by default): a faulty drive that applies its
    command plus this while its output is on, and reports what it applied (JointState.torque).

Modes:
  - "realtime": a thread keeps physics (2 ms steps) on the wall clock and publishes the states
    at `state_rate_hz`; a command acts from the moment it arrives.
  - "lockstep": deterministic. A complete set of 7 commands with the same seq steps exactly one
    control period (ArmSim.step), then the 7 states are published. States are also published
    after every ArmControl frame (so enable shows the initial state) and after reset().
"""

from __future__ import annotations

import threading
import time

import can
import numpy as np

from robot_app.calibration import Calibration, load_calibration
from robot_app.errors import ConfigError
from robot_app.hal.can import frames
from robot_app.hal.can.frames import ArmCommand, DriveFault, MalformedFrame
from robot_app.robot.sim import ArmSim
from robot_app.tasks import Task, load_task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS

MODES = ("realtime", "lockstep")
RECV_POLL_S = 0.02  # s; longest the node thread blocks before checking for stop
MAX_CATCH_UP_S = 0.5  # s of physics simulated at most at once; beyond that the lag is counted
COUNTER_NAMES = ("frames_received", "commands_received", "malformed", "ignored", "rx_errors",
                 "heartbeats_received", "states_sent", "saturated", "steps", "incomplete_sets",
                 "watchdog_trips", "clamped", "send_errors")


class SimMotorNode:
    """The 7 drives of the PR2 left arm, simulated on a task's MuJoCo scene.

    Args:
        task: a Task or a task name; the arm starts at the task's initial configuration.
        calibration: the same calibration the host uses (node ids, conversions, limits).
        bus: an open python-can bus (tests); None opens can.Bus(interface, channel, bitrate)
            from calibration.bus on start() and shuts it down on stop().
        mode: "realtime" or "lockstep" (see the module docstring).
        watchdog_s: s without a command after which an enabled drive trips (realtime); None:
            the calibration's bus.drive_watchdog_s, as real drives are configured.
        state_rate_hz: JointState publishing rate in realtime mode.
    """

    def __init__(self, task: Task | str, calibration: Calibration, bus: can.BusABC | None = None,
                 *, mode: str = "realtime", watchdog_s: float | None = None,
                 state_rate_hz: float = 100.0) -> None:
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
        if watchdog_s is None:
            watchdog_s = calibration.bus.drive_watchdog_s
        for what, value in (("watchdog_s", watchdog_s), ("state_rate_hz", state_rate_hz)):
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{what} must be a finite number > 0, got {value!r}")
        self.task = load_task(task) if isinstance(task, str) else task
        self.calibration = calibration
        self.mode, self.watchdog_s, self.state_rate_hz = mode, float(watchdog_s), float(state_rate_hz)
        self.sim = ArmSim(self.task)
        self.sim.reset(self.task.initial_q)
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._node_ids = calibration.node_ids
        self._joint_of_node = {node: j for j, node in enumerate(self._node_ids)}
        # Clamp tolerance: one command quantization step, in joint N·m, so a command exactly at
        # the limit that rounding pushed a hair above it is not reported as clamped.
        self._clamp_tol = calibration.gear_ratios * frames.COMMAND_TORQUE_STEP
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._torque = np.zeros(N_JOINTS)  # joint N·m, the held (clamped) command
        self.torque_error_nm = np.zeros(N_JOINTS)  # joint N·m a faulty drive adds (see above)
        self._output_on = np.zeros(N_JOINTS, dtype=bool)  # the newest frame's enable bit
        self._enabled = np.zeros(N_JOINTS, dtype=bool)
        self._latched = np.zeros(N_JOINTS, dtype=int)  # WATCHDOG | ESTOP
        self._clamped = np.zeros(N_JOINTS, dtype=bool)
        self._last_command = np.zeros(N_JOINTS)  # monotonic s
        self._state_seq = np.zeros(N_JOINTS, dtype=int)
        self._pending_seq: int | None = None
        self._pending: set[int] = set()
        self._t0 = 0.0  # monotonic s at physics step 0 (realtime)
        self._steps_done = 0
        self.lag_s = 0.0  # physics time skipped because the thread fell behind (realtime)
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> SimMotorNode:
        if self._thread is not None:
            return self
        if self._given_bus is not None:
            self._bus = self._given_bus
        else:
            cfg = self.calibration.bus
            self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
        self._stop.clear()
        self._t0, self._steps_done = time.monotonic(), 0
        run = self._run_realtime if self.mode == "realtime" else self._run_lockstep
        self._thread = threading.Thread(target=run, name=f"sim-motor-node-{self.mode}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (the drives fall silent) and shut down a bus opened by start()."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None and self._given_bus is None:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> SimMotorNode:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- test helpers --------------------------------------------------------------------------
    def reset(self, q, qd=None) -> None:
        """Teleport the arm to q (rad), qd (rad/s, default 0) with zero held torque."""
        with self._lock:
            self.sim.reset(q, qd)
            self._torque[:] = 0.0
            if self.mode == "lockstep" and self._bus is not None:
                self._publish()

    @property
    def applied_torques(self) -> np.ndarray:
        """Joint torques (N·m) the drives output now (after enable, watchdog and limits)."""
        with self._lock:
            return self._output()

    @property
    def q(self) -> np.ndarray:
        with self._lock:
            return self.sim.q

    def drive_faults(self) -> dict[str, DriveFault]:
        with self._lock:
            return {n: DriveFault(int(b)) for n, b in zip(ARM_JOINT_NAMES, self._fault_bits())}

    # -- drive behaviour -----------------------------------------------------------------------
    def _output(self) -> np.ndarray:
        on = self._enabled & self._output_on & (self._latched == 0)
        return np.where(on, self._torque + self.torque_error_nm, 0.0)

    def _fault_bits(self) -> np.ndarray:
        bits = self._latched.copy()
        bits |= np.where(self._clamped, int(DriveFault.LIMIT), 0)
        bits |= np.where(self._enabled, 0, int(DriveFault.DISABLED))
        return bits

    def _on_frame(self, msg: can.Message, now: float) -> None:
        self.counters["frames_received"] += 1
        try:
            frame = frames.decode_message(msg)
        except MalformedFrame:
            self.counters["malformed"] += 1
            return
        if frame is None:
            self.counters["ignored"] += 1
        elif frame.name == frames.JOINT_COMMAND:
            self._on_command(frame, now)
        elif frame.name == frames.ARM_CONTROL:
            self._on_arm_control(ArmCommand(int(frame.signals["command"])), now)
        elif frame.name == frames.HEARTBEAT:
            self.counters["heartbeats_received"] += 1
        else:
            self.counters["ignored"] += 1  # JointState of another drive

    def _on_command(self, frame: frames.DecodedFrame, now: float) -> None:
        j = self._joint_of_node.get(frame.node_id)
        if j is None:
            self.counters["ignored"] += 1  # a drive that is not one of ours
            return
        self.counters["commands_received"] += 1
        cal = self.calibration
        tau = cal.directions[j] * cal.gear_ratios[j] * frame.signals["torque"]  # motor -> joint
        limit = cal.torque_limits[j]
        self._clamped[j] = abs(tau) > limit + self._clamp_tol[j]
        self.counters["clamped"] += int(self._clamped[j])
        self._torque[j] = min(max(tau, -limit), limit)
        self._output_on[j] = frame.signals["enable"] >= 0.5
        self._last_command[j] = now
        if self.mode == "lockstep":
            seq = int(frame.signals["seq"])
            if seq != self._pending_seq:
                if self._pending:
                    self.counters["incomplete_sets"] += 1
                self._pending_seq, self._pending = seq, set()
            self._pending.add(j)
            if len(self._pending) == N_JOINTS:
                self._pending_seq, self._pending = None, set()
                self.sim.step(self._output())  # exactly one control period
                self.counters["steps"] += 1
                self._publish()

    def _on_arm_control(self, command: ArmCommand, now: float) -> None:
        if command == ArmCommand.ENABLE:
            self._enabled[:] = self._latched == 0
            self._torque[:] = 0.0
            self._last_command[:] = now  # the watchdog starts at enable
        elif command == ArmCommand.DISABLE:
            self._enabled[:] = False
            self._torque[:] = 0.0
        elif command == ArmCommand.ESTOP:
            self._latched |= int(DriveFault.ESTOP)
            self._enabled[:] = False
            self._torque[:] = 0.0
        elif command == ArmCommand.CLEAR_FAULT:
            self._latched[:] = 0
            self._clamped[:] = False
        if self.mode == "lockstep":
            self._publish()

    def _check_watchdog(self, at: float) -> None:
        tripped = self._enabled & (at - self._last_command > self.watchdog_s)
        if tripped.any():
            self._latched[tripped] |= int(DriveFault.WATCHDOG)
            self._enabled[tripped] = False
            self._torque[tripped] = 0.0
            self.counters["watchdog_trips"] += int(tripped.sum())

    def _publish(self) -> None:
        cal, sim = self.calibration, self.sim
        position = cal.joint_to_motor_position(sim.q)
        velocity = cal.joint_to_motor_velocity(sim.qd)
        torque = cal.joint_to_motor_torque(sim.applied_torques)
        bits = self._fault_bits()
        for j, node in enumerate(self._node_ids):
            frame = frames.joint_state(node, position[j], velocity[j], torque[j],
                                       int(self._state_seq[j]), int(bits[j]))
            self._state_seq[j] = (self._state_seq[j] + 1) % frames.STATE_SEQ_MODULO
            self.counters["saturated"] += len(frame.saturated)
            try:
                self._bus.send(frame.to_can())
                self.counters["states_sent"] += 1
            except Exception:  # noqa: BLE001 - a drive keeps running when the bus hiccups
                self.counters["send_errors"] += 1

    # -- realtime physics ----------------------------------------------------------------------
    def _advance(self, now: float) -> None:
        """Step physics (held torques) up to wall time `now`, tripping watchdogs on the way."""
        dt = self.sim.model.opt.timestep
        due = int((now - self._t0) / dt) - self._steps_done
        max_steps = int(MAX_CATCH_UP_S / dt)
        if due > max_steps:
            self.lag_s += (due - max_steps) * dt
            self._steps_done += due - max_steps
            due = max_steps
        while due > 0:
            sim_now = self._t0 + self._steps_done * dt
            self._check_watchdog(sim_now)
            chunk = due
            armed = self._enabled
            if armed.any():  # stop at the next watchdog expiry so it acts on time
                expiry = np.min(self._last_command[armed]) + self.watchdog_s
                chunk = min(due, max(1, int(np.ceil((expiry - sim_now) / dt))))
            self.sim.step(self._output(), n_steps=chunk)
            self._steps_done += chunk
            due -= chunk
        self._check_watchdog(now)

    def _run_realtime(self) -> None:
        period = 1.0 / self.state_rate_hz
        next_publish = time.monotonic()
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                if now >= next_publish:
                    with self._lock:
                        self._advance(now)
                        self._publish()
                    next_publish = max(next_publish + period, now)
                msg = self._bus.recv(timeout=max(0.0, min(next_publish - time.monotonic(), RECV_POLL_S)))
                if msg is not None:
                    now = time.monotonic()
                    with self._lock:
                        self._advance(now)  # until now the previous command acted
                        self._on_frame(msg, now)
            except Exception:  # noqa: BLE001 - a bad frame or bus hiccup must not kill the drives
                self.counters["rx_errors"] += 1
                self._stop.wait(0.001)

    def _run_lockstep(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=RECV_POLL_S)
                if msg is not None:
                    with self._lock:
                        self._on_frame(msg, time.monotonic())
            except Exception:  # noqa: BLE001
                self.counters["rx_errors"] += 1
                self._stop.wait(0.001)


def run_sim_node(task_name: str, calibration_name: str, seconds: float | None = None, *,
                 mode: str = "realtime") -> dict[str, int]:
    """Run simulated drives for `task_name` on the bus of calibration `calibration_name` (a
    name in calibration/ or a path) for `seconds` (None: until Ctrl-C). Returns the counters.

    The bus is calibration.bus (any python-can interface). Note that python-can's `virtual`
    interface reaches only buses of the same process; across processes use e.g. socketcan or
    socketcand.
    """
    calibration = load_calibration(calibration_name)
    node = SimMotorNode(task_name, calibration, mode=mode)
    with node:
        deadline = None if seconds is None else time.monotonic() + seconds
        try:
            while deadline is None or time.monotonic() < deadline:
                remaining = 0.5 if deadline is None else deadline - time.monotonic()
                time.sleep(max(0.0, min(0.5, remaining)))
        except KeyboardInterrupt:
            pass
    return dict(node.counters)
