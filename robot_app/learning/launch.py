"""One way to build every run: a validated RunRequest in, a Run out.

    from robot_app.learning.launch import RunRequest, make_run
    run = make_run(RunRequest(task="reach", budget_s=60))    # async MB-MPO, local processes
    progress = run.run(on_record=show)                       # blocks until the run ends
    # from any other thread: run.request_stop("operator"), run.estop("..."), run.reset_estop(),
    # run.progress.snapshot()
    run = make_run(RunRequest(resume="runs/20250101-120000-reach-async", budget_s=900))

Modes: "async" (LocalRuntime, or RayRuntime with runtime="ray"), "sequential" (SequentialRun),
"gym" (the learner on a gymnasium env), "replay" (a past run's deterministic policy for one
episode on a simulated arm, in real time, through the control loop and the safety layer,
publishing "arm" records) and "video" (a past run's evaluation video, recorded first if it has
none, played as "frame" records at 10 frames/s).

make_run checks the whole request before it writes anything: bad input raises ConfigError (or
RunError for a run folder that cannot be used) and leaves no run folder behind. It is the only
place that creates run folders and writes their config.json (robot_app.runs.write_run_config).
The CLI and the panel both call it, so the same request gives the same run folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from robot_app.config import FrozenModel, PositiveFloat, validate_model
from robot_app.errors import ConfigError
from robot_app.learning.algorithms import Algorithm
from robot_app.learning.normaliser import ObsNormalizer
from robot_app.runs import new_run_dir, read_run, save_task_copy, write_run_config

Mode = Literal["async", "sequential", "gym", "replay", "video"]
OnRecord = Callable[[str, dict, object], None]  # (stream, record, progress)

# The fields each mode takes. Any other field set to anything but its default is refused, so
# nothing a caller asks for is silently ignored.
_COMMON = {"mode", "task", "algo", "seed"}
_LEARNING = _COMMON | {"pacing", "time_scale", "budget_s", "eval_episodes", "stop_on_success",
                       "reset", "pass_margin", "pass_rate", "confirm_pass", "confirm_episodes",
                       "epochs", "policy_steps", "device", "runs_dir", "tensorboard", "backend",
                       "obs_normalizer", "training_noise_rad"}
MODE_FIELDS: dict[str, set[str]] = {
    "async": _LEARNING | {"runtime", "address", "calibration", "trajectories", "data_workers",
                         "learning_order", "collection_batch", "max_kl", "deploy_average",
                         "restart_from_best",
                         "model_motion_scale", "visited_starts",
                         "policy_steps_per_trajectory", "model_points"},
    "sequential": _LEARNING | {"iterations", "rollouts", "max_kl", "model_points"},
    "gym": _COMMON | {"env_steps", "rollouts", "epochs", "policy_steps", "eval_episodes",
                      "reward", "out"},
    "replay": {"mode", "source", "pacing", "time_scale", "seed"},
    "video": {"mode", "source"},
}
RESUME_FIELDS = {"mode", "resume", "budget_s", "trajectories", "runtime", "address", "tensorboard"}


class RunRequest(FrozenModel):
    """Everything a caller can ask of a run; None means the mode's config default.

    Units: budget_s in training robot seconds; time_scale in robot seconds per wall second.
    """

    mode: Mode = "async"
    task: str = "reach"  # a name in tasks/ or a path to a .toml; gym: a gymnasium env id
    algo: Algorithm = "mbmpo"  # a name of the improver registry (learning.improvers)
    runtime: Literal["local", "ray"] = "local"  # async: worker processes or Ray actors
    address: str | None = None  # ray: "auto" or HOST:PORT of a running cluster (None: start one)
    backend: Literal["mujoco", "can"] = "mujoco"
    calibration: str | None = None  # can: a name in calibration/ or a path
    pacing: Literal["realtime", "fast"] | None = None  # MuJoCo; None: async and replay realtime,
    time_scale: PositiveFloat = 1.0  # sequential fast
    budget_s: PositiveFloat | None = None  # stop after this much training robot time (s)
    trajectories: int | None = Field(None, gt=0)  # async: the trajectory cap
    data_workers: int | None = Field(None, gt=0)
    eval_episodes: int | None = Field(None, ge=0)  # per evaluation; 0: none
    stop_on_success: bool = True
    # the guard band of an evaluation's pass, a fraction of the task's threshold (None: the task
    # file's pass_margin, else 0.2; learning.telemetry.pass_distance)
    pass_margin: float | None = Field(None, ge=0, lt=1)
    # the fraction of an evaluation's episodes (each set's) that must end below the pass
    # distance (None: the task file's pass_rate, 0.9 unless it asks for more). Stricter only: issue 16's reliable criterion is at least 90 %.
    pass_rate: float | None = Field(None, ge=0.9, le=1)
    confirm_pass: bool = True  # a pass needs a second, fresh evaluation set to pass too
    confirm_episodes: int | None = Field(None, ge=20)  # that set's size (None: eval_episodes)
    # async: deploy the Polyak average of the policy steps' adaptations, this many steps' time
    # constant (AsyncConfig.deploy_average_steps; None: the latest step's)
    deploy_average: int | None = Field(None, ge=2)
    # async: send the policy worker back to the best evaluated policy when an evaluation's
    # success rate falls this far below the best's (AsyncConfig.restart_drop; None: never)
    restart_from_best: float | None = Field(None, gt=0, le=1)
    reset: Literal["physical", "teleport"] = "physical"  # MuJoCo: how episodes start
    # the training arm's reset noise (rad; None: the task file's training_noise_rad, else its
    # noise_rad); evaluation always keeps the task's noise_rad
    training_noise_rad: float | None = Field(None, ge=0, le=0.5)
    # what the policy's observation normaliser is fitted to (learning.normaliser; None: the
    # config's default)
    obs_normalizer: ObsNormalizer | None = None
    learning_order: Literal["interleaved", "in_order"] | None = None
    collection_batch: int | None = Field(None, gt=0)
    # the trust region (mean KL per policy step) of MB-MPO and ME-TRPO (None: the task file's
    # mbmpo_max_kl for MB-MPO, else the improver's default, MB-MPO 0.03, ME-TRPO 0.01)
    max_kl: float | None = Field(None, gt=0, le=1)
    # async: weigh each transition in the model's loss by 1 / (|dp|^2 + m0^2), dp the object
    # points' motion over the step, m0 this (m; DynamicsConfig.motion_weight_scale_m; None:
    # every transition weighs the same)
    model_motion_scale: float | None = Field(None, gt=0, le=1)
    # async: the share of imagination's start states drawn from the states the arm visited
    # after an episode's first step (AsyncConfig.visited_start_fraction; None: 0)
    visited_starts: float | None = Field(None, ge=0, lt=1)
    # where the dynamics model gets the object points: "learned" with the joints, or "joints",
    # the forward kinematics of its predicted angles (DynamicsConfig.points_from_joints; None:
    # the task file's model_points)
    model_points: Literal["learned", "joints"] | None = None
    # async, interleaved: at most this many policy steps per trajectory the latest model was
    # trained on (AsyncConfig.policy_steps_per_trajectory; None: as many as the CPU allows)
    policy_steps_per_trajectory: float | None = Field(None, gt=0)
    iterations: int | None = Field(None, gt=0)  # sequential: at most this many rounds
    rollouts: int | None = Field(None, gt=0)  # sequential, gym: N rollouts per round
    epochs: int | None = Field(None, gt=0)  # E: model epochs per fit (async: in_order only)
    policy_steps: int | None = Field(None, gt=0)  # G: policy steps per fit
    seed: int = Field(0, ge=0, le=2**32 - 1)  # numpy's and torch's seeds are 32-bit
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    runs_dir: str | None = None  # where the run folder goes (None: the project's runs/)
    tensorboard: bool = True  # TensorBoard scalars beside the metrics CSVs
    env_steps: int | None = Field(None, gt=0)  # gym: the collection budget
    reward: str | None = None  # gym: MODULE:FUNCTION (None: the env's built-in one)
    out: str | None = None  # gym: folder for policy.pt and history.json (None: nothing saved)
    source: str | None = None  # replay, video: the run folder whose policy or video to use
    resume: str | None = None  # async: continue this run folder (its saved config)

    @model_validator(mode="after")
    def _fits_its_mode(self) -> RunRequest:
        problems = list(_problems(self))
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @classmethod
    def checked(cls, source: str = "run request", **fields) -> RunRequest:
        """RunRequest(**fields), or ConfigError naming `source` and every bad field."""
        return validate_model(cls, fields, source)


def _problems(request: RunRequest) -> Iterator[str]:
    """What is wrong with the combination of fields (each a sentence that says what to do)."""
    changed = {name for name in request.model_fields_set
               if getattr(request, name) != RunRequest.model_fields[name].default}
    allowed = RESUME_FIELDS if request.resume is not None else MODE_FIELDS[request.mode]
    for name in sorted(changed - allowed):
        if request.resume is not None:
            yield (f"{name} cannot change on resume: a resumed run keeps its saved config "
                   f"(only {', '.join(sorted(RESUME_FIELDS - {'mode', 'resume'}))} can)")
        else:
            takers = [mode for mode, fields in MODE_FIELDS.items() if name in fields]
            yield (f"{name} does not apply to a {request.mode} run (it is for "
                   f"{' and '.join(takers)} runs); leave it out")
    if request.resume is not None and request.mode != "async":
        yield "only asynchronous runs can be resumed (start a new run instead)"
    if request.address is not None and request.runtime != "ray":
        yield "address is for the ray runtime; add runtime ray (--runtime ray) or leave it out"
    if request.mode in ("replay", "video") and request.source is None:
        yield f"a {request.mode} needs source: the run folder to take it from"
    if request.mode == "gym" and request.task == RunRequest.model_fields["task"].default:
        yield "a gym run needs task: a registered gymnasium env id such as Reacher-v5"
    if request.resume is None:
        yield from _backend_problems(request)


def _backend_problems(request: RunRequest) -> Iterator[str]:
    if request.mode == "sequential" and request.backend != "mujoco":
        yield "sequential runs use the MuJoCo backend only (use mode async for the CAN arm)"
    if request.backend == "can":
        if request.calibration is None:
            yield ("backend can needs a calibration: a name in calibration/ ('sim' for the "
                   "simulated drives) or a path")
        if request.pacing == "fast":
            yield "the CAN arm runs in real time: pacing fast is MuJoCo's; leave pacing out"
        if request.time_scale != 1.0:
            yield (f"the CAN arm runs in real time: time_scale {request.time_scale:g} is "
                   f"MuJoCo's; leave it at 1")
        if request.reset == "teleport":
            yield "the CAN arm cannot teleport: its resets are physical moves; leave reset out"
    elif request.calibration is not None:
        yield (f"calibration {request.calibration!r} is for the CAN backend; add backend can "
               f"or leave it out")


# -- the runs ------------------------------------------------------------------------------------
class Run(ABC):
    """What the CLI and the panel drive, whatever the mode. run() blocks in the caller's
    thread; request_stop, estop and reset_estop may come from any other thread."""

    kind: str  # the mode: async, sequential, gym, replay, video
    run_dir: Path | None  # its folder (replay, video: the past run's; gym: out, or None)

    @property
    @abstractmethod
    def progress(self):
        """The run's Progress (robot_app.learning.runtime.Progress): state, reason, arms, ..."""

    @abstractmethod
    def run(self, on_record: OnRecord | None = None):
        """Run to the end; on_record(stream, record, progress) sees every record; returns the
        final progress."""

    @abstractmethod
    def request_stop(self, reason: str = "operator") -> None:
        """End cleanly soon (state "stopped", this reason)."""

    @abstractmethod
    def estop(self, reason: str = "operator") -> None:
        """Latch every arm of the run at zero torque within one control period, until
        reset_estop()."""

    @abstractmethod
    def reset_estop(self) -> None:
        """The operator's explicit reset of a latched e-stop."""


