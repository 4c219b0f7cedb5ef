"""The runs of robot_app.learning.launch that live in the caller's thread: gym, replay, video.

    run = make_run(RunRequest(mode="replay", source="runs/20250101-120000-reach-async"))
    run.run(on_record=show)        # "arm" records every control tick; blocks for one episode
    run = make_run(RunRequest(mode="video", source="runs/20250101-120000-reach-async"))
    run.run(on_record=show)        # "frame" records ({"index", "frames", "image"}) at 10/s

Each has a stop event (request_stop, from any thread: the run ends at its next control tick,
frame or iteration) and a Progress of its own, like the runtimes'. Build them with make_run,
which checks the request first (the builders here are its last step).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from robot_app.config import validate_model
from robot_app.control.operator import EventArmSignals
from robot_app.errors import ConfigError, RobotAppError
from robot_app.learning.launch import OnRecord, Run, RunRequest

VIDEO_FPS = 10.0  # frames per wall second: one control period of reach per frame
# Offscreen MuJoCo renderers, one at a time in this process: two clients asking for the same
# missing video would otherwise render it twice into one file.
_RECORDING = threading.Lock()


class OwnRun(Run):
    """A stop event and a Progress (robot_app.learning.runtime.Progress) of its own."""

    def __init__(self, run_dir: Path | None) -> None:
        from robot_app.learning.runtime import Progress

        self.run_dir = run_dir
        self._progress = Progress()
        self._stopping = threading.Event()
        self._stop_reason = ""

    @property
    def progress(self):
        return self._progress

    def request_stop(self, reason: str = "operator") -> None:
        if not self._stopping.is_set():
            self._stop_reason = reason
            self._stopping.set()

    def estop(self, reason: str = "operator") -> None:
        """No arm to latch: the run stops (ReplayRun, which has one, latches it instead)."""
        self.progress.estop_requested = reason
        self.request_stop(f"E-STOP ({reason})")

    def reset_estop(self) -> None:
        self.progress.estop_requested = ""

    def _guarded(self, body: Callable[[], tuple[str, str]]):
        """Run body, which returns the final (state, reason); a raise ends the run "crashed"
        (and is re-raised). Returns the final progress."""
        p = self.progress
        p.state = "running"
        try:
            p.state, p.reason = body()
        except BaseException as exc:
            what = str(exc) if isinstance(exc, RobotAppError) else f"{type(exc).__name__}: {exc}"
            p.state, p.reason, p.error = "crashed", f"crashed: {what}".splitlines()[0], what
            raise
        finally:
            p.ended = time.time()
        return p


def check_source(text: str | None, *, needs: str = "") -> Path:
    """request.source as a run folder (one with config.json) holding `needs` (a path inside
    it, checked first), or ConfigError saying why not."""
    folder = Path(text or "")
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder; give a run folder such as "
                          f"runs/<time>-reach-async")
    if needs and not (folder / needs).exists():
        raise ConfigError(f"{folder.name} has no policy checkpoint yet (pick a run that trained "
                          f"past its first policy step)")
    if not (folder / "config.json").exists():
        raise ConfigError(f"{folder} is not a run folder (it has no config.json)")
    return folder


# -- gym ---------------------------------------------------------------------------------------
class _Stopped(BaseException):
    """Raised from the learner's iteration callback to end it (after it saved that iteration)."""


class GymRun(OwnRun):
    """gym_learner.learn on a gymnasium env; one "gym" record per iteration. A stop ends it
    after the iteration in progress (whose policy is saved in `out` first)."""

    kind = "gym"

    def __init__(self, env_id: str, reward_fn, config, out: Path | None) -> None:
        super().__init__(out)
        self.env_id, self.reward_fn, self.config = env_id, reward_fn, config
        self.history: list = []

    def run(self, on_record: OnRecord | None = None):
        from robot_app.learning.gym_learner import learn

        p = self.progress

        def on_iteration(it) -> None:
            record = dataclasses.asdict(it)
            p.env_steps, p.last_return, p.policy_version = (it.env_steps, it.train_return,
                                                            it.iteration + 1)
            self.history.append(it)
            if on_record is not None:
                on_record("gym", record, p)
            if self._stopping.is_set():
                raise _Stopped

        def body() -> tuple[str, str]:
            try:
                learn(self.env_id, self.reward_fn, self.config, out=self.run_dir,
                      on_iteration=on_iteration)
            except _Stopped:
                return "stopped", self._stop_reason
            except KeyboardInterrupt:
                return "stopped", "interrupted (Ctrl-C)"
            return "completed", f"env-step budget {self.config.env_steps} reached"

        return self._guarded(body)


def gym_run(request: RunRequest) -> GymRun:
    from robot_app.learning.gym_learner import (GymConfig, GymEnvError, check_env_id,
                                                resolve_reward_fn)

    try:
        env_id = check_env_id(request.task)
        reward_fn = resolve_reward_fn(env_id, request.reward)
    except GymEnvError as exc:
        raise ConfigError(str(exc)) from exc
    values = {"algo": request.algo, "seed": request.seed}  # the ensemble's seed follows it
    optional = {"env_steps": request.env_steps, "rollouts_per_iteration": request.rollouts,
                "max_epochs": request.epochs, "policy_steps": request.policy_steps,
                "eval_episodes": request.eval_episodes}
    values.update({k: v for k, v in optional.items() if v is not None})
    config = validate_model(GymConfig, values, "run request")
    out = Path(request.out) if request.out is not None else None
    if out is not None and out.exists() and not out.is_dir():
        raise ConfigError(f"out {out} is a file; give a folder for policy.pt and history.json")
    return GymRun(env_id, reward_fn, config, out)


