"""What every asynchronous runtime shares: the run object and its supervisor loop.

    run = LocalRuntime(config, run_dir)          # or RayRuntime(config, run_dir, address=...)
    summary = run.run(on_record=print_progress)  # start the workers, supervise, shut down
    # or, from another thread (the panel): run.request_stop("operator"); run.progress.snapshot()

A runtime only decides where the workers live (processes, Ray actors) and how records reach the
supervisor. On a resume it first checks every file the workers will read (run_checks: a damaged
checkpoint or journal entry is a RunError naming it, before any worker starts; again under the
lock, which also removes .tmp leftovers), and it counts the trajectories the model worker
quarantines. The supervisor holds the run folder's lock (runs.RunLock) while it runs, writes every
telemetry record to the run folder, keeps the progress snapshot, stops the run at a limit, at the
success criterion, on request or on Ctrl-C, and turns a crashed worker into WorkerCrashed after
every other worker has saved and exited.

Progress.reason names what ended the run, and Progress.state follows from it:

    completed   "trajectory cap N reached", "robot-time budget X s reached" (each data worker
                says which of its shares it used up, in a `_done` record), "iteration cap N
                reached" (sequential), "evaluation success (...)"
    stopped     "interrupted (Ctrl-C)", "interrupted (SIGTERM)", or the words of whoever called
                request_stop (the panel: "operator", "panel closed")
    crashed     "crashed: <worker> raised <error>" / "crashed: <worker> exited with code N"
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
import traceback
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from robot_app.errors import RobotAppError
from robot_app.learning.servers import DataCounts
from robot_app.learning.workers import (AsyncConfig, DataWorker, EvalWorker, ModelWorker,
                                        PolicyWorker, Servers, WorkerContext)
from robot_app.learning.run_checks import check_resumable, quarantine_count
from robot_app.learning.telemetry import evaluation_passes
from robot_app.learning.runtime.progress import CARRIED_OVER, Progress  # noqa: F401
from robot_app.runs import (LIVE_STATES, MetricsWriter, RunLock, read_json, refuse_if_in_use,
                            remove_tmp_files, run_task, write_json)

SHUTDOWN_TIMEOUT_S = 60.0  # after a stop, workers finish their step and save within this
# s after a stop, for a worker that had not even started (its "_started" record): on a starved
# machine importing torch and building a worker can take minutes, and such a worker only has
# to see the stop and exit; one that never starts is killed after this.
STARTUP_GRACE_S = 300.0
WORKER_NICENESS = {"model": 5, "policy": 5, "eval": 10}  # data workers keep the default 0


class WorkerCrashed(RobotAppError):
    """A worker raised or died; the run was stopped and everything collected is saved."""


def worker_names(config: AsyncConfig) -> list[tuple[str, int]]:
    """Every worker of a run. The evaluator runs on its own MuJoCo arm of the task whatever the
    training backend: for the CAN backend's simulated drives that is the same physics, so a
    CAN run passes (and stops, and delivers) on the same criterion as a MuJoCo one; for a real
    arm on CAN it is the simulation's verdict on the policy, not the arm's."""
    names = [("data", i) for i in range(config.data_workers)] + [("model", 0), ("policy", 0)]
    return names + ([("eval", 0)] if config.eval_episodes else [])


def label(kind: str, index: int) -> str:
    return f"{kind}{index}" if kind == "data" else kind


def run_worker(kind: str, index: int, config: AsyncConfig, servers: Servers,
               ctx: WorkerContext) -> None:
    """The body of every worker process or actor: threads, seeds, then the worker's loop."""
    torch.set_num_threads(config.torch_threads)
    # The arm comes first: learning yields the CPU to the control loop (a starved data worker
    # overruns its ticks, and robot time is what the run is measured in).
    if hasattr(os, "nice"):
        _renice_to(WORKER_NICENESS.get(kind, 0))
    # crc32, not hash(): str hashes differ per process (PYTHONHASHSEED), so a seed would not
    # give the same run twice
    torch.manual_seed(config.seed * 1000 + zlib.crc32(kind.encode()) % 1000 + index)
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


