"""The servers: the only channel between the asynchronous workers.

    data   = LocalDataServer(ctx, journal)     # DataWorkers push trajectories, a ModelWorker pulls
    data.push(trajectory)                      # journaled to disk first, then a notice queued
    new = data.pull_all()                      # every pending trajectory, oldest first ([] if none)

    models = SharedParamServer(ctx, layout, path)  # versioned; latest wins; fixed memory
    models.push(version, params)               # params: {name: array} matching the layout
    got = models.pull(newer_than=seen)         # (version, params) or None when nothing newer

Parameters cross processes through one fixed-size memory-mapped block per server (a file in the
run folder, so a killed run leaves no shared-memory segment behind): a push copies the arrays in
under a lock, a pull copies them out only when the version is newer than the puller's. Nothing
is pickled per pull. Trajectories are data, not models: the journal writes each one to the run
folder, so a collected trajectory is never lost to a crash, and a queue carries only its notice
(worker, seq), from which the puller reads the journal file.

The Ray runtime (robot_app.learning.runtime.ray_runtime) serves the same interfaces from actors.
"""

from __future__ import annotations

import os
import queue
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Protocol

import numpy as np

from robot_app.errors import RobotAppError, ShapeError

Params = dict[str, np.ndarray]


class ServerError(RobotAppError):
    """A push or pull broke the server contract (stale version, wrong layout, lost journal)."""


# --- trajectories -----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """One real episode, as a data worker pushes it (keyword arguments only).

    obs, next_obs (T, 23); actions (T, 7) normalised; rewards (T,).

    robot_time_s: env steps x control period plus the reset (s). policy_version: the policy
    that collected it (0: the initial one). member: the ensemble member whose adapted policy
    collected it (-1: the pre-adaptation policy). worker: the data worker's index; seq: its
    running number (0, 1, ...), so (worker, seq) names it for the journal.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    rewards: np.ndarray
    final_distance_m: float
    success: bool
    robot_time_s: float
    policy_version: int
    member: int
    worker: int
    seq: int
    wall_start: float  # time.time() when the episode started (s)
    wall_end: float

    @property
    def steps(self) -> int:
        return int(self.obs.shape[0])

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays) -> Trajectory:
        values = {}
        for f in fields(cls):
            value = np.asarray(arrays[f.name])
            values[f.name] = value if value.ndim else value.item()
        return cls(**values)


