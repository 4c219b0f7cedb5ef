"""The PR2 arm CAN protocol: models/pr2/pr2_arm.dbc, encoded and decoded with cantools.

The DBC is the single source of the frame layouts; nothing here packs bytes by hand. The
per-joint messages (JointCommand, JointState) are defined once at their base id and travel on
base id + drive node id. All values are motor side (motor rad, motor rad/s, motor N·m).

Encoding clamps each value to its signal's range from the DBC (never wraps) and reports which
signals it clamped, so callers can count saturations. Decoding raises `MalformedFrame` for a
frame in our id space that is not a valid frame of the protocol, and returns None for frames
that are not ours (other ids, 29-bit ids).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

import can
import cantools

from robot_app.errors import AssetError, BackendError
from robot_app.paths import models_dir

DBC_FILE = "pr2_arm.dbc"
JOINT_COMMAND = "JointCommand"
JOINT_STATE = "JointState"
ARM_CONTROL = "ArmControl"
HEARTBEAT = "Heartbeat"
NODE_ID_SPAN = 0x80  # node ids 1..0x7F sit at base id + node id


class FrameError(BackendError):
    """A value could not be encoded into a frame (e.g. NaN)."""


class MalformedFrame(FrameError):
    """A frame in the protocol's id space that is not a valid frame: wrong length, an unknown
    node id, an undecodable payload or an out-of-range value. Counted, never fatal."""


class ArmCommand(enum.IntEnum):
    """ArmControl.command (the DBC's VAL_ table)."""

    DISABLE = 0
    ENABLE = 1
    ESTOP = 2
    CLEAR_FAULT = 3


class DriveFault(enum.IntFlag):
    """JointState.faults bits."""

    WATCHDOG = 1  # bit0: command watchdog tripped (latched)
    LIMIT = 2  # bit1: torque limit / overcurrent, the command was clamped
    ESTOP = 4  # bit2: e-stop (latched)
    DISABLED = 8  # bit3: disabled / not ready

    def describe(self) -> str:
        """e.g. 'watchdog tripped, e-stop'."""
        return ", ".join(_FAULT_TEXT[bit] for bit in DriveFault if bit in self) or "none"


_FAULT_TEXT = {DriveFault.WATCHDOG: "watchdog tripped", DriveFault.LIMIT: "torque limit/overcurrent",
               DriveFault.ESTOP: "e-stop", DriveFault.DISABLED: "disabled/not ready"}


def _load() -> cantools.database.can.Database:
    path = models_dir() / DBC_FILE
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise AssetError(f"cannot load the CAN database {path}: {exc}; it ships in models/pr2/ "
                         "of the robot_app checkout (or set ROBOT_APP_ROOT)") from exc
    choices = dict(db.get_message_by_name(ARM_CONTROL).get_signal_by_name("command").choices)
    wanted = {c.value: c.name.lower() for c in ArmCommand}
    if {k: str(v) for k, v in choices.items()} != wanted:
        raise AssetError(f"{path}: ArmControl.command VAL_ table {choices} does not match "
                         f"robot_app.hal.can.frames.ArmCommand {wanted}")
    return db


DATABASE = _load()
_MESSAGES = {m.name: m for m in DATABASE.messages}
_SIGNALS = {(m.name, s.name): s for m in DATABASE.messages for s in m.signals}

JOINT_COMMAND_BASE_ID = _MESSAGES[JOINT_COMMAND].frame_id  # 0x200
JOINT_STATE_BASE_ID = _MESSAGES[JOINT_STATE].frame_id  # 0x280
ARM_CONTROL_ID = _MESSAGES[ARM_CONTROL].frame_id  # 0x010
HEARTBEAT_ID = _MESSAGES[HEARTBEAT].frame_id  # 0x011
_PER_NODE = {JOINT_COMMAND_BASE_ID: JOINT_COMMAND, JOINT_STATE_BASE_ID: JOINT_STATE}
_BROADCAST = {ARM_CONTROL_ID: ARM_CONTROL, HEARTBEAT_ID: HEARTBEAT}
# Per message, read once from the DBC so the hot paths do not go through cantools' properties:
# encode clamps to [minimum, maximum]; decode accepts a half-step margin beyond them (float
# rounding of in-range raw values), and names the DBC range when it refuses a value.
_ENCODE_RANGES = {m.name: tuple((s.name, float(s.minimum), float(s.maximum)) for s in m.signals)
                  for m in DATABASE.messages}
_DECODE_RANGES = {m.name: tuple((s.name, s.minimum - s.scale / 2, s.maximum + s.scale / 2,
                                 s.minimum, s.maximum) for s in m.signals)
                  for m in DATABASE.messages}


def signal_step(message: str, signal: str) -> float:
    """Quantization step of a signal (its DBC scale), in the signal's unit."""
    return float(_SIGNALS[(message, signal)].scale)


def signal_range(message: str, signal: str) -> tuple[float, float]:
    """(minimum, maximum) physical value of a signal, from the DBC."""
    sig = _SIGNALS[(message, signal)]
    return float(sig.minimum), float(sig.maximum)


# Quantization steps (motor units), read from the DBC so tests and HIL comparisons share them.
COMMAND_TORQUE_STEP = signal_step(JOINT_COMMAND, "torque")  # motor N·m
STATE_POSITION_STEP = signal_step(JOINT_STATE, "position")  # motor rad
STATE_VELOCITY_STEP = signal_step(JOINT_STATE, "velocity")  # motor rad/s
STATE_TORQUE_STEP = signal_step(JOINT_STATE, "torque")  # motor N·m
COMMAND_SEQ_MODULO = int(signal_range(JOINT_COMMAND, "seq")[1]) + 1  # 256
STATE_SEQ_MODULO = int(signal_range(JOINT_STATE, "seq")[1]) + 1  # 16
HEARTBEAT_MODULO = int(signal_range(HEARTBEAT, "counter")[1]) + 1  # 256


@dataclass(frozen=True)
class EncodedFrame:
    """One frame ready to send; `saturated` names the signals clamped to their DBC range."""

    arbitration_id: int
    data: bytes
    saturated: tuple[str, ...] = ()

    def to_can(self) -> can.Message:
        return can.Message(arbitration_id=self.arbitration_id, data=self.data, is_extended_id=False)


@dataclass(frozen=True)
class DecodedFrame:
    """A valid frame: the message name, the drive node id (0 for broadcasts), physical values."""

    name: str
    node_id: int
    signals: dict[str, float]


def frame_id(message: str, node_id: int = 0) -> int:
    """Arbitration id of `message` for drive `node_id` (per-joint messages need 1..0x7F)."""
    base = _MESSAGES[message].frame_id
    if base in _PER_NODE:
        if not 1 <= node_id < NODE_ID_SPAN:
            raise FrameError(f"{message} needs a drive node id in 1..0x7F, got {node_id!r}")
        return base + node_id
    return base


def encode(message: str, values: Mapping[str, float], node_id: int = 0) -> EncodedFrame:
    """Encode `values` (every signal of `message`, physical units) with cantools.

    Values beyond a signal's DBC range are clamped to it (reported in `saturated`); a NaN or
    inf raises FrameError.
    """
    msg = _MESSAGES[message]
    clamped, saturated = {}, []
    for name, low, high in _ENCODE_RANGES[message]:
        value = float(values[name])
        if not math.isfinite(value):
            raise FrameError(f"{message}.{name} = {value} cannot be sent; check the value "
                             "source (the safety layer lets only finite values through)")
        if value < low or value > high:
            saturated.append(name)
            value = min(max(value, low), high)
        clamped[name] = value
    # strict=False: every signal is given and clamped to its DBC range just above, which is
    # all cantools' strict check verifies (it cost ~40 % of this function's time, 3.5 µs).
    data = msg.encode(clamped, scaling=True, strict=False)
    return EncodedFrame(frame_id(message, node_id), bytes(data), tuple(saturated))


def classify(arbitration_id: int, is_extended_id: bool = False) -> tuple[str, int] | None:
    """(message name, node id) for an id in the protocol's id space, else None. Node id 0 for
    a per-joint base id means 'no node' (a malformed id)."""
    if is_extended_id:
        return None
    if arbitration_id in _BROADCAST:
        return _BROADCAST[arbitration_id], 0
    for base, name in _PER_NODE.items():
        if base <= arbitration_id < base + NODE_ID_SPAN:
            return name, arbitration_id - base
    return None


def decode(arbitration_id: int, data: bytes, *, is_extended_id: bool = False,
           is_remote_frame: bool = False) -> DecodedFrame | None:
    """Decode one frame. None if the id is not ours; MalformedFrame if it is ours but invalid."""
    kind = classify(arbitration_id, is_extended_id)
    if kind is None:
        return None
    name, node_id = kind
    msg = _MESSAGES[name]
    if node_id == 0 and name in (JOINT_COMMAND, JOINT_STATE):
        raise MalformedFrame(f"{_where(name, arbitration_id)}: base id without a node id (node "
                             "ids are 1..0x7F)")
    if is_remote_frame:
        raise MalformedFrame(f"{_where(name, arbitration_id)}: remote frame, the protocol uses "
                             "none")
    if len(data) != msg.length:
        raise MalformedFrame(f"{_where(name, arbitration_id)}: {len(data)} data bytes, expected "
                             f"{msg.length}")
    try:
        signals = msg.decode(bytes(data), decode_choices=False, scaling=True)
    except Exception as exc:  # noqa: BLE001 - cantools raises several types; all mean "malformed"
        raise MalformedFrame(f"{_where(name, arbitration_id)}: undecodable payload "
                             f"{bytes(data).hex()} ({exc})") from exc
    physical = {}
    for sig_name, low, high, minimum, maximum in _DECODE_RANGES[name]:
        value = signals[sig_name]
        if not low <= value <= high:
            raise MalformedFrame(f"{_where(name, arbitration_id)}: {sig_name} = {value} outside "
                                 f"its range [{minimum}, {maximum}]")
        physical[sig_name] = float(value)
    return DecodedFrame(name, node_id, physical)


def _where(name: str, arbitration_id: int) -> str:
    return f"{name} frame 0x{arbitration_id:03X}"


def decode_message(message: can.Message) -> DecodedFrame | None:
    """`decode` for a python-can Message (error frames are not ours: None)."""
    if message.is_error_frame:
        return None
    return decode(message.arbitration_id, message.data, is_extended_id=message.is_extended_id,
                  is_remote_frame=message.is_remote_frame)


# -- one helper per message -------------------------------------------------------------------
def joint_command(node_id: int, torque: float, seq: int, enable: bool) -> EncodedFrame:
    """JointCommand to drive `node_id`: motor torque (N·m), command-set counter, enable bit."""
    return encode(JOINT_COMMAND, {"torque": torque, "seq": seq % COMMAND_SEQ_MODULO,
                                  "enable": int(bool(enable))}, node_id)


def joint_state(node_id: int, position: float, velocity: float, torque: float, seq: int,
                faults: int) -> EncodedFrame:
    """JointState of drive `node_id`: motor rad, motor rad/s, motor N·m, counter, DriveFault bits."""
    return encode(JOINT_STATE, {"position": position, "velocity": velocity, "torque": torque,
                                "seq": seq % STATE_SEQ_MODULO, "faults": int(faults)}, node_id)


def arm_control(command: ArmCommand) -> EncodedFrame:
    return encode(ARM_CONTROL, {"command": int(ArmCommand(command))})


def heartbeat(counter: int) -> EncodedFrame:
    return encode(HEARTBEAT, {"counter": counter % HEARTBEAT_MODULO})
