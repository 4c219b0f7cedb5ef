"""What every asynchronous runtime shares: the run object and its supervisor loop.

    run = LocalRuntime(config, run_dir)          # or RayRuntime(config, run_dir, address=...)
    summary = run.run(on_record=print_progress)  # start the workers, supervise, shut down
    # or, from another thread (the panel): run.request_stop("operator"); run.progress.snapshot()

A runtime only decides where the workers live (processes, Ray actors) and how records reach the
supervisor. The supervisor writes every telemetry record to the run folder, keeps the progress
snapshot, stops the run at the budget, at the success criterion, on request or on Ctrl-C, and
turns a crashed worker into WorkerCrashed after every other worker has saved and exited.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from robot_app.errors import RobotAppError
from robot_app.learning.servers import DataCounts, TrajectoryJournal
from robot_app.learning.workers import (AsyncConfig, DataWorker, EvalWorker, ModelWorker,
                                        PolicyWorker, Servers, WorkerContext)
from robot_app.runs import MetricsWriter, read_json, write_json
from robot_app.tasks import load_task

SHUTDOWN_TIMEOUT_S = 60.0  # after a stop, workers finish their step and save within this
WORKER_NICENESS = {"model": 5, "policy": 5, "eval": 10}  # data workers keep the default 0


class WorkerCrashed(RobotAppError):
    """A worker raised or died; the run was stopped and everything collected is saved."""


def worker_names(config: AsyncConfig) -> list[tuple[str, int]]:
    names = [("data", i) for i in range(config.data_workers)] + [("model", 0), ("policy", 0)]
    return names + ([("eval", 0)] if config.eval_episodes and config.backend == "mujoco" else [])


def label(kind: str, index: int) -> str:
    return f"{kind}{index}" if kind == "data" else kind


def run_worker(kind: str, index: int, config: AsyncConfig, servers: Servers,
               ctx: WorkerContext) -> None:
    """The body of every worker process or actor: threads, seeds, then the worker's loop."""
    torch.set_num_threads(config.torch_threads)
    # The arm comes first: learning yields the CPU to the control loop (a starved data worker
    # overruns its ticks, and robot time is what the run is measured in).
    if kind in WORKER_NICENESS and hasattr(os, "nice"):
        os.nice(WORKER_NICENESS[kind])
    torch.manual_seed(config.seed * 1000 + hash(kind) % 1000 + index)
    if kind == "data":
        DataWorker(config, index, servers, ctx).run()
    elif kind == "model":
        ModelWorker(config, servers, ctx).run()
    elif kind == "policy":
        PolicyWorker(config, servers, ctx).run()
    elif kind == "eval":
        EvalWorker(config, servers, ctx).run()
    else:
        raise ValueError(f"unknown worker kind {kind!r}")


def guarded(kind: str, index: int, body: Callable[[], None],
            emit: Callable[[str, dict], None]) -> bool:
    """Run body; report an exception as an `_error` record (with its traceback). True if clean."""
    try:
        body()
    except BaseException as exc:  # noqa: BLE001 - reported to the supervisor, then re-raised
        emit("_error", {"worker": label(kind, index), "error": f"{type(exc).__name__}: {exc}",
                        "traceback": traceback.format_exc()})
        return False
    emit("_exit", {"worker": label(kind, index)})
    return True


def journal_counts(run_dir: Path) -> DataCounts:
    """Counts of the trajectories already in a run folder's journal (for resume)."""
    found = TrajectoryJournal(run_dir / "data").load_all()
    steps = sum(t.steps for t in found)
    return DataCounts(len(found), len(found), steps, steps, sum(t.robot_time_s for t in found))


