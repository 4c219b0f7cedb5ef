"""The Ray runtime: every worker and every server is a Ray actor.

    run = RayRuntime(config, run_dir)                  # a private local Ray instance, 2 CPUs
    run = RayRuntime(config, run_dir, address="auto")  # or "HOST:PORT": an existing cluster
    progress = run.run()                               # as LocalRuntime; then run.data_counts

Why: the same worker classes run unchanged, so an arm on another machine is one more DataWorker
actor there. The servers are actors with the interfaces of the local ones (journal before
accept; versioned params); workers hold picklable clients that wrap the actor handles and call
them synchronously. Telemetry goes through a ray.util.queue.Queue, the stop through a flag actor
each worker reads at most every STOP_POLL_S. Only the model and policy workers reserve CPU
(MODEL_POLICY_CPUS each), so any number of arms fits a 2-CPU instance.

The run folder is a path on the driver's machine, where the data server is pinned; but workers
use it too (a data worker reads the journal for its next sequence number, the model and policy
workers save checkpoints there). On a multi-machine cluster, put it on a filesystem shared at the
same path by every node (else checkpoints land on the workers' machines and a resume's remote
data workers restart at sequence 0, which the journal refuses), and install robot_app on every
node. A local instance started here binds loopback only, sends no usage statistics, has no
dashboard and is shut down at the end of run(); one we joined (or the caller's) is left running.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from robot_app.errors import ConfigError
from robot_app.learning.runtime.base import Runtime, guarded, label, run_worker, worker_names
from robot_app.learning.servers import (DataCounts, ParamLayout, Params, ServerError, Trajectory,
                                        TrajectoryJournal)
from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.payloads import ModelPayload, PolicyPayload, RestartPayload

STOP_POLL_S = 0.1  # a worker's should_stop() asks the flag actor at most this often
PULL_POLL_S = 0.02  # pull_all(wait_s) polls the data server this often while it waits
MODEL_POLICY_CPUS = 0.5  # Ray CPUs of the model and of the policy worker; the others take 0


def _get(ref):
    """ray.get, re-raising the actor's own exception (ServerError, ShapeError) as itself."""
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        if isinstance(exc.cause, Exception):
            raise exc.cause from None
        raise


class _DataServerActor:
    def __init__(self, journal_folder: str, initial: DataCounts) -> None:
        self.journal = TrajectoryJournal(journal_folder)
        self.pending: list[Trajectory] = []
        self.c = initial.as_dict()

    def push(self, trajectory: Trajectory) -> None:
        self.journal.append(trajectory)  # durable first: a crash after this loses nothing
        self.c["pushed"] += 1
        self.c["transitions_pushed"] += trajectory.steps
        self.c["robot_time_s"] += trajectory.robot_time_s
        self.pending.append(trajectory)

    def pull_all(self) -> list[Trajectory]:
        got, self.pending = self.pending, []
        self.c["pulled"] += len(got)
        self.c["transitions_pulled"] += sum(t.steps for t in got)
        return got

    def counts(self) -> DataCounts:
        return DataCounts(**self.c)


class RayDataServer:
    """The DataServer interface over a data-server actor handle (picklable)."""

    def __init__(self, actor) -> None:
        self.actor = actor  # a picklable handle: the client travels to every worker

    def push(self, trajectory: Trajectory) -> None:
        _get(self.actor.push.remote(trajectory))

    def pull_all(self, wait_s: float = 0.0) -> list[Trajectory]:
        """Everything pending, oldest first; waits up to wait_s for the first one."""
        deadline = time.monotonic() + wait_s
        while True:
            got = _get(self.actor.pull_all.remote())
            if got or time.monotonic() >= deadline:
                return got
            time.sleep(min(PULL_POLL_S, max(deadline - time.monotonic(), 0.0)))

    def counts(self) -> DataCounts:
        return _get(self.actor.counts.remote())


class _ParamServerActor:
    def __init__(self, spec: dict) -> None:
        self.layout, self.version, self.params = ParamLayout(spec), 0, None

    def push(self, version: int, params: Params) -> None:
        self.layout.check(params)
        if version <= self.version:
            raise ServerError(f"push of version {version} refused: the server holds version "
                              f"{self.version}; versions must increase (two writers?)")
        self.version, self.params = int(version), params

    def pull(self, newer_than: int = -1):
        return None if self.version <= max(newer_than, 0) else (self.version, self.params)

    def get_version(self) -> int:
        return self.version


class RayParamServer:
    """The ParamServer interface over a param-server actor handle (picklable)."""

    def __init__(self, actor) -> None:
        self.actor = actor

    @property
    def version(self) -> int:
        return _get(self.actor.get_version.remote())

    def push(self, version: int, params: Params) -> None:
        _get(self.actor.push.remote(version, params))

    def pull(self, newer_than: int = -1) -> tuple[int, Params] | None:
        got = _get(self.actor.pull.remote(newer_than))  # None when nothing newer (0: empty)
        if got is None:
            return None  # else copies: arrays from the object store are read-only views
        return got[0], {name: np.array(a) for name, a in got[1].items()}