class RuntimeRun(Run):
    """An async (LocalRuntime, RayRuntime) or sequential (SequentialRun) run: the runtime's
    supervisor, as it is."""

    def __init__(self, runtime, kind: str, runtime_name: str) -> None:
        self.runtime, self.kind, self.runtime_name = runtime, kind, runtime_name

    progress = property(lambda self: self.runtime.progress)
    run_dir = property(lambda self: self.runtime.run_dir)
    config = property(lambda self: self.runtime.config)  # AsyncConfig or SequentialConfig
    task = property(lambda self: self.runtime.task)  # the loaded Task
    resume = property(lambda self: self.runtime.resume)
    initial_counts = property(lambda self: self.runtime.initial_counts)  # DataCounts (resume)

    def run(self, on_record: OnRecord | None = None):
        return self.runtime.run(on_record=on_record)

    def request_stop(self, reason: str = "operator") -> None:
        self.runtime.request_stop(reason)

    def estop(self, reason: str = "operator") -> None:
        self.runtime.estop(reason)

    def reset_estop(self) -> None:
        self.runtime.reset_estop()


# -- make_run ------------------------------------------------------------------------------------
def make_run(request: RunRequest) -> Run:
    """The run `request` asks for, built and not started (call its run()).

    Checks everything it can before it writes: the task, the calibration, the config the mode
    builds from the request, the runs folder, the source folder. Raises ConfigError (or
    RunError, for a run folder that cannot be used) with what to change; a refused request
    leaves no folder, and a run whose runtime fails to build has its new folder removed.
    """
    if request.resume is not None:
        return _resume(request)
    if request.mode in ("async", "sequential"):
        return _learning_run(request)
    from robot_app.learning import launch_runs

    return {"gym": launch_runs.gym_run, "replay": launch_runs.replay_run,
            "video": launch_runs.video_run}[request.mode](request)