@dataclass
class Progress:
    """The latest state of a run, for the progress display and the panel (thread-safe reads)."""

    state: str = "starting"
    reason: str = ""
    trajectories: int = 0
    env_steps: int = 0
    robot_time_s: float = 0.0
    last_return: float = float("nan")
    last_final_distance_m: float = float("nan")
    model_version: int = 0
    model_val_loss: float = float("nan")
    policy_version: int = 0
    data_staleness: float = float("nan")  # policy versions behind, at each trajectory's end
    policy_staleness: float = float("nan")  # model versions behind, at each policy step
    eval_success_rate: float = float("nan")
    eval_final_distance_m: float = float("nan")
    success_robot_time_s: float = float("nan")  # training robot time of the first success
    collection_started: float = float("nan")  # time.time() of the first episode's start
    collection_ended: float = float("nan")  # of the last pushed episode's end
    collection_s: float = 0.0  # sum of the episodes' wall durations (per arm, summed)
    started: float = field(default_factory=time.time)
    learning_ended: float = float("nan")  # the last worker finished its step and saved
    ended: float = float("nan")  # every worker process has exited
    error: str = ""
    estop_requested: str = ""  # the operator's reason while an e-stop is requested
    arms: dict = field(default_factory=dict)  # worker -> its latest "arm" record
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def update(self, stream: str, record: dict) -> None:
        with self._lock:
            if stream == "data":
                self.trajectories += 1
                self.env_steps += int(record["steps"])
                self.last_return = record["return"]
                self.last_final_distance_m = record["final_distance_m"]
                self.data_staleness = record["staleness"]
                start = record["wall_end"] - record["wall_s"]
                self.collection_started = float(np.nanmin([self.collection_started, start]))
                self.collection_ended = float(np.nanmax([self.collection_ended, record["wall_end"]]))
                self.collection_s += record["wall_s"]
            elif stream == "model":
                self.model_version, self.model_val_loss = record["version"], record["val_loss"]
            elif stream == "policy":
                self.policy_version, self.policy_staleness = record["version"], record["staleness"]
            elif stream == "eval":
                self.eval_success_rate = record["success_rate"]
                self.eval_final_distance_m = record["final_distance_m"]

    def snapshot(self) -> dict:
        with self._lock:
            snap = {f.name: getattr(self, f.name) for f in fields(self)
                    if not f.name.startswith("_")}
            snap["arms"] = dict(self.arms)
            return snap


