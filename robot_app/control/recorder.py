"""Flight recorder: the last N ticks (state, command, what the safety layer did)."""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class FlightEntry:
    stamp: float  # s, monotonic
    robot_time: float  # s
    q: tuple[float, ...]  # rad
    qd: tuple[float, ...]  # rad/s
    tau_measured: tuple[float, ...]  # N·m
    tau_policy: tuple[float, ...]  # N·m, as the policy asked (may be NaN)
    tau_sent: tuple[float, ...]  # N·m, as written to the backend
    safety_stages: tuple[str, ...]
    faults: tuple[str, ...]


class FlightRecorder:
    def __init__(self, size: int = 200) -> None:
        self.entries: deque[FlightEntry] = deque(maxlen=size)

    def record(self, state, tau_policy, command) -> None:
        as_tuple = lambda a: tuple(float(x) for x in np.ravel(a))  # noqa: E731
        self.entries.append(FlightEntry(
            stamp=state.stamp, robot_time=state.robot_time, q=as_tuple(state.q),
            qd=as_tuple(state.qd), tau_measured=as_tuple(state.tau),
            tau_policy=_requested(tau_policy),
            tau_sent=as_tuple(command.torques) if command is not None else (),
            safety_stages=tuple(command.stages) if command is not None else (),
            faults=tuple(state.faults)))

    def dump(self) -> list[dict]:
        return [asdict(entry) for entry in self.entries]

    def format_tail(self, n: int = 5) -> str:
        lines = []
        for e in list(self.entries)[-n:]:
            sent = ", ".join(f"{x:+.2f}" for x in e.tau_sent) if e.tau_sent else "none"
            lines.append(f"  t={e.robot_time:8.3f}s sent=[{sent}] stages={list(e.safety_stages)} "
                         f"faults={list(e.faults)}")
        return "\n".join(lines)


def _requested(tau_policy) -> tuple[float, ...]:
    """What the policy asked, as floats: NaN where it was not a real number (a bool, a string,
    a complex value: the safety layer refused it, and the log shows that it was not a number)."""
    if tau_policy is None:
        return ()
    try:
        arr = np.asarray(tau_policy)
        if arr.dtype.kind in "iuf":
            return tuple(float(x) for x in arr.ravel())
        return (float("nan"),) * arr.size
    except Exception:  # noqa: BLE001 - the log must never fail on what a policy returned
        return (float("nan"),)