class TrajectoryJournal:
    """Append-only folder of trajectories, one .npz per trajectory, written atomically.

    A file appears only complete (written to a temporary name, fsynced, renamed), so after a
    SIGKILL the folder holds exactly the trajectories whose push returned.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def path_for(self, worker: int, seq: int) -> Path:
        return self.folder / f"traj-w{worker:02d}-{seq:06d}.npz"

    def append(self, trajectory: Trajectory) -> Path:
        path = self.path_for(trajectory.worker, trajectory.seq)
        if path.exists():
            raise ServerError(f"{path} already exists: data worker {trajectory.worker} pushed "
                              f"seq {trajectory.seq} twice (two runs in one folder?)")
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as handle:
            np.savez(handle, **trajectory.to_arrays())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        # The folder too: the new name lives in it, and a journal entry must survive a power
        # loss once pushed (robot_app.runs.fsync_dir; not imported: it would pull torch into
        # the Ray data-server actor)
        folder = os.open(self.folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
        return path

    @staticmethod
    def _load(path: Path, what_to_do: str) -> Trajectory:
        try:
            with np.load(path) as arrays:
                return Trajectory.from_arrays(arrays)
        except Exception as exc:  # a complete file never fails; say which one did
            raise ServerError(f"journal file {path} is missing or unreadable ({exc}); "
                              f"{what_to_do}") from exc

    def read(self, worker: int, seq: int) -> Trajectory:
        """The trajectory (worker, seq) from its file (ServerError naming the file if it is
        missing or unreadable)."""
        return self._load(self.path_for(worker, seq), "the run folder's data/ must not be "
                          "changed while the run is going")

    def load_all(self) -> list[Trajectory]:
        """Every complete trajectory, in collection order (by end time, then worker, seq)."""
        found = [self._load(path, "move it away to resume without it")
                 for path in sorted(self.folder.glob("traj-w*-*.npz"))]
        found.sort(key=lambda t: (t.wall_end, t.worker, t.seq))
        return found

    def next_seq(self, worker: int) -> int:
        seqs = [int(p.stem.rsplit("-", 1)[1]) for p in self.folder.glob(f"traj-w{worker:02d}-*.npz")]
        return max(seqs, default=-1) + 1


# --- interfaces -------------------------------------------------------------------------------


class DataServer(Protocol):
    def push(self, trajectory: Trajectory) -> None: ...
    def pull_all(self) -> list[Trajectory]: ...
    def counts(self) -> DataCounts: ...


class ParamServer(Protocol):
    def push(self, version: int, params: Params) -> None: ...
    def pull(self, newer_than: int = -1) -> tuple[int, Params] | None: ...
    @property
    def version(self) -> int: ...


@dataclass(frozen=True)
class DataCounts:
    """What a data server has seen: trajectories and transitions pushed and pulled, and the
    robot time (s) of everything pushed."""

    pushed: int = 0
    pulled: int = 0
    transitions_pushed: int = 0
    transitions_pulled: int = 0
    robot_time_s: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)


# --- the local (multi-process) implementations --------------------------------------------------


class LocalDataServer:
    """Trajectories journaled to disk, their notices (worker, seq) through a multiprocessing
    queue; the puller reads each noticed trajectory from the journal.

    Why notices and not the trajectories: a pusher exits without waiting for its queue's feeder
    thread (`release`: the puller may be gone), and a feeder stopped part-way through a message
    larger than the pipe's free space (a 50-step trajectory is about 22 kB, the pipe holds 64
    kB) leaves half a message that blocks the puller's next read forever. That hung the model
    worker of a fast-paced run whose collection outran its start. A notice is a few dozen bytes,
    under PIPE_BUF (4 kB), so the pipe takes it whole or not at all.

    ctx: the workers' multiprocessing context (runtime.local.worker_context); journal: where
    pushes are written. Counters live in shared values so every process sees the same totals.
    Pickles to child processes.
    """

    def __init__(self, ctx, journal: TrajectoryJournal, *, initial: DataCounts = DataCounts()):
        self._queue = ctx.Queue()
        self._lock = ctx.Lock()
        self._pushed = ctx.Value("q", initial.pushed, lock=False)
        self._pulled = ctx.Value("q", initial.pulled, lock=False)
        self._t_pushed = ctx.Value("q", initial.transitions_pushed, lock=False)
        self._t_pulled = ctx.Value("q", initial.transitions_pulled, lock=False)
        self._robot_time = ctx.Value("d", initial.robot_time_s, lock=False)
        self._journal_folder = str(journal.folder)
        self._journal: TrajectoryJournal | None = journal

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_journal"] = None  # rebuilt in the child from the folder name
        return state

    def _local_journal(self) -> TrajectoryJournal:
        """This process's journal (rebuilt from the folder name after pickling)."""
        if self._journal is None:
            self._journal = TrajectoryJournal(self._journal_folder)
        return self._journal

    def push(self, trajectory: Trajectory) -> None:
        self._local_journal().append(trajectory)  # durable first: a crash after this loses nothing
        with self._lock:
            self._pushed.value += 1
            self._t_pushed.value += trajectory.steps
            self._robot_time.value += trajectory.robot_time_s
        self._queue.put((int(trajectory.worker), int(trajectory.seq)))

    def pull_all(self, wait_s: float = 0.0) -> list[Trajectory]:
        """Everything pending, oldest first; waits up to wait_s for the first one."""
        notices: list[tuple[int, int]] = []
        try:
            notices.append(self._queue.get(timeout=wait_s) if wait_s > 0
                           else self._queue.get_nowait())
            while True:
                notices.append(self._queue.get_nowait())
        except queue.Empty:
            pass
        journal = self._local_journal()
        got = [journal.read(worker, seq) for worker, seq in notices]
        if got:
            with self._lock:
                self._pulled.value += len(got)
                self._t_pulled.value += sum(t.steps for t in got)
        return got

    def counts(self) -> DataCounts:
        with self._lock:
            return DataCounts(self._pushed.value, self._pulled.value, self._t_pushed.value,
                              self._t_pulled.value, self._robot_time.value)

    RELEASE_FLUSH_S = 5.0  # how long a pusher's exit waits for its notices to reach the pipe

    def release(self) -> None:
        """In a pushing process at exit: hand the pending notices to the pipe, waiting at most
        RELEASE_FLUSH_S, and never for them to be read. Notices are small, so the pipe takes
        them at once unless its reader has stopped reading some thousand notices ago; then
        they are dropped, and the trajectories stay in the journal (which the model worker's
        final drain and a resume read)."""
        import threading

        self._queue.close()  # no more puts: the feeder thread writes what it holds, then ends
        flusher = threading.Thread(target=self._queue.join_thread, daemon=True)
        flusher.start()
        flusher.join(self.RELEASE_FLUSH_S)
        if flusher.is_alive():
            self._queue.cancel_join_thread()  # exit without it; the journal has everything

    def close(self) -> None:
        self._queue.close()
        self._queue.join_thread()


