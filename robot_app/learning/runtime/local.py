"""The default runtime: one process per worker on this machine.

Processes start with the `forkserver` method: a fresh server process, started once per
supervisor process, imports torch, MuJoCo, Pinocchio and the workers' modules (WORKER_PRELOAD),
and each worker is forked from it. A worker thus never inherits the supervisor's torch, MuJoCo
or thread state (the server has run nothing but imports), as with `spawn`, but it does not
import them again: with `spawn` every worker did, four at once on 2 cores, at every run's start
(tests/sim/test_async_runtime.py and test_async_stops.py, one file then, 14 runs: 107 s with
spawn, 83 s with the fork server). The server keeps the environment and working directory of
the moment it started; workers get everything they need as arguments (config, run folder), not
from either. Each worker sets its own torch threads (AsyncConfig.torch_threads, 1 by default: a
data worker that mostly sleeps in realtime pacing, a model worker and a policy worker fit two
cores). Workers ignore SIGINT: a Ctrl-C reaches the supervisor, which asks every worker to stop;
they finish their step, save their checkpoints and exit.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import sys
import time
from pathlib import Path

from robot_app.control.operator import EventArmSignals
from robot_app.learning.runtime.base import Runtime, guarded, label, run_worker, worker_names
from robot_app.learning.servers import (LocalDataServer, ParamLayout, SharedParamServer,
                                        TrajectoryJournal)
from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.payloads import ModelPayload, PolicyPayload, RestartPayload


def _process_main(kind: str, index: int, config_json: str, servers: Servers, stop_event,
                  telemetry, run_dir: str, resume: bool, arm: EventArmSignals) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor decides when to stop
    config = AsyncConfig.model_validate_json(config_json)

    def emit(stream: str, record: dict) -> None:
        telemetry.put((stream, {"wall_time": time.time(), **record}))

    parent = mp.parent_process()

    def should_stop() -> bool:
        # A supervisor that died (SIGKILL, a crash) cannot set the event: stop with it, or the
        # learners would run on as orphans, and an orphaned arm would hold its last policy.
        return stop_event.is_set() or (parent is not None and not parent.is_alive())

    ctx = WorkerContext(Path(run_dir), should_stop, emit, resume,
                        arm if kind == "data" else None)
    clean = guarded(kind, index, lambda: run_worker(kind, index, config, servers, ctx), emit)
    servers.data.release()
    telemetry.close()
    telemetry.join_thread()  # every record is in the pipe before the process ends
    sys.exit(0 if clean else 1)


# What the fork server imports before it forks any worker (an ImportError is skipped by
# multiprocessing: the worker then imports it itself, as under spawn).
WORKER_PRELOAD = ["torch", "mujoco", "pinocchio", "robot_app.env",
                  "robot_app.learning.runtime.local"]


def worker_context() -> mp.context.BaseContext:
    """The multiprocessing context workers start in (see the module doc)."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(WORKER_PRELOAD)  # no effect once the server runs
    return ctx


class LocalRuntime(Runtime):
    """Workers as processes on this machine; servers in shared memory-mapped blocks."""

    def _launch(self) -> None:
        ctx = worker_context()
        self._stop_event = ctx.Event()
        self._arm = EventArmSignals(ctx.Event(), ctx.Event())
        if self.progress.estop_requested:  # an e-stop pressed while the run was starting
            self._arm.estop.set()
        self._telemetry = ctx.Queue()
        params_dir = self.run_dir / "params"
        self._servers = Servers(
            data=LocalDataServer(ctx, TrajectoryJournal(self.run_dir / "data"),
                                 initial=self.initial_counts),
            model=SharedParamServer(ctx, ParamLayout.of(ModelPayload.template(self.config)),
                                    params_dir / "model.bin"),
            policy=SharedParamServer(ctx, ParamLayout.of(PolicyPayload.template(self.config)),
                                     params_dir / "policy.bin"),
            restart=None if self.config.restart_drop is None else SharedParamServer(
                ctx, ParamLayout.of(RestartPayload.template()), params_dir / "restart.bin"))
        self._processes: dict[str, mp.Process] = {}
        for kind, index in worker_names(self.config):
            process = ctx.Process(
                target=_process_main, name=f"robot_app-{label(kind, index)}", daemon=True,
                args=(kind, index, self.config.model_dump_json(), self._servers,
                      self._stop_event, self._telemetry, str(self.run_dir), self.resume,
                      self._arm))
            process.start()
            self._processes[label(kind, index)] = process
        if self._stop_reason:  # a stop requested while the workers were starting
            self._stop_event.set()

    def _records(self, timeout_s: float) -> list[tuple[str, dict]]:
        got = []
        try:
            got.append(self._telemetry.get(timeout=timeout_s) if timeout_s > 0
                       else self._telemetry.get_nowait())
            while True:
                got.append(self._telemetry.get_nowait())
        except queue.Empty:
            pass
        return got

    def _exit_codes(self) -> dict[str, int | None]:
        return {name: process.exitcode for name, process in self._processes.items()}

    def _signal_stop(self) -> None:
        if hasattr(self, "_stop_event"):
            self._stop_event.set()

    def _set_arm_signals(self, estop: bool, reset: bool) -> None:
        if not hasattr(self, "_arm"):
            return  # not launched yet: _launch reads progress.estop_requested
        self._arm.set(estop=estop, reset=reset)

    def _terminate(self) -> None:
        for process in self._processes.values():
            if process.is_alive():
                process.kill()
        for process in self._processes.values():
            process.join(5.0)

    def _close(self) -> None:
        if not hasattr(self, "_processes"):
            return
        for process in self._processes.values():
            process.join(5.0)
        self._servers.data.close()