def _learning_run(request: RunRequest) -> RuntimeRun:
    from robot_app.tasks import load_task

    task = load_task(request.task)
    # A task from tasks/ is saved by name (the run folder stays valid in another checkout).
    named = "/" not in request.task and not request.task.endswith(".toml")
    task_ref = task.name if named else str(Path(request.task).resolve())
    if request.mode == "async":
        config = _async_config(request, task_ref)
        if config.backend == "can":
            from robot_app.calibration import load_calibration

            load_calibration(config.calibration)  # ConfigError now, not in a data worker later
    else:
        config = _sequential_config(request, task_ref)
    runs_dir = usable_runs_dir(request.runs_dir)
    with _new_folder(runs_dir, task.name, request.mode) as run_dir:
        save_task_copy(run_dir, task)
        if request.mode == "async":
            write_run_config(run_dir, "async", config, runtime=request.runtime)
        else:
            write_run_config(run_dir, "sequential", config)
        runtime = _runtime(request.mode, config, run_dir, request.runtime, request.address,
                           resume=False, tensorboard=request.tensorboard)
    return RuntimeRun(runtime, request.mode, request.runtime if request.mode == "async"
                      else "sequential")


def _async_config(request: RunRequest, task_ref: str):
    from robot_app.learning.workers import AsyncConfig

    values = {"task": task_ref, "algo": request.algo, "backend": request.backend,
              "calibration": request.calibration, "time_scale": request.time_scale,
              "seed": request.seed, "device": request.device,
              "stop_on_success": request.stop_on_success, "reset": request.reset,
              "confirm_pass": request.confirm_pass}
    optional = {"pacing": request.pacing, "total_trajectories": request.trajectories,
                "robot_time_budget_s": request.budget_s, "data_workers": request.data_workers,
                "learning_order": request.learning_order,
                "collection_batch": request.collection_batch,
                "deploy_average_steps": request.deploy_average,
                "restart_drop": request.restart_from_best,
                "visited_start_fraction": request.visited_starts,
                "policy_steps_per_trajectory": request.policy_steps_per_trajectory,
                "model_max_epochs": request.epochs, "policy_steps_per_model": request.policy_steps}
    values.update({k: v for k, v in optional.items() if v is not None})
    from_task = _from_the_task(request, task_ref)
    dynamics = {"motion_weight_scale_m": request.model_motion_scale,
                "points_from_joints": from_task.pop("points_from_joints") or None}
    if any(v is not None for v in dynamics.values()):
        values["dynamics"] = {k: v for k, v in dynamics.items() if v is not None}
    values.update(from_task)
    return validate_model(AsyncConfig, values, "run request")