def make_servers(config: AsyncConfig, run_dir: Path,
                 initial: DataCounts = DataCounts()) -> tuple[Servers, list]:
    """The data and param-server actors of a run (Ray initialised): (clients, actor handles).
    The data server journals to run_dir/data, so it is pinned to this (the driver's) node."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    # Ship this module's classes by value: a server's process then imports robot_app.learning.
    # servers (0.2 s), not this module's torch (2.5 s); on 2 cores that is most of the start.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    data = ray.remote(_DataServerActor).options(num_cpus=0, scheduling_strategy=here).remote(
        str(Path(run_dir) / "data"), initial)
    param = ray.remote(_ParamServerActor).options(num_cpus=0)
    model = param.remote(ParamLayout.of(ModelPayload.template(config)).spec)
    policy = param.remote(ParamLayout.of(PolicyPayload.template(config)).spec)
    actors = [data, model, policy]
    restart = None
    if config.restart_drop is not None:  # the evaluator -> policy worker channel
        actors.append(param.remote(ParamLayout.of(RestartPayload.template()).spec))
        restart = RayParamServer(actors[-1])
    return Servers(RayDataServer(data), RayParamServer(model), RayParamServer(policy),
                   restart), actors


class _StopFlag:
    value = False
    estop = False
    reset = False

    def set(self) -> None:
        self.value = True

    def is_set(self) -> bool:
        return self.value

    def set_arm(self, estop: bool, reset: bool) -> None:
        self.estop, self.reset = estop, reset

    def arm(self) -> tuple[bool, bool]:
        return self.estop, self.reset

    def reset_done(self) -> None:
        self.reset = False


class _ActorArmSignals:
    """ArmSignals read from the flag actor on every call (an e-stop must not wait on a cache;
    one actor call is about a millisecond)."""

    def __init__(self, flag) -> None:
        self.flag = flag

    def _read(self) -> tuple[bool, bool]:
        import ray

        try:
            return tuple(ray.get(self.flag.arm.remote()))
        except ray.exceptions.RayError:  # the supervisor is gone: treat it as an e-stop
            return True, False

    def estop_requested(self) -> bool:
        return self._read()[0]

    def reset_requested(self) -> bool:
        return self._read()[1]

    def reset_done(self) -> None:
        import ray

        ray.get(self.flag.reset_done.remote())


class _CachedStop:
    """should_stop() for a worker: asks the flag actor at most every STOP_POLL_S."""

    def __init__(self, flag) -> None:
        self.flag, self.value, self.asked = flag, False, -float("inf")

    def __call__(self) -> bool:
        if not self.value and time.monotonic() - self.asked >= STOP_POLL_S:
            import ray

            try:
                self.value = bool(ray.get(self.flag.is_set.remote()))
            except ray.exceptions.RayError:  # the supervisor is gone: stop and save
                self.value = True
            self.asked = time.monotonic()
        return self.value


class _WorkerActor:
    def run(self, kind: str, index: int, config_json: str, servers: Servers, telemetry, flag,
            run_dir: str, resume: bool) -> bool:
        with contextlib.suppress(ValueError):  # ValueError: not the process's main thread
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor decides when to stop
        config = AsyncConfig.model_validate_json(config_json)

        def emit(stream: str, record: dict) -> None:
            telemetry.put((stream, {"wall_time": time.time(), **record}))

        ctx = WorkerContext(Path(run_dir), _CachedStop(flag), emit, resume,
                            _ActorArmSignals(flag) if kind == "data" else None)
        return guarded(kind, index, lambda: run_worker(kind, index, config, servers, ctx), emit)


def _connect(address: str | None) -> bool:
    """Start (address None) or join a Ray instance; True when this call started it."""
    if address is None:  # Ray's own switches: no usage reports; a node on 127.0.0.1 only
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # (as Ray does on macOS)
        loopback = os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0") == "0"
        # Ray starts its worker processes at niceness 15 (to spare its own GCS and raylet on a
        # big cluster). Here they are the run itself: at 15 the data workers' control loops, and
        # at 19 the model worker, lost the CPU to any other process on a busy 2-core machine
        # (a model worker got ~1.5 % of a core beside one busy loop). Workers start at 0; each
        # takes its own WORKER_NICENESS in run_worker.
        os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("the Ray runtime needs Ray: `pip install -e .[ray]` (or use "
                          "--runtime local)") from exc
    if ray.is_initialized():  # the caller's own Ray session: use it, leave it running
        return False
    quiet = {"logging_level": logging.WARNING, "configure_logging": True, "log_to_driver": True}
    if address is None:
        if loopback:  # the switch is read at import, and ray may have been imported before us
            with contextlib.suppress(ImportError):
                from ray._private import ray_constants
                ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(address="local", num_cpus=2, include_dashboard=False, **quiet)
        return True
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        if port.isdigit():  # fail in seconds, not after Ray's minutes of retries
            socket.create_connection((host or "127.0.0.1", int(port)), timeout=3.0).close()
        ray.init(address=address, **quiet)
    except Exception as exc:  # noqa: BLE001 - Ray raises many kinds here; say what to do
        raise ConfigError(f"could not connect to the Ray cluster at {address!r} ({exc}); "
                          f"start one with `ray start --head`, give its HOST:PORT or 'auto', "
                          f"or use --runtime local") from exc
    return False


class RayRuntime(Runtime):
    """Workers and servers as Ray actors, on a local instance or an existing cluster."""

    def __init__(self, config: AsyncConfig, run_dir: str | Path, *, resume: bool = False,
                 tensorboard: bool = True, address: str | None = None) -> None:
        super().__init__(config, run_dir, resume=resume, tensorboard=tensorboard)
        self.run_dir = self.run_dir.resolve()  # the actors may have another working directory
        self.address, self.data_counts = address, None  # data_counts: the final DataCounts
        self._owns_ray, self._actors, self._workers = _connect(address), [], {}
        self._runs, self._codes = {}, {}
        self._undelivered: list[tuple[str, dict]] = []  # records made here (a dead actor)

    def _launch(self) -> None:
        import ray
        from ray.util.queue import Queue

        config = self.config
        for field in ("task", "calibration"):  # a relative path means this machine's cwd
            value = getattr(config, field)
            if value and Path(value).exists():
                config = config.model_copy(update={field: str(Path(value).resolve())})
        self._servers, self._actors = make_servers(config, self.run_dir, self.initial_counts)
        self._flag = ray.remote(_StopFlag).options(num_cpus=0).remote()
        self._telemetry = Queue(actor_options={"num_cpus": 0})
        self._actors.append(self._flag)
        worker = ray.remote(_WorkerActor)
        for kind, index in worker_names(config):
            cpus = MODEL_POLICY_CPUS if kind in ("model", "policy") else 0
            actor = worker.options(num_cpus=cpus, max_restarts=0).remote()
            self._actors.append(actor)
            self._workers[label(kind, index)] = actor
            self._runs[label(kind, index)] = actor.run.remote(
                kind, index, config.model_dump_json(), self._servers, self._telemetry,
                self._flag, str(self.run_dir), self.resume)
            self._codes[label(kind, index)] = None
        if self._stop_reason:  # a stop requested while the workers were starting
            self._signal_stop()
        if self.progress.estop_requested:
            self._set_arm_signals(estop=True, reset=False)

    def _set_arm_signals(self, estop: bool, reset: bool) -> None:
        if getattr(self, "_flag", None) is not None:
            _get(self._flag.set_arm.remote(estop, reset))

    def _records(self, timeout_s: float) -> list[tuple[str, dict]]:
        from ray.util.queue import Empty

        got, self._undelivered = self._undelivered, []
        with contextlib.suppress(Empty):
            if not got:  # wait for the first one only when none is made here
                got.append(self._telemetry.get(timeout=timeout_s) if timeout_s > 0
                           else self._telemetry.get_nowait())
            got += self._telemetry.get_nowait_batch(self._telemetry.qsize())
        return got

    def _exit_codes(self) -> dict[str, int | None]:
        import ray

        running = {ref: name for name, ref in self._runs.items() if self._codes[name] is None}
        if running:
            done, _ = ray.wait(list(running), num_returns=len(running), timeout=0)
            for ref in done:
                name = running[ref]
                try:
                    self._codes[name] = 0 if ray.get(ref) else 1
                except ray.exceptions.RayError as exc:  # died, or failed outside guarded()
                    self._codes[name] = 1
                    what = ("its Ray actor died (killed, out of memory, or its node was lost)"
                            if isinstance(exc, ray.exceptions.RayActorError) else "it failed")
                    self._undelivered.append(("_error", {"worker": name, "traceback": str(exc),
                                                         "error": f"{type(exc).__name__}: {what}"}))
        pending = {record["worker"] for _, record in self._undelivered}
        return {name: None if name in pending else code for name, code in self._codes.items()}

    def _signal_stop(self) -> None:
        if getattr(self, "_flag", None) is not None:
            _get(self._flag.set.remote())

    def _terminate(self) -> None:
        import ray

        for name, actor in self._workers.items():
            if self._codes[name] is None:
                ray.kill(actor, no_restart=True)

    def _close(self) -> None:
        import ray

        if not ray.is_initialized():
            return
        try:
            if getattr(self, "_servers", None) is not None:
                with contextlib.suppress(ray.exceptions.RayError):  # a dead data server
                    self.data_counts = self._servers.data.counts()
            for actor in self._actors:
                ray.kill(actor, no_restart=True)
            if getattr(self, "_telemetry", None) is not None:
                self._telemetry.shutdown(force=True)
        finally:
            self._actors = []
            if self._owns_ray:
                ray.shutdown()
                self._owns_ray = False
