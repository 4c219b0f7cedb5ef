"""The CAN backend: the 7 drives of the PR2 left arm behind the Backend lifecycle.

One background thread receives JointState frames (decoded with the DBC, converted to joint
units with the calibration) into per-joint latest values with their arrival stamps, and sends
the heartbeat every `calibration.bus.heartbeat_period_s` while the control loop is alive: only
while read() or write() ran within half the drives' watchdog (bus.drive_watchdog_s), so a hung
control loop stops the heartbeat and the drives trip, even though this thread runs on.
`read()` never hides a problem: a joint with no state yet, a state older than
`bus.state_timeout_s`, a drive fault bit, a receive error, an error frame or bus-off, or a
command for our drives that this host did not send (a second commander on the bus, e.g. another
robot_app process) is named in `JointState.faults` (the old value is still returned, flagged).
The last three are latched: they stay in every reading until deactivate() (the operator's reset).

Flight log: `start_log(path)` (or the `log_path` argument) records every frame this driver
sends and receives, error frames included, with python-can's own writers, chosen by the file's
suffix (can.Logger: .blf BLFWriter, .asc ASCWriter, ...), until disconnect(). Received frames
carry the bus's time stamps, sent ones the wall time of sending (time.time()); the direction is
in each message's is_rx. Read it back with can.LogReader and decode with cantools and
models/pr2/pr2_arm.dbc (README, "CAN flight log").

Counters (`counters`): frames_received, states_received, dropped (per-joint seq gaps),
duplicate, out_of_order, late (gap between two states of a joint > state_timeout_s), malformed
(wrong length, undecodable, out-of-range value, unknown node id in our id range), ignored
(valid frames not for the host), rx_errors, frames_sent, commands_sent (JointCommand frames),
heartbeats_sent, heartbeats_withheld (the control loop was silent), saturated (values clamped to
their DBC range before sending), send_errors, error_frames, foreign_commands (JointCommand or
ArmControl frames this host did not send), frames_logged and log_errors (the flight log).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import numpy as np

from robot_app.calibration import Calibration
from robot_app.errors import BackendError, BackendFault, BackendStateError
from robot_app.hal.base import Backend, BackendState
from robot_app.hal.can import frames
from robot_app.hal.can.frames import ArmCommand, DriveFault, MalformedFrame
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS, JointState, SafeCommand

RECV_POLL_S = 0.02  # s; longest the receive thread blocks before checking for stop/heartbeat
COUNTER_NAMES = ("frames_received", "states_received", "dropped", "duplicate", "out_of_order",
                 "late", "malformed", "ignored", "rx_errors", "frames_sent", "commands_sent",
                 "heartbeats_sent", "heartbeats_withheld", "saturated", "send_errors",
                 "error_frames", "foreign_commands", "frames_logged", "log_errors")


class CanBackend(Backend):
    """The PR2 left arm over CAN (protocol: models/pr2/pr2_arm.dbc).

    Args:
        calibration: joint <-> motor conversions, node ids and bus settings.
        bus: an open python-can bus to use (tests); None opens
            can.Bus(interface, channel, bitrate) from calibration.bus on connect() and shuts
            it down on disconnect(). A bus passed in is left open.
        sync_states: read() first waits (at most bus.state_timeout_s) until every joint has
            reported a state sent after the last write(); a joint that has not is flagged.
            Use with a lockstep simulation (SimMotorNode(mode="lockstep")).
        ready_timeout_s: how long activate() waits for all drives to report enabled and
            fault-free before raising BackendFault.
        log_path: record the bus to this file from connect() (see the module docstring).
    """

    name = "can"
    drives_measure_torque = True  # the state frames carry each drive's measured torque

    def __init__(self, calibration: Calibration, bus: can.BusABC | None = None, *,
                 sync_states: bool = False, ready_timeout_s: float = 0.5,
                 log_path: str | Path | None = None) -> None:
        super().__init__()
        self.calibration = calibration
        self.sync_states = sync_states
        self.ready_timeout_s = float(ready_timeout_s)
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._node_ids = calibration.node_ids
        self._joint_of_node = {node: j for j, node in enumerate(self._node_ids)}
        self._timeout = calibration.bus.state_timeout_s
        self._cond = threading.Condition()  # guards the per-joint tables below
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0  # command-set counter
        self._expect_enabled = False  # between activate() and deactivate(): DISABLED is a fault
        self._sync_after: np.ndarray | None = None  # rx counts at the last write
        self._log_lock = threading.Lock()  # the writer is called from two threads
        self._log_path = None if log_path is None else Path(log_path)
        self._log = None  # a python-can writer (can.Logger) while recording
        self._reset_tables()

    def _reset_tables(self) -> None:
        self._motor = np.full((3, N_JOINTS), np.nan)  # rows: position, velocity, torque (motor)
        self._faults = np.zeros(N_JOINTS, dtype=int)
        self._seqs = np.full(N_JOINTS, -1, dtype=int)
        self._stamps = np.full(N_JOINTS, np.nan)  # monotonic s of the newest accepted state
        self._rx_counts = np.zeros(N_JOINTS, dtype=int)
        self._dropped = np.zeros(N_JOINTS, dtype=int)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._rx_error = ""  # why the newest recv() failed; cleared by the next success
        self._tx_error = ""  # why the newest send() failed; cleared by the next success
        self.last_malformed = ""  # why the newest malformed frame was refused
        # Latched bus problems (a second commander, error frames, bus-off): a real fault of the
        # arm's bus, named in every reading until deactivate(), which is the operator's reset.
        self._bus_faults: dict[str, str] = {}
        self._connected_at = time.monotonic()
        self._last_io = time.monotonic()  # the control loop's newest read() or write()

    # -- public extras -----------------------------------------------------------------------
    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of the frame counters (see the module docstring)."""
        return dict(self._counters)

    @property
    def dropped_by_joint(self) -> dict[str, int]:
        """State frames lost (seq gaps), per joint."""
        return {n: int(d) for n, d in zip(ARM_JOINT_NAMES, self._dropped)}

    @property
    def receiving(self) -> bool:
        """True while the receive/heartbeat thread runs (between connect and disconnect)."""
        return self._thread is not None and self._thread.is_alive()

    def drive_faults(self) -> dict[str, DriveFault]:
        """The newest fault bits each drive reported (DISABLED included)."""
        with self._cond:
            return {n: DriveFault(int(f)) for n, f in zip(ARM_JOINT_NAMES, self._faults)}

    @property
    def log_path(self) -> Path | None:
        """The flight log being recorded (None when not recording)."""
        return self._log_path if self._log is not None else None

    def start_log(self, path: str | Path) -> Path:
        """Record every frame sent and received to `path` (.blf or .asc; its folder is made)
        from now until disconnect(); when not connected yet, from connect(). Returns the path.
        Raises BackendError when python-can has no writer for the suffix or the file cannot be
        opened, and BackendStateError when a log is being recorded already."""
        path = Path(path)
        if self._log is not None:
            raise BackendStateError(f"can: already recording the bus to {self._log_path}; "
                                    "disconnect() first")
        self._log_path = path
        if self._bus is not None:
            self._open_log()
        return path

    def _open_log(self) -> None:
        path = self._log_path
        if path is None or self._log is not None:
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = can.Logger(str(path))
        except Exception as exc:  # noqa: BLE001 - python-can raises ValueError, OSError, ...
            raise BackendError(f"can: cannot record the bus to {path} ({type(exc).__name__}: "
                               f"{exc}); use a .blf or .asc file in a writable folder") from exc
        with self._log_lock:
            self._log = writer

    def _close_log(self) -> None:
        with self._log_lock:
            writer, self._log = self._log, None
        if writer is not None:
            try:
                writer.stop()  # flushes (BLF: the last compressed block) and closes the file
            except Exception:  # noqa: BLE001 - closing must not stop a disconnect
                self._counters["log_errors"] += 1

    def _record(self, msg: can.Message) -> None:
        """Append one frame to the flight log (if recording); never raises."""
        if self._log is None:
            return
        with self._log_lock:
            if self._log is None:
                return
            try:
                self._log.on_message_received(msg)
                self._counters["frames_logged"] += 1
            except Exception:  # noqa: BLE001 - a full disk must not stop the arm
                self._counters["log_errors"] += 1

    def deactivate(self) -> None:
        """Zero torque, disable, and forget the latched bus faults: an explicit deactivate is
        the operator's reset (entering FAULT on its own never clears them)."""
        super().deactivate()
        with self._cond:
            self._bus_faults.clear()

    def hardware_estop(self) -> None:
        """The operator's e-stop on the wire: the drives' own latched ArmControl ESTOP (see
        estop); best effort, never raises (the safety layer already sends zero torque)."""
        try:
            self.estop()
        except Exception:  # noqa: BLE001 - counted in send_errors; zero torque is on its way
            pass

    def estop(self) -> None:
        """Broadcast ArmControl estop at once; if ACTIVE the backend then enters FAULT (zero
        torque, disable). Raises BackendStateError when not connected, BackendFault if the
        frame could not be sent (then cut the drives' power)."""
        if self._bus is None:
            raise BackendStateError("can: estop() needs a connected bus; call connect() first "
                                    "(or cut the drives' power)")
        self._send(frames.arm_control(ArmCommand.ESTOP))
        if self.state == BackendState.ACTIVE:
            self._enter_fault("e-stop sent by the host (CanBackend.estop)")

    # -- lifecycle hooks ---------------------------------------------------------------------
    def _connect(self) -> None:
        bus_cfg = self.calibration.bus
        if self._given_bus is not None:
            self._bus = self._given_bus
        else:
            try:
                self._bus = can.Bus(interface=bus_cfg.interface, channel=bus_cfg.channel,
                                    bitrate=bus_cfg.bitrate)
            except Exception as exc:  # noqa: BLE001 - python-can raises many types here
                raise BackendError(
                    f"cannot open CAN bus {bus_cfg.interface}:{bus_cfg.channel} at "
                    f"{bus_cfg.bitrate} bit/s ({type(exc).__name__}: {exc}); check the adapter "
                    f"is plugged in and the interface is up (e.g. ip link set {bus_cfg.channel} "
                    f"up type can bitrate {bus_cfg.bitrate})") from exc
        with self._cond:
            self._reset_tables()
        try:
            self._open_log()
        except BackendError:
            if self._given_bus is None:
                self._bus.shutdown()
            self._bus = None
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="can-backend-rx", daemon=True)
        self._thread.start()

    def _activate(self) -> None:
        # activate() is the operator's explicit (re-)enable: clear latched drive faults first.
        with self._cond:
            before = self._rx_counts.copy()
        self._send(frames.arm_control(ArmCommand.CLEAR_FAULT))
        self._send(frames.arm_control(ArmCommand.ENABLE))
        self._expect_enabled = True
        self._sync_after = None

        def ready() -> bool:
            return bool(np.all(self._rx_counts > before) and not self._faults.any())

        with self._cond:
            if self._cond.wait_for(ready, timeout=self.ready_timeout_s):
                return
        with self._cond:
            problems = self._joint_problems(time.monotonic(), ready_since=before)
        raise BackendFault(f"can: drives not ready {self.ready_timeout_s:g} s after enable: "
                           f"{'; '.join(problems) or 'no fresh state'}; check drive power, the "
                           f"e-stop circuit and the CAN wiring ({self.calibration.bus.channel})")

    def _deactivate(self) -> None:
        self._expect_enabled = False
        self._sync_after = None
        if self._bus is None:
            return
        try:  # best effort, never raises: zero torque first, then disable
            for frame in self._command_set(np.zeros(N_JOINTS), enable=False):
                self._send(frame)
            self._send(frames.arm_control(ArmCommand.DISABLE))
        except Exception:  # noqa: BLE001 - counted in send_errors, named by read() (tx error)
            pass

    def _disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None and self._given_bus is None:
            self._bus.shutdown()
        self._bus = None
        self._close_log()
        self._log_path = None  # one log per connection: a later connect() records nothing

    # -- data hooks --------------------------------------------------------------------------
    def _read(self) -> JointState:
        self._last_io = time.monotonic()
        with self._cond:
            if self.sync_states and self._sync_after is not None:
                after = self._sync_after
                self._cond.wait_for(lambda: bool(np.all(self._rx_counts > after)),
                                    timeout=self._timeout)
            now = time.monotonic()
            motor = self._motor.copy()
            stamps = self._stamps.copy()
            problems = self._joint_problems(now, sync_after=self._sync_after if self.sync_states else None)
        cal = self.calibration
        newest = np.nanmax(stamps) if np.isfinite(stamps).any() else self._connected_at
        return JointState(q=cal.motor_to_joint_position(motor[0]),
                          qd=cal.motor_to_joint_velocity(motor[1]),
                          tau=cal.motor_to_joint_torque(motor[2]),
                          stamp=now, robot_time=float(newest - self._connected_at),
                          faults=tuple(problems))

    def _write(self, command: SafeCommand) -> None:
        self._last_io = time.monotonic()
        set_ = self._command_set(np.asarray(command.torques, dtype=float), enable=command.enable)
        with self._cond:  # before sending: a fast drive may answer before send() returns
            self._sync_after = self._rx_counts.copy()
        for frame in set_:
            self._send(frame)

    # -- helpers -----------------------------------------------------------------------------
    def _command_set(self, joint_torques: np.ndarray, enable: bool) -> list[frames.EncodedFrame]:
        """The 7 JointCommand frames of one command set (one seq), joint N·m -> motor N·m."""
        motor = self.calibration.joint_to_motor_torque(joint_torques)
        seq, self._seq = self._seq, (self._seq + 1) % frames.COMMAND_SEQ_MODULO
        return [frames.joint_command(node, float(t), seq, enable) for node, t in zip(self._node_ids, motor)]

    def _send(self, frame: frames.EncodedFrame) -> None:
        bus = self._bus
        if bus is None:
            raise BackendStateError("can: no bus; call connect() first")
        msg = frame.to_can()
        with self._send_lock:
            try:
                bus.send(msg, timeout=self._timeout)
            except Exception as exc:  # noqa: BLE001
                self._counters["send_errors"] += 1
                self._tx_error = f"send failed ({type(exc).__name__}: {exc})"
                raise BackendFault(f"can: sending frame 0x{frame.arbitration_id:03X} on "
                                   f"{self.calibration.bus.channel} failed ({exc}); check the "
                                   "adapter, bus termination and wiring") from exc
            self._tx_error = ""
            if self._log is not None:
                msg.timestamp, msg.is_rx = time.time(), False
                msg.channel = self.calibration.bus.channel
                self._record(msg)
            self._counters["frames_sent"] += 1
            self._counters["saturated"] += len(frame.saturated)
            base = frame.arbitration_id & ~(frames.NODE_ID_SPAN - 1)
            if base == frames.JOINT_COMMAND_BASE_ID:
                self._counters["commands_sent"] += 1
            elif frame.arbitration_id == frames.HEARTBEAT_ID:
                self._counters["heartbeats_sent"] += 1

    def _joint_problems(self, now: float, sync_after: np.ndarray | None = None,
                        ready_since: np.ndarray | None = None) -> list[str]:
        """What is wrong with each joint's newest state (call with self._cond held)."""
        problems = []
        for j, name in enumerate(ARM_JOINT_NAMES):
            if self._rx_counts[j] == 0:
                problems.append(f"{name}: no state received yet (drive node "
                                f"0x{self._node_ids[j]:02X}); check it is powered and on the bus")
                continue
            age = now - self._stamps[j]
            if age > self._timeout:
                problems.append(f"{name}: state {age:.3f} s old (limit {self._timeout:g} s)")
            elif sync_after is not None and self._rx_counts[j] <= sync_after[j]:
                problems.append(f"{name}: no state since the last command (waited "
                                f"{self._timeout:g} s)")
            elif ready_since is not None and self._rx_counts[j] <= ready_since[j]:
                problems.append(f"{name}: no state since enable")
            bits = DriveFault(int(self._faults[j]))
            if not self._expect_enabled:
                bits &= ~DriveFault.DISABLED  # disabled is the normal state while inactive
            if bits:
                problems.append(f"{name}: drive fault 0x{int(bits):X} ({bits.describe()})")
        for error in (self._rx_error, self._tx_error, *self._bus_faults.values()):
            if error:
                problems.append(f"CAN bus {self.calibration.bus.channel}: {error}; check the "
                                "adapter and wiring")
        return problems

    # -- the receive thread --------------------------------------------------------------------
    def _run(self) -> None:
        period = self.calibration.bus.heartbeat_period_s
        loop_alive_s = 0.5 * self.calibration.bus.drive_watchdog_s
        next_beat = time.monotonic()
        beat = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                if now - self._last_io <= loop_alive_s:
                    try:
                        self._send(frames.heartbeat(beat))
                        beat += 1
                    except Exception:  # noqa: BLE001 - counted in send_errors; keep receiving
                        pass
                else:  # the control loop is silent: no heartbeat, so the drives can trip
                    self._counters["heartbeats_withheld"] += 1
                next_beat = max(next_beat + period, now)
            self._check_bus_state()
            try:
                msg = self._bus.recv(timeout=max(0.0, min(next_beat - now, RECV_POLL_S)))
                self._rx_error = ""
            except Exception as exc:  # noqa: BLE001 - a bus error must not kill the thread
                self._rx_error = f"receive failed ({type(exc).__name__}: {exc})"
                self._stop.wait(RECV_POLL_S)
                continue
            if msg is not None:
                try:
                    self._on_frame(msg, time.monotonic())
                except Exception:  # noqa: BLE001 - never crash on a bad frame
                    self._counters["rx_errors"] += 1

    def _foreign_command(self, frame: frames.DecodedFrame) -> bool:
        """A host->drive frame on our bus that this host did not send (python-can does not
        deliver a bus's own frames back to it): a JointCommand for one of our drives, or an
        ArmControl or Heartbeat broadcast, which every drive obeys."""
        if frame.name == frames.JOINT_COMMAND:
            return frame.node_id in self._joint_of_node
        return frame.name in (frames.ARM_CONTROL, frames.HEARTBEAT)

    def _check_bus_state(self) -> None:
        """Bus-off (python-can's BusState.ERROR) latches a named fault."""
        try:
            state = self._bus.state
        except Exception:  # noqa: BLE001 - an interface that cannot tell
            return
        if state == can.BusState.ERROR and "bus_off" not in self._bus_faults:
            with self._cond:
                self._bus_faults["bus_off"] = "bus-off (the adapter left the bus after errors)"

    def _latch_bus_fault(self, key: str, reason: str) -> None:
        with self._cond:
            self._bus_faults.setdefault(key, reason)

    def _on_frame(self, msg: can.Message, now: float) -> None:
        counters = self._counters
        counters["frames_received"] += 1
        self._record(msg)
        if msg.is_error_frame:
            counters["error_frames"] += 1
            self._latch_bus_fault("error_frame", f"error frame received (id 0x{msg.arbitration_id:X}"
                                  f", data {bytes(msg.data).hex() or '-'}); check termination, "
                                  f"bitrate and wiring")
            return
        try:
            frame = frames.decode_message(msg)
        except MalformedFrame as exc:
            counters["malformed"] += 1
            self.last_malformed = str(exc)
            return
        if frame is not None and self._foreign_command(frame):
            counters["foreign_commands"] += 1
            self._latch_bus_fault("foreign", f"a {frame.name} frame for our drives that this "
                                  f"host did not send (id 0x{msg.arbitration_id:03X}): a second "
                                  f"commander is on the bus (another robot_app process?); stop "
                                  f"it before resetting")
            return
        if frame is None or frame.name != frames.JOINT_STATE:
            counters["ignored"] += 1  # not ours
            return
        j = self._joint_of_node.get(frame.node_id)
        if j is None:
            counters["malformed"] += 1
            self.last_malformed = f"JointState from unknown drive node 0x{frame.node_id:02X}"
            return
        s = frame.signals
        seq = int(s["seq"])
        with self._cond:
            if self._seqs[j] >= 0:
                gap_s = now - float(self._stamps[j])
                step = (seq - int(self._seqs[j])) % frames.STATE_SEQ_MODULO
                resync = gap_s > self._timeout  # after a silence, accept whatever comes next
                if gap_s > self._timeout:
                    counters["late"] += 1
                if step == 0:
                    counters["duplicate"] += 1
                    if not resync:
                        return
                elif step > frames.STATE_SEQ_MODULO // 2:
                    counters["out_of_order"] += 1  # older than what we hold: keep the newer
                    if not resync:
                        return
                elif step > 1:
                    counters["dropped"] += step - 1
                    self._dropped[j] += step - 1
            self._motor[:, j] = (s["position"], s["velocity"], s["torque"])
            self._faults[j] = int(s["faults"])
            self._seqs[j] = seq
            self._stamps[j] = now
            self._rx_counts[j] += 1
            counters["states_received"] += 1
            self._cond.notify_all()
