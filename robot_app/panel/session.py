"""The panel's session: one run at a time, one controlling client, every operator action logged.

The panel's callbacks (viser's thread pool) only call these methods, which check the request,
post it and return at once. Every run is built by robot_app.learning.launch.make_run, as the
CLI builds it, and runs on a thread of its own: a learning run (async or sequential), a replay
of a past run's policy on the simulated arm, and a video per client. Nothing here touches a
backend: the arms live in the runs, which act on a posted e-stop at their next control tick.

    session = PanelSession(runs_dir)
    session.take_control(client_id)
    session.start(client_id, StartRequest(task="reach", budget_s=60))
    session.estop(client_id)          # any client, any time; latches until reset
    session.reset(client_id)          # the controlling client only
    session.replay(client_id, "20250101-120000-reach-async")
    session.play_video(client_id, "20250101-120000-reach-async", show)   # show(frame) at 10/s
    session.snapshot()                # what every client renders
    session.close()                   # stop everything (the panel is closing)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from robot_app.errors import BadInput, RobotAppError
from robot_app.learning.algorithms import Algorithm
from robot_app.learning.launch import Run, RunRequest, make_run
from robot_app.runs import list_runs

CLOSE_TIMEOUT_S = 60.0  # close(): a learning run's workers finish their step and save


class PanelError(BadInput):
    """An operator request that cannot be done now (no control, a run already going, a busy
    port, ...): the request is refused and changes nothing (exit code 2 from the CLI)."""


@dataclass(frozen=True)
class StartRequest:
    """What the panel's Run folder offers. run_request() adds the panel's fixed choices: the
    arm in real time (the operator watches it), no trajectory or iteration cap (the robot-time
    budget ends the run), no TensorBoard files."""

    task: str = "reach"
    backend: Literal["mujoco", "can"] = "mujoco"
    calibration: str | None = None
    mode: Literal["async", "sequential"] = "async"
    algo: Algorithm = "mbmpo"  # a name of the improver registry
    budget_s: float = 300.0  # training robot time (s)
    time_scale: float = 1.0  # robot s per wall s; 1: real time
    eval_episodes: int = 5

    def run_request(self, runs_dir: str | Path) -> RunRequest:
        """The RunRequest of this start (ConfigError when the choices do not fit together)."""
        from robot_app.config import validate_model

        values = {"mode": self.mode, "task": self.task, "algo": self.algo,
                  "backend": self.backend, "budget_s": self.budget_s,
                  "time_scale": self.time_scale, "eval_episodes": self.eval_episodes,
                  "pacing": "realtime", "runs_dir": str(runs_dir), "tensorboard": False}
        if self.calibration is not None:
            values["calibration"] = self.calibration
        if self.mode == "sequential":
            values["iterations"] = 100_000
        else:
            values["trajectories"] = 100_000
        return validate_model(RunRequest, values, "panel start")


def _spawn(target: Callable[[], None], name: str) -> threading.Thread:
    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    return thread


class PanelSession:
    """Owns the current run, who holds control, and the operator log."""

    def __init__(self, runs_dir: str | Path, log_path: str | Path | None = None) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = Path(log_path) if log_path else self.runs_dir / "operator.log"
        self._lock = threading.RLock()
        self.controller: int | None = None  # the client id holding control
        self.run: Run | None = None  # the current (or last) learning run (make_run's)
        self.run_dir: Path | None = None
        self.run_error = ""
        self._thread: threading.Thread | None = None  # the learning run's
        self.estop_latched = ""  # the reason, while the panel's e-stop is latched
        self.log: list[dict] = []
        self.replay_run: Run | None = None  # the current (or last) replay
        self._replay: threading.Thread | None = None
        self.replay_arm: dict | None = None  # the replay's latest "arm" record
        self.replay_task: str | None = None
        self._videos: dict[int, tuple[Run, threading.Thread]] = {}  # client -> its video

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

    def start(self, client: int, request: StartRequest | RunRequest) -> Path:
        """Start a learning run (async or sequential) in runs_dir; returns its folder."""
        with self._lock:
            self._require_control(client, "start")
            if self.running:
                raise PanelError("start: a run is going; stop it first")
            if self.replaying:
                raise PanelError("start: a replay is going on the arm; stop it first")
            if isinstance(request, StartRequest):
                wanted = self._checked("start", lambda: request.run_request(self.runs_dir))
            else:  # the panel's folder, whatever the request says
                wanted = request.model_copy(update={"runs_dir": str(self.runs_dir)})
            if wanted.mode not in ("async", "sequential") or wanted.resume is not None:
                raise PanelError(f"start: the panel starts async and sequential runs, not "
                                 f"{'a resume' if wanted.resume else wanted.mode}")
            run = self._checked("start", lambda: make_run(wanted))
            self.replay_arm = None  # the run's arms are shown from now on
            if self.estop_latched:  # a latched e-stop holds the new run's arm too
                run.estop(self.estop_latched)
            self.run, self.run_dir, self.run_error = run, run.run_dir, ""
            self._thread = _spawn(lambda: self._run_body(run), "robot_app-panel-run")
            self._record(client, "start", f"{wanted.mode} {wanted.algo} on {wanted.task} "
                                          f"({wanted.backend}), budget "
                                          f"{run.config.robot_time_budget_s:g} s "
                                          f"-> {run.run_dir.name}")
            return run.run_dir

    def _checked(self, action: str, build: Callable[[], object]):
        """build(), with a refusal (bad input) turned into one line for the operator."""
        try:
            return build()
        except RobotAppError as exc:
            lines = str(exc).splitlines()  # a config error lists its problems as "  - field: ..."
            problems = [line.strip()[2:].removeprefix("<top level>: ") for line in lines[1:]
                        if line.strip().startswith("- ")]
            text = "; ".join(problems) if problems else " ".join(str(exc).split())
            raise PanelError(f"{action}: {text}") from exc

    def _run_body(self, run: Run) -> None:
        try:
            run.run()
        except Exception as exc:  # noqa: BLE001 - shown to the operator, the run saved itself
            self.run_error = f"{type(exc).__name__}: {exc}"
            self._record(None, "run failed", self.run_error.splitlines()[0])

    def stop(self, client: int) -> None:
        with self._lock:
            self._require_control(client, "stop")
            if self.running:
                self.run.request_stop("operator")
            if self.replaying:  # the replay ends too (the arm holds zero torque)
                self.replay_run.request_stop("operator")
            self._record(client, "stop")

    # -- e-stop ---------------------------------------------------------------------------------
    def estop(self, client: int | None) -> None:
        """From any client, with or without control: latch at once, until an explicit reset."""
        self.estop_latched = f"E-STOP from client {client}"
        for run, alive in ((self.run, self.running), (self.replay_run, self.replaying)):
            if run is not None and alive:
                run.estop(self.estop_latched)
        self._record(client, "E-STOP")

    def reset(self, client: int) -> None:
        with self._lock:
            self._require_control(client, "reset")
            self.estop_latched = ""
            for run, alive in ((self.run, self.running), (self.replay_run, self.replaying)):
                if run is not None and alive:
                    run.reset_estop()
            self._record(client, "reset e-stop")

    # -- past runs: replay a policy on the simulated arm, its evaluation video ------------------
    def replay(self, client: int, run_name: str) -> None:
        """Post a replay: the run's deterministic policy for one episode on a simulated arm in
        real time, through the control loop and the safety layer (E-STOP applies), shown in
        3D. Runs on its own thread; returns at once."""
        with self._lock:
            self._require_control(client, "replay")
            if self.running or self.replaying:
                raise PanelError("replay: the arm is busy (a run or a replay is going)")
            folder = self._run_folder(run_name, "replay")
            run = self._checked("replay", lambda: make_run(
                RunRequest(mode="replay", source=str(folder))))
            if self.estop_latched:  # a latched e-stop holds the replay's arm from the start
                run.estop(self.estop_latched)
            self.replay_run, self.replay_task, self.replay_arm = run, run.task.name, None
            self._replay = _spawn(lambda: self._replay_body(run), "robot_app-panel-replay")
            self._record(client, "replay policy", run_name)

    def _run_folder(self, run_name: str, action: str) -> Path:
        """runs_dir/run_name, only for a folder directly in runs_dir (the names the client's
        list offers): a client cannot point the panel at another path."""
        folder = self.runs_dir / run_name
        if Path(run_name).name != run_name or run_name in ("", ".", "..") or not folder.is_dir():
            raise PanelError(f"{action}: {run_name!r} is not a run folder in {self.runs_dir} "
                             f"(refresh the list and pick one)")
        return folder

    def _replay_body(self, run: Run) -> None:
        def on_record(stream: str, record: dict, progress) -> None:
            if stream == "arm":
                self.replay_arm = {**record, "wall_time": time.time()}

        try:
            progress = run.run(on_record=on_record)
        except Exception as exc:  # noqa: BLE001 - shown to the operator in the log
            what = str(exc) if isinstance(exc, RobotAppError) else f"{type(exc).__name__}: {exc}"
            self._record(None, "replay failed", what.splitlines()[0])
            return
        if progress.reason == "E-STOP":
            self._record(None, "replay ended by E-STOP", "torque held at zero")
        elif progress.state == "completed":
            self._record(None, "replay done", f"final distance "
                         f"{run.result['final_distance_m']:.4f} m, "
                         f"{'success' if run.result['success'] else 'miss'}")

    def video_frames(self, run_name: str) -> list[np.ndarray]:
        """The frames of RUN/eval/episode.gif, recording it first if the run has none. Blocks
        while it records: callbacks use play_video."""
        folder = self._run_folder(run_name, "video")
        return self._checked("video", lambda: make_run(
            RunRequest(mode="video", source=str(folder)))).frames()

    def play_video(self, client: int, run_name: str, show: Callable[[np.ndarray], None]) -> None:
        """Post: play the run's evaluation video (recorded first if it has none) to show(frame),
        (height, width, 3) uint8, at 10 frames/s, on this client's video thread. One video per
        client: a new one stops the one before. Returns at once."""
        folder = self._run_folder(run_name, "video")
        run = self._checked("video", lambda: make_run(RunRequest(mode="video",
                                                                 source=str(folder))))
        with self._lock:
            before = self._videos.get(client)
            if before is not None:
                before[0].request_stop("another video")

            def body() -> None:
                if before is not None:
                    before[1].join()  # its last frame shown: this one's are next
                try:
                    run.run(on_record=lambda stream, record, _p: show(record["image"])
                            if stream == "frame" else None)
                except Exception as exc:  # noqa: BLE001 - shown to the operator in the log
                    self._record(client, "video failed", str(exc).splitlines()[0])

            self._videos[client] = (run, _spawn(body, f"robot_app-panel-video-{client}"))
        self._record(client, "play video", run_name)

    def stop_video(self, client: int) -> None:
        """Stop this client's video (no-op when none plays)."""
        video = self._videos.get(client)
        if video is not None:
            video[0].request_stop("operator")

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Stop every run of the session and wait for them (the panel is closing)."""
        with self._lock:
            runs = [(self.run, self._thread), (self.replay_run, self._replay),
                    *self._videos.values()]
        for run, thread in runs:
            if run is not None and thread is not None and thread.is_alive():
                run.request_stop("panel closed")
        deadline = time.monotonic() + timeout_s
        for _, thread in runs:
            if thread is not None:
                thread.join(max(0.0, deadline - time.monotonic()))

    # -- what clients render --------------------------------------------------------------------
    def snapshot(self) -> dict:
        run = self.run
        progress = run.progress.snapshot() if run is not None else {}
        arms = progress.get("arms", {})
        if not self.running and self.replay_arm is not None:
            arms = {0: self.replay_arm}
            arm_state = (self.replay_arm["state"] if self.replaying else
                         "e-stop" if self.estop_latched else "inactive")
        elif not self.running:
            arm_state = "e-stop" if self.estop_latched else "disconnected"
        elif not arms:
            arm_state = "e-stop" if self.estop_latched else "inactive"
        else:
            arm_state = next(iter(arms.values()))["state"]
        return {"controller": self.controller, "running": self.running,
                "replaying": self.replaying,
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