class ParamLayout:
    """Names, shapes and dtypes of a parameter set, and where each lives in a flat block."""

    HEADER_BYTES = 64  # version (int64) then pushed-at time (float64), padded

    def __init__(self, spec: dict[str, tuple[tuple[int, ...], str]]) -> None:
        self.spec = {name: (tuple(int(s) for s in shape), np.dtype(dtype).str)
                     for name, (shape, dtype) in spec.items()}
        self.offsets: dict[str, int] = {}
        offset = self.HEADER_BYTES
        for name, (shape, dtype) in self.spec.items():
            self.offsets[name] = offset
            nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
            offset += -(-nbytes // 8) * 8  # 8-byte aligned
        self.nbytes = offset

    @classmethod
    def of(cls, params: Params) -> ParamLayout:
        return cls({name: (np.shape(a), np.asarray(a).dtype.str) for name, a in params.items()})

    def check(self, params: Params) -> None:
        if set(params) != set(self.spec):
            raise ShapeError(f"params keys differ from the server's layout: missing "
                             f"{sorted(set(self.spec) - set(params))}, unexpected "
                             f"{sorted(set(params) - set(self.spec))}")
        for name, (shape, _) in self.spec.items():
            if tuple(np.shape(params[name])) != shape:
                raise ShapeError(f"param {name!r} has shape {np.shape(params[name])}, the server "
                                 f"holds {shape}")

    def views(self, block: np.ndarray) -> Params:
        out = {}
        for name, (shape, dtype) in self.spec.items():
            count = int(np.prod(shape, dtype=np.int64))
            out[name] = np.frombuffer(block, dtype=dtype, count=count,
                                      offset=self.offsets[name]).reshape(shape)
        return out


class SharedParamServer:
    """A versioned parameter set in a memory-mapped file shared by every process.

    push(version, params): version must be greater than the held one (ServerError otherwise);
    latest wins. pull(newer_than): (version, copies of the arrays) if the held version is newer,
    else None. Memory is fixed by the layout. Pickles to child processes (they re-map the file).
    """

    def __init__(self, ctx, layout: ParamLayout, path: str | Path) -> None:
        self.layout, self.path = layout, str(path)
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "wb") as handle:
            handle.truncate(layout.nbytes)
        self._lock = ctx.Lock()
        self._block: np.memmap | None = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_block"] = None
        return state

    def _map(self) -> np.memmap:
        if self._block is None:
            self._block = np.memmap(self.path, dtype=np.uint8, mode="r+",
                                    shape=(self.layout.nbytes,))
        return self._block

    @property
    def version(self) -> int:
        return int(self._map()[:8].view(np.int64)[0])

    def push(self, version: int, params: Params) -> None:
        self.layout.check(params)
        block = self._map()
        views = self.layout.views(block)
        with self._lock:
            held = int(block[:8].view(np.int64)[0])
            if version <= held:
                raise ServerError(f"push of version {version} refused: the server holds version "
                                  f"{held}; versions must increase (two writers?)")
            for name, view in views.items():
                view[...] = params[name]
            block[8:16].view(np.float64)[0] = time.time()
            block[:8].view(np.int64)[0] = version  # last: a pull sees the version with its data

    def pull(self, newer_than: int = -1) -> tuple[int, Params] | None:
        block = self._map()
        if int(block[:8].view(np.int64)[0]) <= max(newer_than, 0):
            return None  # the cheap path: nothing new, nothing copied (version 0 = empty)
        with self._lock:
            version = int(block[:8].view(np.int64)[0])
            params = {name: view.copy() for name, view in self.layout.views(block).items()}
        return version, params