def _sequential_config(request: RunRequest, task_ref: str):
    from robot_app.learning.sequential import SequentialConfig

    values = {"task": task_ref, "algo": request.algo, "pacing": request.pacing or "fast",
              "time_scale": request.time_scale, "seed": request.seed, "device": request.device,
              "stop_on_success": request.stop_on_success, "reset": request.reset,
              "confirm_pass": request.confirm_pass}
    optional = {"iterations": request.iterations, "rollouts_per_iteration": request.rollouts,
                "max_epochs": request.epochs, "policy_steps": request.policy_steps,
                "robot_time_budget_s": request.budget_s}
    values.update({k: v for k, v in optional.items() if v is not None})
    from_task = _from_the_task(request, task_ref)
    values["model_points_from_joints"] = from_task.pop("points_from_joints")
    values.update(from_task)
    return validate_model(SequentialConfig, values, "run request")


def _from_the_task(request: RunRequest, task_ref: str) -> dict:
    """What the task file sets unless the request overrides it: the criterion (success_rate:
    --pass-rate, else the task's pass_rate, 0.9 unless it asks for more; pass_margin:
    --pass-margin, else the task's, absent: the config's default, 0.2; eval_episodes, the
    first set's size: --eval-episodes, else the task's, absent: 20; confirm_episodes:
    --confirm-episodes, else the task's, absent: as many as the first set), for MB-MPO the
    trust region (policy_max_kl: --max-kl, else the task's mbmpo_max_kl; absent: the improver's
    default), where the model's points come from (points_from_joints: --model-points,
    else the task's model_points; the caller puts it where its config keeps it), the
    training arm's reset noise (training_noise_rad: --training-noise-rad, else the task's
    initial.training_noise) and the policy's normaliser (obs_normalizer: --obs-normalizer,
    else the task's; absent: the config's default), resolved here so the run's config.json
    records it."""
    from robot_app.learning.improvers import trust_region
    from robot_app.tasks import load_task

    task = load_task(task_ref)
    values = {"success_rate": (request.pass_rate if request.pass_rate is not None
                               else task.pass_rate)}
    margin = request.pass_margin if request.pass_margin is not None else task.pass_margin
    if margin is not None:
        values["pass_margin"] = margin
    first = request.eval_episodes if request.eval_episodes is not None else task.eval_episodes
    if first is not None:
        values["eval_episodes"] = first
    confirm = (request.confirm_episodes if request.confirm_episodes is not None
               else task.confirm_episodes)
    if confirm is not None:
        values["confirm_episodes"] = confirm
    max_kl = trust_region(request.algo, task, request.max_kl)
    if max_kl is not None:
        values["policy_max_kl"] = max_kl
    values["points_from_joints"] = (request.model_points or task.model_points) == "joints"
    values["training_noise_rad"] = (request.training_noise_rad
                                    if request.training_noise_rad is not None
                                    else task.initial.training_noise)
    normaliser = request.obs_normalizer or task.obs_normalizer
    if normaliser is not None:
        values["obs_normalizer"] = normaliser
    return values