class Runtime(ABC):
    """The supervisor loop; subclasses place the workers (see LocalRuntime, RayRuntime)."""

    mode = "async"

    def __init__(self, config: AsyncConfig, run_dir: str | Path, *, resume: bool = False,
                 tensorboard: bool = True) -> None:
        self.config, self.run_dir, self.resume = config, Path(run_dir), resume
        self.task = load_task(config.task)
        self.progress = Progress()
        self._tensorboard = tensorboard
        self._stop_reason = ""
        self._stop_lock = threading.Lock()
        self.initial_counts = journal_counts(self.run_dir) if resume else DataCounts()
        self.progress.trajectories = self.initial_counts.pushed
        self.progress.env_steps = self.initial_counts.transitions_pushed
        self.progress.robot_time_s = self.initial_counts.robot_time_s

    # -- what a runtime provides -----------------------------------------------------------------
    @abstractmethod
    def _launch(self) -> None:
        """Create the servers and start every worker of worker_names(config)."""

    @abstractmethod
    def _records(self, timeout_s: float) -> list[tuple[str, dict]]:
        """Telemetry records that arrived, waiting up to timeout_s for the first."""

    @abstractmethod
    def _exit_codes(self) -> dict[str, int | None]:
        """Per worker label: None while it runs, else its exit code (0: clean)."""

    @abstractmethod
    def _signal_stop(self) -> None:
        """Make every worker's should_stop() true."""

    @abstractmethod
    def _terminate(self) -> None:
        """Kill whatever still runs (after SHUTDOWN_TIMEOUT_S)."""

    def _close(self) -> None:
        """Release servers and connections."""

    @abstractmethod
    def _set_arm_signals(self, estop: bool, reset: bool) -> None:
        """Set what every data worker's ArmSignals reads."""

    # -- the operator's e-stop -------------------------------------------------------------------
    def estop(self, reason: str = "operator") -> None:
        """Latch every arm's safety layer within one control period (zero torque), until
        reset_estop(). Posts the request; the data workers act on it at their next tick."""
        self.progress.estop_requested = reason
        self._set_arm_signals(estop=True, reset=False)

    def reset_estop(self) -> None:
        """The operator's explicit reset of a latched e-stop."""
        self.progress.estop_requested = ""
        self._set_arm_signals(estop=False, reset=True)

    # -- the run object ----------------------------------------------------------------------------
    def request_stop(self, reason: str = "requested") -> None:
        with self._stop_lock:
            if not self._stop_reason:
                self._stop_reason = reason
                self._signal_stop()

    def run(self, on_record: Callable[[str, dict, Progress], None] | None = None) -> Progress:
        """Start, supervise until the end, shut down; returns the final Progress.

        Raises WorkerCrashed when a worker failed (after the others saved and exited).
        """
        writer = MetricsWriter(self.run_dir, tensorboard=self._tensorboard)
        self._write_status("running")
        previous_sigterm = None
        if threading.current_thread() is threading.main_thread():
            # SIGTERM (a service manager, `kill`) stops as cleanly as Ctrl-C does.
            def on_sigterm(signum, frame):
                raise KeyboardInterrupt

            previous_sigterm = signal.signal(signal.SIGTERM, on_sigterm)
        crashed: list[str] = []
        stop_since = None
        self._finished: set[str] = set()
        try:
            self._launch()
            self.progress.state = "running"
            while True:
                try:
                    for stream, record in self._records(0.2):
                        crashed += self._handle(stream, record, writer, on_record)
                    codes = self._exit_codes()
                    for name, code in codes.items():
                        if code not in (None, 0) and not any(name in c for c in crashed):
                            crashed.append(f"{name} exited with code {code} (killed, or out of "
                                           f"memory?)")
                    if crashed:
                        self.request_stop("crashed")
                    data_done = all(codes[n] is not None or n in self._finished
                                    for n in codes if n.startswith("data"))
                    if data_done and not self._stop_reason:
                        self.request_stop("budget reached")
                    if self._stop_reason:
                        stop_since = stop_since or time.monotonic()
                        if all(code is not None for code in codes.values()):
                            break
                        if time.monotonic() - stop_since > SHUTDOWN_TIMEOUT_S:
                            crashed.append(f"workers still running {SHUTDOWN_TIMEOUT_S:g} s after "
                                           f"the stop: {[n for n, c in codes.items() if c is None]}")
                            self._terminate()
                            break
                except KeyboardInterrupt:
                    self.request_stop("interrupted (Ctrl-C)")
            for stream, record in self._records(0.0):  # the last records
                crashed += self._handle(stream, record, writer, on_record)
        except BaseException as exc:  # the supervisor itself failed (e.g. a worker would not start)
            crashed.append(f"the supervisor raised {type(exc).__name__}: {exc}")
            self._stop_reason = self._stop_reason or "crashed"
            self._signal_stop()
            raise
        finally:
            if previous_sigterm is not None:
                signal.signal(signal.SIGTERM, previous_sigterm)
            writer.close()
            self._close()
            self.progress.ended = time.time()
            self.progress.reason = self._stop_reason
            self.progress.state = ("crashed" if crashed else
                                   "stopped" if self._stop_reason.startswith(("interrupted",
                                                                              "operator"))
                                   else "completed")
            self.progress.error = "\n".join(crashed)
            self._write_status(self.progress.state)
        if crashed:
            raise WorkerCrashed(f"the run stopped because a worker failed: {crashed[0]}\n"
                                f"everything collected is in {self.run_dir / 'data'}; checkpoints "
                                f"in {self.run_dir / 'checkpoints'}; continue with "
                                f"`robot-app resume {self.run_dir}`")
        return self.progress

    # -- helpers -----------------------------------------------------------------------------------
    def _handle(self, stream, record, writer, on_record) -> list[str]:
        if stream == "_error":
            self._finished.add(record["worker"])
            return [f"{record['worker']} raised {record['error']}\n{record['traceback']}"]
        if stream == "arm":  # live state for the panel, ten a second per arm: not written
            with self.progress._lock:
                self.progress.arms[record["worker"]] = record
            if on_record is not None:
                on_record(stream, record, self.progress)
            return []
        if stream == "_exit":  # the worker finished and saved; its process is ending
            self._finished.add(record["worker"])
            self.progress.learning_ended = record["wall_time"]
            return []
        if stream == "data":  # the run's robot time, all arms together (s)
            self.progress.robot_time_s += record["episode_robot_time_s"]
            record = {**record, "total_robot_time_s": self.progress.robot_time_s}
        self.progress.update(stream, record)
        if stream == "eval" and record["success_rate"] >= self.config.success_rate:
            if np.isnan(self.progress.success_robot_time_s):
                self.progress.success_robot_time_s = record["robot_time_s"]
            if self.config.stop_on_success:
                self.request_stop("success")
        writer.write(stream, record)
        if on_record is not None:
            on_record(stream, record, self.progress)
        return []

    def _write_status(self, state: str) -> None:
        path = self.run_dir / "status.json"
        previous = read_json(path) if path.exists() else {}
        sessions = previous.get("sessions", [])
        snap = self.progress.snapshot()
        session = {"started": snap["started"], "ended": snap["ended"], "resume": self.resume,
                   "state": state, "reason": snap["reason"]}
        if sessions and sessions[-1]["started"] == snap["started"]:
            sessions[-1] = session
        else:
            sessions.append(session)
        write_json(path, {"state": state, "mode": self.mode, "runtime": type(self).__name__,
                          **{k: snap[k] for k in ("reason", "trajectories", "env_steps",
                                                  "robot_time_s", "success_robot_time_s",
                                                  "eval_success_rate", "eval_final_distance_m",
                                                  "collection_started", "collection_ended",
                                                  "collection_s", "learning_ended", "error")},
                          "sessions": sessions})
