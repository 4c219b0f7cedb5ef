"""The panel's session: one run at a time, one controlling client, every operator action logged.

The panel's callbacks only call these methods, which post requests to the run object (an
asynchronous Runtime or a SequentialRun, running in a thread of this process) and return at
once. Nothing here touches a backend: the arms live in the run's data workers, which act on the
posted e-stop at their next control tick.

    session = PanelSession(runs_dir)
    session.take_control(client_id)
    session.start(client_id, StartRequest(task="reach", budget_s=60))
    session.estop(client_id)          # any client, any time; latches until reset
    session.reset(client_id)          # the controlling client only
    session.snapshot()                # what every client renders
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from robot_app.errors import RobotAppError
from robot_app.runs import list_runs, new_run_dir, write_json


class PanelError(RobotAppError):
    """An operator request that cannot be done now (no control, a run already going, ...)."""


@dataclass(frozen=True)
class StartRequest:
    task: str = "reach"
    backend: Literal["mujoco", "can"] = "mujoco"
    calibration: str | None = None
    mode: Literal["async", "sequential"] = "async"
    algo: Literal["mbmpo", "metrpo", "meppo"] = "mbmpo"
    budget_s: float = 300.0  # training robot time (s)
    time_scale: float = 1.0  # 1: real time
    eval_episodes: int = 5


class _SessionArmSignals:
    """ArmSignals of a replay's arm, read from the session's latched e-stop."""

    def __init__(self, session: PanelSession) -> None:
        self.session = session

    def estop_requested(self) -> bool:
        return bool(self.session.estop_latched)

    def reset_requested(self) -> bool:
        return self.session._reset_pending

    def reset_done(self) -> None:
        self.session._reset_pending = False


class PanelSession:
    """Owns the current run, who holds control, and the operator log."""

    def __init__(self, runs_dir: str | Path, log_path: str | Path | None = None) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = Path(log_path) if log_path else self.runs_dir / "operator.log"
        self._lock = threading.RLock()
        self.controller: int | None = None  # the client id holding control
        self.run = None  # the Runtime or SequentialRun of the current (or last) run
        self.run_dir: Path | None = None
        self.run_error = ""
        self._thread: threading.Thread | None = None
        self.estop_latched = ""  # the reason, while the panel's e-stop is latched
        self.log: list[dict] = []
        self._replay: threading.Thread | None = None
        self._replay_stop = threading.Event()
        self._reset_pending = False
        self.replay_arm: dict | None = None
        self.replay_task: str | None = None
        self._signals = _SessionArmSignals(self)

    # -- control --------------------------------------------------------------------------------
    def take_control(self, client: int) -> None:
        with self._lock:
            previous = self.controller
            self.controller = client
            self._record(client, "take control", f"from client {previous}" if previous else "")

    def release_control(self, client: int) -> None:
        with self._lock:
            if self.controller == client:
                self.controller = None
                self._record(client, "release control")

    def has_control(self, client: int) -> bool:
        return self.controller == client

    def _require_control(self, client: int, action: str) -> None:
        if self.controller != client:
            holder = "nobody" if self.controller is None else f"client {self.controller}"
            self._record(client, f"{action} refused", f"control is held by {holder}")
            raise PanelError(f"{action}: take control first ({holder} holds it)")

    # -- runs -----------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def replaying(self) -> bool:
        return self._replay is not None and self._replay.is_alive()

    def start(self, client: int, request: StartRequest) -> Path:
        with self._lock:
            self._require_control(client, "start")
            if self.running:
                raise PanelError("start: a run is going; stop it first")
            if self.replaying:
                raise PanelError("start: a replay is going on the arm; stop it first")
            run, run_dir = self._make_run(request)
            self.replay_arm = None  # the run's arms are shown from now on
            if self.estop_latched:  # a latched e-stop holds the new run's arm too
                run.estop(self.estop_latched)
            self.run, self.run_dir, self.run_error = run, run_dir, ""
            self._thread = threading.Thread(target=self._run_body, name="robot_app-panel-run",
                                            daemon=True)
            self._thread.start()
            self._record(client, "start", f"{request.mode} {request.algo} on {request.task} "
                                          f"({request.backend}), budget {request.budget_s:g} s "
                                          f"-> {run_dir.name}")
            return run_dir

    def _make_run(self, request: StartRequest):
        from robot_app.config import validate_model
        from robot_app.tasks import load_task

        task = load_task(request.task)
        if request.mode == "sequential":
            from robot_app.learning.runtime.sequential_run import SequentialRun
            from robot_app.learning.sequential import SequentialConfig

            if request.backend != "mujoco":
                raise PanelError("start: the sequential mode runs on the MuJoCo backend only")
            config = validate_model(SequentialConfig, {
                "task": task.name, "algo": request.algo, "iterations": 1000,
                "robot_time_budget_s": request.budget_s, "pacing": "realtime",
                "time_scale": request.time_scale, "eval_episodes": request.eval_episodes},
                "panel start")
            run_dir = new_run_dir(self.runs_dir, task.name, "sequential")
            write_json(run_dir / "config.json", {"mode": "sequential",
                                                 "config": config.model_dump()})
            return SequentialRun(config, run_dir, tensorboard=False), run_dir
        from robot_app.learning.runtime import LocalRuntime
        from robot_app.learning.workers import AsyncConfig

        config = validate_model(AsyncConfig, {
            "task": task.name, "algo": request.algo, "backend": request.backend,
            "calibration": request.calibration, "total_trajectories": 100_000,
            "robot_time_budget_s": request.budget_s, "time_scale": request.time_scale,
            "eval_episodes": request.eval_episodes}, "panel start")
        run_dir = new_run_dir(self.runs_dir, task.name, "async")
        write_json(run_dir / "config.json", {"mode": "async", "runtime": "local",
                                             "config": config.model_dump(mode="json")})
        return LocalRuntime(config, run_dir, tensorboard=False), run_dir

    def _run_body(self) -> None:
        try:
            self.run.run()
        except Exception as exc:  # noqa: BLE001 - shown to the operator, the run saved itself
            self.run_error = f"{type(exc).__name__}: {exc}"
            self._record(None, "run failed", self.run_error.splitlines()[0])

    def stop(self, client: int) -> None:
        with self._lock:
            self._require_control(client, "stop")
            if self.running:
                self.run.request_stop("operator")
            self._replay_stop.set()  # a replay ends too (the arm holds zero torque)
            self._record(client, "stop")

    # -- e-stop ---------------------------------------------------------------------------------
    def estop(self, client: int | None) -> None:
        """From any client, with or without control: latch at once, until an explicit reset."""
        self.estop_latched = f"E-STOP from client {client}"
        run = self.run
        if run is not None and self.running:
            run.estop(self.estop_latched)
        self._record(client, "E-STOP")

    def reset(self, client: int) -> None:
        with self._lock:
            self._require_control(client, "reset")
            self.estop_latched = ""
            self._reset_pending = True  # for a replay's arm
            if self.run is not None and self.running:
                self.run.reset_estop()
            self._record(client, "reset e-stop")

    # -- past runs: replay a policy on the simulated arm, its evaluation video -----------------------
    def replay(self, client: int, run_name: str) -> None:
        """Run the run's deterministic policy for one episode on a simulated arm in real time,
        through the control loop and the safety layer (E-STOP applies), shown in 3D."""
        with self._lock:
            self._require_control(client, "replay")
            if self.running or self.replaying:
                raise PanelError("replay: the arm is busy (a run or a replay is going)")
            run_dir = self._run_folder(run_name, "replay")
            if not (run_dir / "checkpoints" / "policy.pt").exists():
                raise PanelError(f"replay: {run_name} has no policy checkpoint yet (pick a run "
                                 f"that trained past its first policy step)")
            self._replay_stop.clear()
            self._reset_pending = False  # only a reset pressed during this replay counts
            self._replay = threading.Thread(target=self._replay_body, args=(run_dir,),
                                            daemon=True, name="robot_app-panel-replay")
            self._replay.start()
            self._record(client, "replay policy", run_name)

    def _run_folder(self, run_name: str, action: str) -> Path:
        """runs_dir/run_name, only for a folder directly in runs_dir (the names the client's
        list offers): a client cannot point the panel at another path."""
        folder = self.runs_dir / run_name
        if Path(run_name).name != run_name or run_name in ("", ".", "..") or not folder.is_dir():
            raise PanelError(f"{action}: {run_name!r} is not a run folder in {self.runs_dir} "
                             f"(refresh the list and pick one)")
        return folder

    def _replay_body(self, run_dir: Path) -> None:
        from robot_app.control.operator import ArmWatch
        from robot_app.env import PR2Env
        from robot_app.evaluation import load_policy
        from robot_app.learning.sequential import collect_rollout

        try:
            policy, info = load_policy(run_dir)
            self.replay_task = info["task"]
            env = PR2Env(info["task"], pacing="realtime")
            try:
                watch = ArmWatch(env, self._signals, self._on_replay_record)

                def act(obs):
                    watch.tick()
                    return policy.act(obs, deterministic=True)

                if not watch.hold_while_estopped(self._replay_stop.is_set):
                    episode = collect_rollout(env, act, seed=0, should_stop=self._replay_stop.is_set)
                    if episode is not None and env.safety.estopped:
                        watch.tick()
                        self._record(None, "replay ended by E-STOP", "torque held at zero")
                    elif episode is not None:
                        watch.tick()
                        self._record(None, "replay done", f"final distance "
                                     f"{episode['final_distance']:.4f} m, "
                                     f"{'success' if episode['success'] else 'miss'}")
            finally:
                env.close()
        except Exception as exc:  # noqa: BLE001 - shown to the operator in the log
            what = str(exc) if isinstance(exc, RobotAppError) else f"{type(exc).__name__}: {exc}"
            self._record(None, "replay failed", what.splitlines()[0])

    def _on_replay_record(self, stream: str, record: dict) -> None:
        if stream == "arm":
            self.replay_arm = {**record, "wall_time": time.time()}

    def video_frames(self, run_name: str):
        """The frames of RUN/eval/episode.gif, recording it first if the run has none."""
        from PIL import Image, ImageSequence

        run_dir = self._run_folder(run_name, "video")
        path = run_dir / "eval" / "episode.gif"
        if not path.exists():
            from robot_app.evaluation import record_episode_video

            record_episode_video(run_dir, None, path)
        with Image.open(path) as gif:
            return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(gif)]

    # -- what clients render --------------------------------------------------------------------
    def snapshot(self) -> dict:
        run = self.run
        progress = run.progress.snapshot() if run is not None else {}
        arms = progress.get("arms", {})
        if not self.running and self.replay_arm is not None:
            arms = {0: self.replay_arm}
            arm_state = self.replay_arm["state"] if self.replaying else "inactive"
        elif not self.running:
            arm_state = "e-stop" if self.estop_latched else "disconnected"
        elif not arms:
            arm_state = "e-stop" if self.estop_latched else "inactive"
        else:
            arm_state = next(iter(arms.values()))["state"]
        return {"controller": self.controller, "running": self.running,
                "run_dir": str(self.run_dir) if self.run_dir else "", "run_error": self.run_error,
                "estop_latched": self.estop_latched, "arm_state": arm_state, "arms": arms,
                "progress": progress, "log": list(self.log[-12:])}

    def past_runs(self) -> list[dict]:
        return list_runs(self.runs_dir)

    def _record(self, client: int | None, action: str, detail: str = "") -> None:
        now = time.time()
        entry = {"time": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now)),
                 "t": now, "client": client, "action": action, "detail": detail}
        self.log.append(entry)
        with self.log_path.open("a") as handle:
            handle.write(f"{entry['time']} client={client} {action}"
                         f"{': ' + detail if detail else ''}\n")
