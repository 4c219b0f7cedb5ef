"""A run's arm, watchable live from any process: a memory-mapped block and a latched E-STOP flag.

    writer = LiveWriter.open(run_dir, worker=0, period_s=0.1)   # in the run's control loop
    writer.publish(LiveFrame(q=..., points=..., ...))          # every control tick
    snap = LiveReader(arm_block_path(run_dir, 0)).read()       # anywhere: a consistent copy
    snap.stale, snap.why_stale                                 # writer gone, or no tick lately

    flag = EstopFlag.open(run_dir)          # both sides; the file outlives either of them
    flag.set("operator", who="panel client 3")   # latched: stays set until reset()
    flag.state().latched                    # the run's control loop reads this every tick
    flag.reset(who="panel client 3")        # the only way to clear it

Both live in the run folder (RUN/live/arm-<worker>.bin, RUN/live/estop.bin), so they work for
every mode alike: async workers in their own processes, the sequential trainer in the CLI's or
the panel's process, Ray actors on the same machine. A file, not a shared-memory segment, so a
killed run leaves nothing behind but a block whose writer is gone (as the parameter servers).

The arm block has one writer, so it needs no lock: a seqlock. The writer makes the counter odd,
writes the fields, makes it even again; a reader copies the whole block and keeps the copy only
when the counter was even and unchanged around it (else it retries). A reader never blocks the
control loop. (The order of those loads and stores is the program's on x86-64, whose memory
model keeps stores in order and loads in order; that is the machine this runs on.) The flag may be pressed from several panels at once, so its writers take an
advisory file lock (flock) among themselves; its reader (the control loop) is lock-free too.

This module imports nothing from hal/ or control/, so the panel can read blocks without them.
"""

from __future__ import annotations

import enum
import fcntl
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot_app.errors import RobotAppError

N_JOINTS, N_COORDS = 7, 9  # 7 joints; 3 points x (x, y, z)
STALE_PERIODS = 20  # a block with no tick for this many control periods is stale
READ_TIMEOUT_S = 2.0  # a read retries torn copies this long (a writer preempted mid-write)
ODD_PATIENCE = 100  # copies with the counter odd before asking whether the writer died mid-write
_ARM_MAGIC, _FLAG_MAGIC = b"RALIVE01", b"RAESTOP1"


class LiveError(RobotAppError):
    """A live block or E-STOP flag file is not what this version writes, or cannot be read."""


class ArmStatus(enum.IntEnum):
    """The arm's state as the live block holds it (one small integer)."""

    DISCONNECTED = 0
    INACTIVE = 1
    ACTIVE = 2
    FAULT = 3  # the safety layer or the backend latched a fault: zero torque
    ESTOP = 4  # the safety layer's e-stop is latched: zero torque until the operator's reset

    @property
    def label(self) -> str:
        """The word the panel and the telemetry show ("active", "e-stop", ...)."""
        return "e-stop" if self is ArmStatus.ESTOP else self.name.lower()


ARM_DTYPE = np.dtype([
    ("magic", "S8"), ("seq", "<i8"),  # seq: odd while the writer is writing
    ("pid", "<i8"), ("pid_start", "<i8"),  # the writer process and its start (clock ticks)
    ("worker", "<i8"), ("period_s", "<f8"), ("closed", "<i8"),
    ("ticks", "<i8"),  # heartbeat: ticks published since the writer opened the block
    ("wall_time", "<f8"), ("mono_time", "<f8"),  # time.time() / time.monotonic() of the tick
    ("robot_time_s", "<f8"), ("status", "<i8"),
    ("q", "<f8", N_JOINTS), ("points", "<f8", N_COORDS), ("targets", "<f8", N_COORDS),
    ("torque", "<f8", N_JOINTS),
    ("estop_clear_tick", "<i8"), ("estop_clear_mono", "<f8"),  # last tick that found no E-STOP
    ("estop_seen_tick", "<i8"), ("estop_presses", "<i8"),  # first tick that saw the last press
])
FLAG_DTYPE = np.dtype([
    ("magic", "S8"), ("seq", "<i8"), ("latched", "<i8"), ("presses", "<i8"), ("resets", "<i8"),
    ("set_wall", "<f8"), ("set_mono", "<f8"), ("reset_wall", "<f8"),
    ("reason", "S120"), ("who", "S64"), ("reset_by", "S64"),
])


def live_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "live"


def arm_block_path(run_dir: str | Path, worker: int) -> Path:
    return live_dir(run_dir) / f"arm-{int(worker)}.bin"


def estop_path(run_dir: str | Path) -> Path:
    return live_dir(run_dir) / "estop.bin"


# --- process identity --------------------------------------------------------------------------