# -- replay ------------------------------------------------------------------------------------
class ReplayRun(OwnRun):
    """A past run's deterministic policy for one episode on a simulated arm (MuJoCo), through
    the control loop and the safety layer, publishing "arm" records (also progress.arms[0])
    every tick. An e-stop latches at the next tick (zero torque) and ends the episode; the arm
    is released when the run ends. result: {"final_distance_m", "success"} of a whole episode.
    """

    kind = "replay"

    def __init__(self, source: Path, policy, task, *, pacing: str, time_scale: float,
                 seed: int) -> None:
        super().__init__(source)
        self.policy, self.task = policy, task
        self.pacing, self.time_scale, self.seed = pacing, time_scale, seed
        self._signals = EventArmSignals()
        self.result: dict = {}

    def estop(self, reason: str = "operator") -> None:
        self.progress.estop_requested = reason
        self._signals.reset.clear()
        self._signals.estop.set()

    def reset_estop(self) -> None:
        self.progress.estop_requested = ""
        self._signals.estop.clear()
        self._signals.reset.set()

    def run(self, on_record: OnRecord | None = None):
        p = self.progress

        def emit(stream: str, record: dict) -> None:
            if stream == "arm":
                with p._lock:
                    p.arms[0] = record
            if on_record is not None:
                on_record(stream, record, p)

        return self._guarded(lambda: self._episode(emit))

    def _episode(self, emit) -> tuple[str, str]:
        from robot_app.control.operator import ArmWatch
        from robot_app.env import make_arm
        from robot_app.kinematics import target_points
        from robot_app.learning.steps import collect_episode

        stop = self._stopping.is_set
        with make_arm("mujoco", self.task, pacing=self.pacing, time_scale=self.time_scale) as env:
            watch = ArmWatch(env.loop, target_points(self.task), emit=emit, arm=self._signals)

            def act(obs):
                watch.tick()  # every tick: the operator's e-stop, the arm's state
                return self.policy.act(obs, deterministic=True)

            episode = None
            if not watch.hold_while_estopped(stop):
                episode = collect_episode(env, act, self.seed, should_stop=stop)
            if episode is None:
                return "stopped", self._stop_reason or "operator"
            watch.tick()  # the last state (latched at zero torque after an e-stop)
            if env.safety.estopped:
                return "stopped", "E-STOP"
            self.result = {"final_distance_m": episode.final_distance_m,
                           "success": episode.success}
            self.progress.last_final_distance_m = episode.final_distance_m
            self.progress.last_return = episode.episode_return
            return "completed", "episode done"


def replay_run(request: RunRequest) -> ReplayRun:
    from robot_app.evaluation import load_policy
    from robot_app.runs import run_task

    folder = check_source(request.source, needs="checkpoints/policy.pt")
    policy, info = load_policy(folder)  # RunError when the checkpoint is unreadable
    return ReplayRun(folder, policy, run_task(folder, info["task"]),
                     pacing=request.pacing or "realtime", time_scale=request.time_scale,
                     seed=request.seed)


# -- video -------------------------------------------------------------------------------------
class VideoRun(OwnRun):
    """A past run's evaluation video (RUN/eval/episode.gif, recorded first if missing, one
    deterministic episode rendered offscreen), played as "frame" records at VIDEO_FPS."""

    kind = "video"

    def __init__(self, source: Path) -> None:
        from robot_app.evaluation.video import VIDEO_NAME

        super().__init__(source)
        self.path = source / "eval" / VIDEO_NAME

    def frames(self) -> list[np.ndarray]:
        """The video's frames, (height, width, 3) uint8 RGB each; records it first if missing."""
        from PIL import Image, ImageSequence

        with _RECORDING:
            if not self.path.exists():
                from robot_app.evaluation import record_episode_video

                record_episode_video(self.run_dir, None, self.path)
        with Image.open(self.path) as gif:
            return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(gif)]

    def run(self, on_record: OnRecord | None = None):
        def body() -> tuple[str, str]:
            frames = self.frames()
            for index, image in enumerate(frames):
                if self._stopping.is_set():
                    break
                if on_record is not None:
                    on_record("frame", {"index": index, "frames": len(frames), "image": image},
                              self.progress)
                if self._stopping.wait(1.0 / VIDEO_FPS):
                    break
            if self._stopping.is_set():
                return "stopped", self._stop_reason
            return "completed", "video played"

        return self._guarded(body)


def video_run(request: RunRequest) -> VideoRun:
    folder = check_source(request.source)
    run = VideoRun(folder)
    if not run.path.exists() and not (folder / "checkpoints" / "policy.pt").exists():
        raise ConfigError(f"{folder.name} has no evaluation video and no policy checkpoint to "
                          f"record one from (pick a run that trained past its first policy step)")
    return run