def _runtime(mode: str, config, run_dir: Path, runtime: str, address: str | None, *,
             resume: bool, tensorboard: bool):
    if mode == "sequential":
        from robot_app.learning.runtime.sequential_run import SequentialRun

        return SequentialRun(config, run_dir, tensorboard=tensorboard)
    if runtime == "ray":
        from robot_app.learning.runtime.ray_runtime import RayRuntime

        return RayRuntime(config, run_dir, resume=resume, tensorboard=tensorboard,
                          address=address)
    from robot_app.learning.runtime import LocalRuntime

    return LocalRuntime(config, run_dir, resume=resume, tensorboard=tensorboard)


def _resume(request: RunRequest) -> RuntimeRun:
    """The async run in request.resume, with the new budgets of the request saved in its
    config.json once its runtime is built (so a refused resume changes nothing)."""
    from robot_app.learning.workers import AsyncConfig
    from robot_app.runs import RunError

    run_dir = Path(request.resume)
    saved, _ = read_run(run_dir)
    if saved.get("mode") != "async":
        raise RunError(f"{run_dir} is a {saved.get('mode')!r} run; only asynchronous runs can be "
                       f"resumed (start a new sequential run instead)")
    source = str(run_dir / "config.json")
    config = validate_model(AsyncConfig, saved.get("config"), source)
    updates = {"total_trajectories": request.trajectories,
               "robot_time_budget_s": request.budget_s}
    updates = {k: v for k, v in updates.items() if v is not None}
    if request.budget_s is not None and request.trajectories is None:
        # A new budget extends the run: a trajectory cap saved with it (older runs had one by
        # default) would end the resume at once, so the budget alone is the limit now.
        updates["total_trajectories"] = None
    if updates:
        config = validate_model(AsyncConfig, {**config.model_dump(), **updates}, "resume request")
    saved_runtime = saved.get("runtime", "local")
    runtime_name = request.runtime if "runtime" in request.model_fields_set else saved_runtime
    runtime = _runtime("async", config, run_dir, runtime_name, request.address, resume=True,
                       tensorboard=request.tensorboard)
    if updates:
        extra = {k: v for k, v in saved.items() if k not in ("mode", "config")}
        write_run_config(run_dir, "async", config, **{"runtime": saved_runtime, **extra})
    return RuntimeRun(runtime, "async", runtime_name)


def usable_runs_dir(text: str | None) -> Path:
    """The folder for run folders (created when the first run is), or ConfigError when it
    cannot be one: a file, under a file, or not writable."""
    from robot_app.paths import project_root

    path = Path(text) if text else project_root() / "runs"
    if path.exists() and not path.is_dir():
        raise ConfigError(f"runs_dir {path} is a file, not a folder: give a folder for the run "
                          f"folders (it is created if missing)")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"runs_dir {path} cannot be made: {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"runs_dir {path}: {existing} is not writable; give a folder you can "
                          f"write to")
    return path


@contextlib.contextmanager
def _new_folder(runs_dir: Path, task: str, mode: str) -> Iterator[Path]:
    """A new run folder; removed again if the body raises (a runtime that would not build)."""
    run_dir = new_run_dir(runs_dir, task, mode)
    try:
        yield run_dir
    except BaseException:
        shutil.rmtree(run_dir, ignore_errors=True)
        raise