def process_start(pid: int) -> int:
    """The process's start time (clock ticks since boot, /proc/PID/stat field 22); 0 if unknown.
    With the pid it names one process, so a reused pid does not pass for a dead writer."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0
    return int(stat.rsplit(")", 1)[1].split()[19])


def process_alive(pid: int, start: int = 0) -> bool:
    """True while process `pid` (started at `start`, when known) runs (a zombie does not)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return True  # no /proc: the signal test is all there is
    return fields[0] not in ("Z", "X") and (not start or int(fields[19]) == start)


def _open_sized(path: Path, nbytes: int, *, exact: bool) -> None:
    """Create `path` at nbytes without ever shrinking it under a reader (no truncate to 0)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        if size < nbytes or (exact and size != nbytes):
            os.ftruncate(fd, nbytes)
    finally:
        os.close(fd)


def _consistent_copy(raw: np.ndarray, dtype: np.dtype, what: str,
                     writer_dead: Callable[[np.void], bool]) -> tuple[np.void, bool]:
    """One record copied out of `raw` (uint8 view of a seqlocked block) and whether it may be
    torn: never, unless the counter stays odd and `writer_dead(copy)` says its writer died in
    the middle of a write (a SIGKILL), which no retry can mend."""
    seq = raw[8:16].view("<i8")
    attempt, deadline = 0, None
    while True:
        before = int(seq[0])
        copy = raw[:dtype.itemsize].copy()
        if int(seq[0]) == before:
            record = copy.view(dtype)[0]
            if before % 2 == 0:
                return record, False
            if attempt >= ODD_PATIENCE and writer_dead(record):
                return record, True
        attempt += 1
        if attempt >= ODD_PATIENCE:  # the writer is off the CPU: wait for it, within reason
            deadline = deadline or time.monotonic() + READ_TIMEOUT_S
            if time.monotonic() > deadline:
                raise LiveError(f"{what}: every copy for {READ_TIMEOUT_S:g} s was torn (its "
                                f"writer seems stuck in the middle of a write); look at the "
                                f"run's process")
            time.sleep(0.0002)
        else:
            time.sleep(0)  # let the writer finish its write


# --- the arm block -----------------------------------------------------------------------------


@dataclass(frozen=True)
class LiveFrame:
    """What one control tick publishes. q: (7,) rad; points, targets: (9,) m, base frame, three
    (x, y, z) points; torque: (7,) N·m, the last command sent; robot_time_s: the robot's clock.
    estop_*: the E-STOP flag's bookkeeping (ArmWatch): the last tick whose check found the flag
    clear (and its time.monotonic()), the first tick that saw the flag's latest press, and the
    press count that tick saw; -1 / nan / 0 before any."""

    q: np.ndarray
    points: np.ndarray
    targets: np.ndarray
    torque: np.ndarray
    status: ArmStatus
    robot_time_s: float
    estop_clear_tick: int = -1
    estop_clear_mono: float = float("nan")
    estop_seen_tick: int = -1
    estop_presses: int = 0


@dataclass(frozen=True)
class LiveSnapshot:
    """A consistent copy of an arm block, and whether it is stale.

    ticks: the heartbeat (the tick that wrote it, from 1). wall_time, mono_time: when (s).
    age_s: wall seconds since that tick. stale: the writer is gone, closed its block, or has not
    ticked for STALE_PERIODS control periods (a sequential run fitting its model is alive but
    stale); why_stale says which. writer_alive: the writer's process runs and has not closed it.
    """

    path: Path
    worker: int
    pid: int
    period_s: float
    ticks: int
    wall_time: float
    mono_time: float
    robot_time_s: float
    status: ArmStatus
    q: np.ndarray
    points: np.ndarray
    targets: np.ndarray
    torque: np.ndarray
    estop_clear_tick: int
    estop_clear_mono: float
    estop_seen_tick: int
    estop_presses: int
    writer_alive: bool
    age_s: float
    stale: bool
    why_stale: str


class LiveWriter:
    """The one writer of RUN/live/arm-<worker>.bin (the run's control loop). Not picklable: open
    it in the process that runs the loop. `period_s`: the control period (s, wall clock)."""

    def __init__(self, path: Path, worker: int, period_s: float) -> None:
        if not period_s > 0:
            raise LiveError(f"LiveWriter period_s must be > 0 s, got {period_s!r}")
        self.path, self.worker = Path(path), int(worker)
        _open_sized(self.path, ARM_DTYPE.itemsize, exact=True)
        self._block = np.memmap(self.path, dtype=ARM_DTYPE, mode="r+", shape=(1,))
        self._ticks = 0
        held = int(self._block["seq"][0])
        self._seq = held + 1 + held % 2  # continue past what a reader may hold: it sees a change
        fresh = {name: np.zeros((), ARM_DTYPE[name]) for name in ARM_DTYPE.names if name != "seq"}
        self._write({**fresh, "magic": _ARM_MAGIC, "pid": os.getpid(),
                     "pid_start": process_start(os.getpid()), "worker": self.worker,
                     "period_s": float(period_s), "estop_clear_tick": -1,
                     "estop_clear_mono": np.nan, "estop_seen_tick": -1})

    @classmethod
    def open(cls, run_dir: str | Path, worker: int, period_s: float) -> LiveWriter:
        return cls(arm_block_path(run_dir, worker), worker, period_s)

    def _write(self, values: dict) -> None:
        block = self._block
        block["seq"][0] = self._seq  # odd: a reader that copies now retries
        for name, value in values.items():
            block[name][0] = value
        block["seq"][0] = self._seq + 1  # even again: the copy is whole
        self._seq += 2

    def publish(self, frame: LiveFrame) -> int:
        """Write one tick's frame; returns its tick number (the heartbeat, from 1)."""
        if self._block is None:
            raise LiveError(f"{self.path}: publish after close()")
        self._ticks += 1
        self._write(dict(
            ticks=self._ticks, wall_time=time.time(), mono_time=time.monotonic(),
            robot_time_s=float(frame.robot_time_s), status=int(frame.status),
            q=frame.q, points=frame.points, targets=frame.targets, torque=frame.torque,
            estop_clear_tick=frame.estop_clear_tick, estop_clear_mono=frame.estop_clear_mono,
            estop_seen_tick=frame.estop_seen_tick, estop_presses=frame.estop_presses))
        return self._ticks

    @property
    def ticks(self) -> int:
        return self._ticks

    def close(self) -> None:
        """Mark the block closed (the run's arm is done; the panel stops listing it)."""
        if self._block is not None:
            self._write({"closed": 1})
            self._block.flush()
            self._block = None


class LiveReader:
    """Reads RUN/live/arm-<worker>.bin from any process, without blocking its writer."""

    def __init__(self, path: str | Path, stale_periods: float = STALE_PERIODS) -> None:
        self.path, self.stale_periods = Path(path), stale_periods
        self._raw: np.memmap | None = None

    def read(self) -> LiveSnapshot | None:
        """The block's latest tick, copied whole; None while no writer has opened it yet.
        Raises LiveError for a file of another layout."""
        if self._raw is None:
            try:
                if self.path.stat().st_size < ARM_DTYPE.itemsize:
                    return None
            except FileNotFoundError:
                return None
            self._raw = np.memmap(self.path, dtype=np.uint8, mode="r",
                                  shape=(ARM_DTYPE.itemsize,))
        rec, torn = _consistent_copy(self._raw, ARM_DTYPE, str(self.path), lambda r: not
                                     process_alive(int(r["pid"]), int(r["pid_start"])))
        if rec["magic"] == b"":
            return None
        if rec["magic"] != _ARM_MAGIC:
            raise LiveError(f"{self.path} is not a live arm block of this version (magic "
                            f"{bytes(rec['magic'])!r}); delete it, the run rewrites it")
        return self._snapshot(rec, torn)

    def _snapshot(self, rec: np.void, torn: bool) -> LiveSnapshot:
        pid, period = int(rec["pid"]), float(rec["period_s"])
        alive = process_alive(pid, int(rec["pid_start"])) and not rec["closed"] and not torn
        age = time.time() - float(rec["wall_time"]) if rec["ticks"] else float("inf")
        why = ("closed by its run" if rec["closed"] else
               f"writer process {pid} died mid-write (its last frame may be torn)" if torn else
               f"writer process {pid} is gone" if not alive else
               "no tick yet" if not rec["ticks"] else
               f"no tick for {age:.1f} s ({age / period:.0f} control periods)"
               if age > self.stale_periods * period else "")
        return LiveSnapshot(
            path=self.path, worker=int(rec["worker"]), pid=pid, period_s=period,
            ticks=int(rec["ticks"]), wall_time=float(rec["wall_time"]),
            mono_time=float(rec["mono_time"]), robot_time_s=float(rec["robot_time_s"]),
            status=ArmStatus(int(rec["status"])), q=rec["q"].copy(), points=rec["points"].copy(),
            targets=rec["targets"].copy(), torque=rec["torque"].copy(),
            estop_clear_tick=int(rec["estop_clear_tick"]),
            estop_clear_mono=float(rec["estop_clear_mono"]),
            estop_seen_tick=int(rec["estop_seen_tick"]), estop_presses=int(rec["estop_presses"]),
            writer_alive=alive, age_s=age, stale=bool(why), why_stale=why)

    def close(self) -> None:
        self._raw = None


def read_arms(run_dir: str | Path) -> list[LiveSnapshot]:
    """Every arm block of a run folder that a writer has opened, by worker."""
    found = []
    for path in sorted(live_dir(run_dir).glob("arm-*.bin")):
        try:
            snap = LiveReader(path).read()
        except (LiveError, OSError, ValueError):
            continue  # a foreign or half-created file is not a live arm
        if snap is not None:
            found.append(snap)
    return sorted(found, key=lambda s: s.worker)


# --- the E-STOP flag ---------------------------------------------------------------------------


@dataclass(frozen=True)
class EstopState:
    """latched: the E-STOP holds (until reset). presses / resets: how often it was set / reset
    (a press while latched counts too). set_wall, set_mono: time.time() / time.monotonic() of
    the latest press (time.monotonic() is one clock for every process of the machine)."""

    latched: bool
    presses: int
    resets: int
    set_wall: float
    set_mono: float
    reset_wall: float
    reason: str
    who: str
    reset_by: str


class EstopFlag:
    """RUN/live/estop.bin: the operator's latched E-STOP for one run, shared across processes.

    Opening never clears it (a latch outlives the panel that set it and the run that read it,
    a resume included). Picklable: a child process re-maps the file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        _open_sized(self.path, FLAG_DTYPE.itemsize, exact=False)
        self._block: np.memmap | None = None

    @classmethod
    def open(cls, run_dir: str | Path) -> EstopFlag:
        return cls(estop_path(run_dir))

    def __getstate__(self):
        return {"path": self.path, "_block": None}

    def _map(self) -> np.memmap:
        if self._block is None:
            self._block = np.memmap(self.path, dtype=FLAG_DTYPE, mode="r+", shape=(1,))
        return self._block

    def _record(self) -> tuple[np.void, bool]:
        """A consistent copy (lock-free), and True when it is torn: a setter died mid-write."""
        rec, torn = _consistent_copy(self._map().view(np.uint8), FLAG_DTYPE, str(self.path),
                                     lambda r: self._no_setter())
        if rec["magic"] not in (b"", _FLAG_MAGIC):
            raise LiveError(f"{self.path} is not an E-STOP flag of this version; press E-STOP "
                            f"on the arm itself, then delete the file")
        return rec, torn

    def _no_setter(self) -> bool:
        """No process is setting the flag now (a setter holds the file lock while it writes)."""
        with open(self.path, "rb") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            fcntl.flock(handle, fcntl.LOCK_UN)
            return True

    def state(self) -> EstopState:
        """A consistent copy of the flag. Torn by a setter that died mid-write, it reads as
        latched (fail closed) until the next set or reset rewrites it."""
        rec, torn = self._record()
        return EstopState(bool(rec["latched"]) or torn, int(rec["presses"]), int(rec["resets"]),
                          float(rec["set_wall"]), float(rec["set_mono"]),
                          float(rec["reset_wall"]), _text(rec["reason"]), _text(rec["who"]),
                          _text(rec["reset_by"]))

    def poll(self) -> tuple[bool, int, int]:
        """(latched, presses, resets), for the control loop's every tick (lock-free; a torn
        copy reads as latched, as in state())."""
        rec, torn = self._record()
        return bool(rec["latched"]) or torn, int(rec["presses"]), int(rec["resets"])

    def set(self, reason: str = "operator", who: str = "") -> EstopState:
        """Latch the E-STOP (again, if it already is); the run acts at its next control tick."""
        return self._change(lambda b: {
            "latched": 1, "presses": int(b["presses"][0]) + 1, "set_wall": time.time(),
            "set_mono": time.monotonic(), "reason": _bytes(reason or "operator", 120),
            "who": _bytes(who, 64)})

    def reset(self, who: str = "") -> EstopState:
        """The operator's explicit reset: the run clears its e-stop at its next tick."""
        return self._change(lambda b: {"latched": 0, "resets": int(b["resets"][0]) + 1,
                                       "reset_wall": time.time(), "reset_by": _bytes(who, 64)})

    def _change(self, values) -> EstopState:
        block = self._map()
        with open(self.path, "rb+") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)  # one setter at a time (several panels)
            try:
                seq = int(block["seq"][0])
                block["seq"][0] = seq + 1 + seq % 2  # odd
                for name, value in {"magic": _FLAG_MAGIC, **values(block)}.items():
                    block[name][0] = value
                block["seq"][0] = seq + 2 + seq % 2  # even
                block.flush()
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)
        return self.state()


def _bytes(text: str, size: int) -> bytes:
    return str(text).encode("utf-8")[:size]


def _text(raw: bytes) -> str:
    return bytes(raw).decode("utf-8", errors="replace")
