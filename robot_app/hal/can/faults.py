"""Fault injection at the wire: a python-can bus that wraps a real one and damages its traffic.

Mock at the wire, not in the middle: the driver under test talks to a real python-can bus
through this wrapper and cannot tell it from a bad cable or a misbehaving drive. Faults apply
to frames the wrapped bus *receives* (drive -> driver); commands are sent unchanged unless
`on_send` is set.

    bus = FaultInjectingBus(can.Bus(interface="virtual", channel="x"),
                            FaultSpec.parse("drop=0.1,corrupt=0.05,delay=0.02,silence=l_wrist_roll_joint"))

Each fault is counted in `injected` so tests can compare what was injected with what the
driver detected.
"""

from __future__ import annotations

import heapq
import itertools
import random
import threading
import time
from dataclasses import dataclass, fields

import can

from robot_app.errors import ConfigError
from robot_app.hal.can import frames
from robot_app.types import ARM_JOINT_NAMES

FAULT_KINDS = ("drop", "corrupt", "delay", "duplicate", "reorder", "silence")


@dataclass(frozen=True)
class FaultSpec:
    """Probabilities per received frame, plus a delay and a silenced joint.

    drop: frame lost. corrupt: payload bytes randomised or the frame truncated. delay: frame
    held back `delay_s` seconds. duplicate: frame delivered twice. reorder: frame swapped with
    the next frame of the same id (the same drive), so its sequence numbers arrive out of order. silence: every state frame of this joint (a name) is lost.
    """

    drop: float = 0.0
    corrupt: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.08
    duplicate: float = 0.0
    reorder: float = 0.0
    silence: str | None = None
    seed: int = 0
    on_send: bool = False  # also damage frames the driver sends (commands)

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "delay", "duplicate", "reorder"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"fault {name}={value!r}: a probability must be in [0, 1]")
        if not self.delay_s > 0:
            raise ConfigError(f"fault delay_s={self.delay_s!r} must be > 0 s")
        if self.silence is not None and self.silence not in ARM_JOINT_NAMES:
            raise ConfigError(f"fault silence={self.silence!r}: use a joint name, one of "
                              f"{list(ARM_JOINT_NAMES)}")

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """'drop=0.1,corrupt=0.05,delay=0.02,delay_s=0.1,silence=l_wrist_roll_joint,seed=3'."""
        allowed = {f.name for f in fields(cls)} - {"on_send"}
        values: dict[str, object] = {}
        for item in filter(None, (part.strip() for part in text.split(","))):
            key, sep, raw = item.partition("=")
            if not sep or key not in allowed:
                raise ConfigError(f"--inject {item!r}: use NAME=VALUE with NAME one of "
                                  f"{sorted(allowed)}")
            try:
                values[key] = raw if key == "silence" else (int(raw) if key == "seed" else float(raw))
            except ValueError:
                raise ConfigError(f"--inject {item!r}: {raw!r} is not a number") from None
        return cls(**values)


class FaultInjectingBus(can.BusABC):
    """Wraps `bus`, injecting the faults of `spec` into received frames."""

    def __init__(self, bus: can.BusABC, spec: FaultSpec, calibration=None, **kwargs) -> None:
        self.inner, self.spec = bus, spec
        self._rng = random.Random(spec.seed)
        self._lock = threading.Lock()
        self._delayed: list[tuple[float, int, can.Message]] = []  # (release time, n, frame)
        self._ready: list[can.Message] = []
        self._held: dict[int, can.Message] = {}  # per id: a frame to swap with the next one
        self._order = itertools.count()
        self.silenced_id = None
        if spec.silence is not None:
            if calibration is None:
                raise ConfigError("silencing a joint needs the calibration (its CAN node id)")
            node = calibration.joint(spec.silence).can_node_id
            self.silenced_id = frames.frame_id("JointState", node)
        self.injected = dict.fromkeys(FAULT_KINDS, 0)
        self.channel_info = f"faults({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None), **kwargs)

    # -- python-can interface ------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.spec.on_send:
            for out in self._damage(msg):
                self.inner.send(out, timeout)
        else:
            self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                self._release_delayed()
                if self._ready:
                    return self._ready.pop(0), False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            wait = 0.005 if remaining is None else min(0.005, remaining)
            msg = self.inner.recv(timeout=wait)
            if msg is not None:
                with self._lock:
                    self._ready.extend(self._damage(msg))
            elif deadline is not None and time.monotonic() >= deadline:
                with self._lock:
                    self._release_delayed()
                    return (self._ready.pop(0), False) if self._ready else (None, False)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()

    # -- the damage -----------------------------------------------------------------------------
    def _damage(self, msg: can.Message) -> list[can.Message]:
        spec, rng = self.spec, self._rng
        if self.silenced_id is not None and msg.arbitration_id == self.silenced_id:
            self.injected["silence"] += 1
            return []
        if rng.random() < spec.drop:
            self.injected["drop"] += 1
            return []
        if rng.random() < spec.corrupt:
            self.injected["corrupt"] += 1
            msg = self._corrupted(msg)
        if rng.random() < spec.delay:
            self.injected["delay"] += 1
            heapq.heappush(self._delayed, (time.monotonic() + spec.delay_s, next(self._order), msg))
            return []
        out = [msg]
        if rng.random() < spec.duplicate:
            self.injected["duplicate"] += 1
            out.append(_copy(msg))
        held = self._held.pop(msg.arbitration_id, None)
        if held is not None:  # complete a pending swap: the newer frame of this id goes first
            out.append(held)
        elif rng.random() < spec.reorder:
            self.injected["reorder"] += 1
            self._held[msg.arbitration_id] = out.pop(0)
        return out

    def _corrupted(self, msg: can.Message) -> can.Message:
        data = bytearray(msg.data)
        if data and self._rng.random() < 0.5:
            data = data[: self._rng.randrange(len(data))]  # truncated: wrong length
        else:
            data = bytearray(self._rng.randrange(256) for _ in range(len(data)))
        damaged = _copy(msg)
        damaged.data, damaged.dlc = data, len(data)
        return damaged

    def _release_delayed(self) -> None:
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            self._ready.append(heapq.heappop(self._delayed)[2])


def _copy(msg: can.Message) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                       is_extended_id=msg.is_extended_id, timestamp=msg.timestamp,
                       channel=msg.channel, dlc=msg.dlc)
