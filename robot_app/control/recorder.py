"""Flight recorder: the last N ticks (state, command, what the safety layer did).

On a safety fault the control loop writes them to a JSON file (`write_fault_log`):

    {"fault": kind, "reason": ..., "wall_time": ISO 8601, "stamp": monotonic s,
     "state": the newest reading, "counters": {...}, "entries": [oldest .. newest tick]}

each entry a FlightEntry (SI units; NaN and inf written as null, so any JSON reader takes it).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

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


def _plain(value):
    """JSON-able: tuples and arrays as lists, numpy scalars as numbers, NaN and inf as None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def state_record(state) -> dict | None:
    """A JointState as plain numbers (None for no state)."""
    if state is None:
        return None
    return _plain({"stamp": state.stamp, "robot_time": state.robot_time, "q": state.q,
                   "qd": state.qd, "tau_measured": state.tau, "faults": state.faults})


def write_fault_log(folder: str | Path, kind: str, reason: str, entries: list[dict],
                    **extra) -> Path:
    """Write FOLDER/<UTC time>-<kind>.json (see the module docstring) and return its path; a
    second file of the same name gets -2, -3, ... Raises OSError when it cannot be written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    slug = re.sub(r"[^a-z0-9_]+", "_", (kind or "fault").lower()).strip("_") or "fault"
    stem = f"{now.strftime('%Y%m%dT%H%M%S.%fZ')}-{slug}"
    path, n = folder / f"{stem}.json", 1
    while path.exists():
        n += 1
        path = folder / f"{stem}-{n}.json"
    record = {"fault": slug, "reason": reason, "wall_time": now.isoformat(), **extra,
              "entries": entries}
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(_plain(record), f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