def _renice_to(niceness: int) -> None:
    """Raise this process's niceness to `niceness` (absolute, not an increment: a process that a
    launcher, or a joined Ray cluster, already started nicer keeps its niceness rather than
    going to 19, where it gets almost no CPU beside any busy process)."""
    current = os.nice(0)
    if current < niceness:
        os.nice(niceness - current)


def guarded(kind: str, index: int, body: Callable[[], None],
            emit: Callable[[str, dict], None]) -> bool:
    """Run body; report an exception as an `_error` record (with its traceback). True if clean.
    A `_started` record first tells the supervisor the worker is up (its shutdown clock)."""
    emit("_started", {"worker": label(kind, index)})
    try:
        body()
    except BaseException as exc:  # noqa: BLE001 - reported to the supervisor, then re-raised
        emit("_error", {"worker": label(kind, index), "error": f"{type(exc).__name__}: {exc}",
                        "traceback": traceback.format_exc()})
        return False
    emit("_exit", {"worker": label(kind, index)})
    return True


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """SIGTERM (a service manager, `kill`) stops as cleanly as Ctrl-C: it raises
    KeyboardInterrupt in the main thread. Yields a one-item list naming the interruption."""
    which = ["interrupted (Ctrl-C)"]
    if threading.current_thread() is not threading.main_thread():
        yield which  # signals reach the main thread only (the panel runs runs in a thread)
        return

    def on_sigterm(signum, frame):
        which[0] = "interrupted (SIGTERM)"
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield which
    finally:
        signal.signal(signal.SIGTERM, previous)


def journal_counts(run_dir: Path, config: AsyncConfig) -> DataCounts:
    """Counts of the trajectories already in a run folder's journal, for a resume, after
    checking everything the resume's workers will read (run_checks.check_resumable: RunError
    naming a damaged or missing file, before any worker starts)."""
    status_path = run_dir / "status.json"
    found = check_resumable(run_dir, config, read_json(status_path) if status_path.exists()
                            else {})
    steps = sum(t.steps for t in found)
    return DataCounts(len(found), len(found), steps, steps, sum(t.robot_time_s for t in found))


class Runtime(ABC):
    """The supervisor loop; subclasses place the workers (see LocalRuntime, RayRuntime)."""

    mode = "async"

    def __init__(self, config: AsyncConfig, run_dir: str | Path, *, resume: bool = False,
                 tensorboard: bool = True) -> None:
        self.config, self.run_dir, self.resume = config, Path(run_dir), resume
        self.task = run_task(self.run_dir, config.task)  # RUN/task.toml when it has one
        self.progress = Progress()
        self._tensorboard = tensorboard
        self._stop_reason, self._stop_state = "", ""
        self._stop_lock = threading.Lock()
        self._lock: RunLock | None = None  # the run folder's, held by run()
        self._done: dict[str, dict] = {}  # data worker -> its `_done` record (counts, shares)
        refuse_if_in_use(self.run_dir)  # early, before the journal is read; run() locks it
        # Checked now, so that a damaged folder is refused before the caller changes anything
        # (launch writes the new budgets after this), and again under the lock in run().
        self._set_initial(journal_counts(self.run_dir, config) if resume else DataCounts())

    def _set_initial(self, counts: DataCounts) -> None:
        self.initial_counts = counts
        self.progress.trajectories = counts.pushed
        self.progress.env_steps = counts.transitions_pushed
        self.progress.robot_time_s = counts.robot_time_s
        self.progress.quarantined = quarantine_count(self.run_dir)
        status = self.run_dir / "status.json"
        if self.resume and status.exists():  # what earlier sessions measured, carried on
            previous = read_json(status)
            for name in CARRIED_OVER:
                if previous.get(name) is not None:
                    setattr(self.progress, name, previous[name])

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
    def request_stop(self, reason: str = "operator") -> None:
        """Stop the run cleanly (state "stopped", reason the given words); from any thread."""
        self._end(reason, "stopped")

    def _end(self, reason: str, state: str) -> None:
        """The first call decides the run's reason and final state; workers are told to stop."""
        with self._stop_lock:
            if not self._stop_reason:
                self._stop_reason, self._stop_state = reason, state
                self._signal_stop()

    def run(self, on_record: Callable[[str, dict, Progress], None] | None = None) -> Progress:
        """Start, supervise until the end, shut down; returns the final Progress.

        Raises WorkerCrashed when a worker failed (after the others saved and exited), and
        RunInUse when another live process holds the run folder.
        """
        self._lock = RunLock.acquire(self.run_dir)  # held until the final status is written
        try:
            remove_tmp_files(self.run_dir)  # writes a killed process left half done
            if self.resume:  # again, under the lock: another resume may have run meanwhile
                self._set_initial(journal_counts(self.run_dir, self.config))
            writer = MetricsWriter(self.run_dir, tensorboard=self._tensorboard)
            self._write_status("running")
        except BaseException:
            self._lock.release()
            raise
        crashed: list[str] = []
        self._finished: set[str] = set()
        self._started: dict[str, float] = {}  # worker -> time.monotonic() of its start
        with _sigterm_as_ctrl_c() as interrupt:
            try:
                self._launch()
                self.progress.state = "running"
                self._supervise(writer, on_record, crashed, interrupt)
                for stream, record in self._records(0.0):  # the last records
                    crashed += self._handle(stream, record, writer, on_record)
            except BaseException as exc:  # the supervisor failed (e.g. a worker would not start)
                crashed.append(f"the supervisor raised {type(exc).__name__}: {exc}")
                self._end(f"crashed: {crashed[-1].splitlines()[0]}", "crashed")
                self._signal_stop()
                raise
            finally:
                writer.close()
                self._close()
                self._finish(crashed)
        if crashed:
            # the first line in the terminal; every traceback in status.json's "error"
            raise WorkerCrashed(f"the run stopped because a worker failed: "
                                f"{crashed[0].splitlines()[0]}\n"
                                f"(tracebacks: \"error\" in {self.run_dir / 'status.json'})\n"
                                f"everything collected is in {self.run_dir / 'data'}; checkpoints "
                                f"in {self.run_dir / 'checkpoints'}; continue with "
                                f"`robot-app resume {self.run_dir}`")
        return self.progress

    def _supervise(self, writer, on_record, crashed: list[str], interrupt: list[str]) -> None:
        """Hand out records and watch the workers until every one has exited after a stop (or
        SHUTDOWN_TIMEOUT_S after it, when the rest are killed). Appends failures to crashed."""
        stop_since = None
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
                    self._end(f"crashed: {crashed[0].splitlines()[0]}", "crashed")
                data_done = all(codes[n] is not None or n in self._finished
                                for n in codes if n.startswith("data"))
                if data_done and not self._stop_reason:
                    self.progress.limit, reason = self._limit_reached()
                    self._end(reason, "completed")
                if self._stop_reason:
                    stop_since = stop_since or time.monotonic()
                    if all(code is not None for code in codes.values()):
                        return
                    overdue = self._overdue(codes, stop_since)
                    if overdue:
                        crashed.append(f"workers still running {SHUTDOWN_TIMEOUT_S:g} s after "
                                       f"the stop: {overdue}")
                        self._terminate()
                        return
            except KeyboardInterrupt:
                self._end(interrupt[0], "stopped")

    def _overdue(self, codes: dict[str, int | None], stop_since: float) -> list[str]:
        """Workers still running SHUTDOWN_TIMEOUT_S after the stop (or after their own start,
        when they started later), or STARTUP_GRACE_S after it without having started."""
        now, late = time.monotonic(), []
        for name, code in codes.items():
            if code is not None:
                continue
            started = self._started.get(name)
            if started is None:
                if now - stop_since > STARTUP_GRACE_S:
                    late.append(name)
            elif now - max(stop_since, started) > SHUTDOWN_TIMEOUT_S:
                late.append(name)
        return late

    def _finish(self, crashed: list[str]) -> None:
        """The final state, reason and status.json; then the run folder's lock goes."""
        self.progress.ended = time.time()
        self.progress.reason = self._stop_reason
        if crashed and self._stop_state != "crashed":  # a worker failed while stopping
            self.progress.reason = (f"crashed: {crashed[0].splitlines()[0]} (while stopping "
                                    f"after: {self._stop_reason})")
        self.progress.state = "crashed" if crashed else self._stop_state or "completed"
        self.progress.error = "\n".join(crashed)
        try:
            self._write_status(self.progress.state)
        finally:
            self._lock.release()

    # -- helpers -----------------------------------------------------------------------------------
    def _limit_reached(self) -> tuple[str, str]:
        """(limit, reason) once every data worker ended on its own: which limit each one used up
        (its `_done` record: the counts against its share of the cap and of the budget), by
        name. A trainer that sends no `_done` record (sequential) is judged by the counts."""
        config, p = self.config, self.progress
        cap = f"trajectory cap {getattr(config, 'total_trajectories', 0)} reached"
        budget = f"robot-time budget {config.robot_time_budget_s:g} s reached"
        found: dict[str, str] = {}  # limit -> reason, in the order found
        for done in self._done.values():  # a share of None: that limit is not set
            quota, time_quota_s = done.get("quota"), done.get("time_quota_s")
            if quota is not None and done["trajectories"] >= quota:
                found.setdefault("trajectory cap", cap)
            if time_quota_s is not None and done["robot_time_s"] >= time_quota_s:
                found.setdefault("robot-time budget", budget)
        if not self._done:
            iterations = getattr(config, "iterations", None)
            if p.robot_time_s >= config.robot_time_budget_s:
                found["robot-time budget"] = budget
            elif iterations is not None and p.policy_version >= iterations:
                found["iteration cap"] = f"iteration cap {iterations} reached"
        if not found:
            return "", "the data workers ended without reaching a limit"
        return " and ".join(found), " and ".join(found.values())

    def _handle(self, stream, record, writer, on_record) -> list[str]:
        if stream == "_started":  # the worker is up: its shutdown clock starts no earlier
            self._started[record["worker"]] = time.monotonic()
            return []
        if stream == "_done":  # a data worker's last word: which of its shares it used up
            self._done[f"data{record['worker']}"] = record
            return []
        if stream == "_quarantine":  # the model worker set a bad trajectory aside
            with self.progress._lock:
                self.progress.quarantined += 1
            if on_record is not None:
                on_record("quarantine", record, self.progress)
            return []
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
        if stream == "eval" and evaluation_passes(record, self.config.success_rate):
            if np.isnan(self.progress.success_robot_time_s):
                self.progress.success_robot_time_s = record["robot_time_s"]
            if self.config.stop_on_success:
                self.progress.limit = "success"
                self._end(f"evaluation success ({record['pass_rate']:.0%} of the episodes "
                          f"below the pass distance, target {self.config.success_rate:.0%})",
                          "completed")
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
        for earlier in sessions[:-1]:  # we hold the lock: a session still "running" died
            if earlier.get("state") in LIVE_STATES:
                earlier["state"] = "interrupted"
        write_json(path, {"state": state, "mode": self.mode, "runtime": type(self).__name__,
                          **{k: snap[k] for k in ("reason", "limit", "trajectories", "env_steps",
                                                  "robot_time_s", "reset_robot_time_s",
                                                  "resets_detoured", "resets_away_from_start",
                                                  "success_robot_time_s",
                                                  "eval_success_rate", "eval_final_distance_m",
                                                  "delivered_policy", "delivered_success_rate",
                                                  "delivered_final_distance_m",
                                                  "delivered_robot_time_s",
                                                  "delivered_policy_version",
                                                  "collection_started", "collection_ended",
                                                  "collection_s", "learning_ended",
                                                  "quarantined", "error")},
                          "sessions": sessions})
