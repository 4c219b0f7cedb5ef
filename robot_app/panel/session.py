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
    session.reset(client_id, pressed_by="client 2")   # the controller, naming who pressed it
    session.replay(client_id, "20250101-120000-reach-async")
    session.play_video(client_id, "20250101-120000-reach-async", show)   # show(frame) at 10/s
    session.snapshot()                # what every client renders
    session.close()                   # stop everything (the panel is closing)
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from robot_app.errors import RobotAppError
from robot_app.learning.algorithms import Algorithm
from robot_app.learning.launch import Run, RunRequest, make_run
from robot_app.panel.control import HANDOVER_S, ClientWorker, Control, names_presser
from robot_app.panel.security import PanelError, run_folder
from robot_app.runs import list_runs

__all__ = ["PanelError", "PanelSession", "StartRequest"]

CLOSE_TIMEOUT_S = 60.0  # close(): a learning run's workers finish their step and save
LOG_KEPT = 200  # operator-log entries kept in memory (the file keeps all)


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
    # Training robot time (s): scripts/run.sh's default, which 9 of reach's seeds 0-9 passed
    # inside (docs/results.md, 0.1).
    budget_s: float = 450.0
    time_scale: float = 1.0  # robot s per wall s; 1: real time
    # Episodes per in-run evaluation; None: the learner's own default (20, as robot-app run),
    # so a run started here passes on the same evidence as one started from the CLI.
    eval_episodes: int | None = None

    def run_request(self, runs_dir: str | Path) -> RunRequest:
        """The RunRequest of this start (ConfigError when the choices do not fit together)."""
        from robot_app.config import validate_model

        values = {"mode": self.mode, "task": self.task, "algo": self.algo,
                  "backend": self.backend, "budget_s": self.budget_s,
                  "time_scale": self.time_scale,
                  "pacing": "realtime", "runs_dir": str(runs_dir), "tensorboard": False}
        if self.eval_episodes is not None:
            values["eval_episodes"] = self.eval_episodes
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

    def __init__(self, runs_dir: str | Path, log_path: str | Path | None = None,
                 handover_s: float = HANDOVER_S) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = Path(log_path) if log_path else self.runs_dir / "operator.log"
        self._lock = threading.RLock()
        self._log_lock = threading.Lock()  # the log alone: an E-STOP never waits for _lock
        self.control = Control(handover_s, self._record)
        self.run: Run | None = None  # the current (or last) learning run (make_run's)
        self.run_dir: Path | None = None
        self.run_error = ""
        self._thread: threading.Thread | None = None  # the learning run's
        self.estop_latched = ""  # the reason, while the panel's e-stop is latched
        self.estop_by: int | None = None  # the client that pressed it
        self.log: list[dict] = []
        self.replay_run: Run | None = None  # the current (or last) replay
        self._replay: threading.Thread | None = None
        self.replay_arm: dict | None = None  # the replay's latest "arm" record
        self.replay_task: str | None = None
        self._workers: dict[int, ClientWorker] = {}  # client -> its video worker

    # -- control --------------------------------------------------------------------------------
    @property
    def controller(self) -> int | None:
        """The client id holding control."""
        return self.control.holder

    def take_control(self, client: int) -> str:
        """"granted", or "asked": the holder confirms, or stays silent handover_s s."""
        return self.control.take(client)

    def answer_handover(self, holder: int, give: bool) -> None:
        self.control.answer(holder, give)

    def release_control(self, client: int) -> None:
        self.control.release(client)

    def has_control(self, client: int) -> bool:
        return self.controller == client

    def _require_control(self, client: int, action: str) -> None:
        self.control.poll()
        if self.controller != client:
            holder = "nobody" if self.controller is None else f"client {self.controller}"
            self._record(client, f"{action} refused", f"control is held by {holder}")
            raise PanelError(f"{action}: take control first ({holder} holds it)")
        self.control.seen(client)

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
            # Published first, latch checked after: estop() sets the latch first and reads
            # self.run after, so a press at any moment reaches this run (one of the two sees
            # the other's write).
            self.run, self.run_dir, self.run_error = run, run.run_dir, ""
            if self.estop_latched:  # a latched e-stop holds the new run's arm from its start
                run.estop(self.estop_latched)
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
        """From any client, with or without control: latch at once, until an explicit reset.
        Takes no lock (a start building its run holds one for seconds): the latch is set
        first, then every run the session knows, started or starting, is latched."""
        self.estop_by, self.estop_latched = client, f"E-STOP from client {client}"
        for run in (self.run, self.replay_run):
            if run is not None:  # a run not started yet latches from its first tick
                run.estop(self.estop_latched)
        self._record(client, "E-STOP")

    def reset(self, client: int, pressed_by: object = None) -> None:
        """Clear a latched e-stop: the controlling client only, confirming who pressed it
        (pressed_by: "3", "client 3"; PanelError otherwise, and the latch stays)."""
        with self._lock:
            self._require_control(client, "reset")
            if self.estop_latched and not names_presser(pressed_by, f"client {self.estop_by}"):
                self._record(client, "reset refused", f"confirmation {pressed_by!r} does not "
                             f"name client {self.estop_by}, who pressed E-STOP")
                raise PanelError(f"reset: confirm who pressed E-STOP: type "
                                 f"\"client {self.estop_by}\"")
            self.estop_latched, self.estop_by = "", None
            for run, alive in ((self.run, self.running), (self.replay_run, self.replaying)):
                if run is not None and alive:
                    run.reset_estop()
            self._record(client, "reset e-stop", f"confirmed: pressed by {pressed_by}"
                         if pressed_by is not None else "")

    # -- past runs: replay a policy on the simulated arm, its evaluation video ------------------
    def replay(self, client: int, run_name: str) -> None:
        """Post a replay: the run's deterministic policy for one episode on a simulated arm in
        real time, through the control loop and the safety layer (E-STOP applies), shown in
        3D. Runs on its own thread; returns at once."""
        with self._lock:
            self._require_control(client, "replay")
            if self.running or self.replaying:
                raise PanelError("replay: the arm is busy (a run or a replay is going)")
            folder = run_folder(self.runs_dir, run_name, "replay")
            run = self._checked("replay", lambda: make_run(
                RunRequest(mode="replay", source=str(folder))))
            if self.estop_latched:  # a latched e-stop holds the replay's arm from the start
                run.estop(self.estop_latched)
            self.replay_run, self.replay_task, self.replay_arm = run, run.task.name, None
            self._replay = _spawn(lambda: self._replay_body(run), "robot_app-panel-replay")
            self._record(client, "replay policy", run_name)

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
        folder = run_folder(self.runs_dir, run_name, "video")
        return self._checked("video", lambda: make_run(
            RunRequest(mode="video", source=str(folder)))).frames()

    def play_video(self, client: int, run_name: str, show: Callable[[np.ndarray], None]) -> None:
        """Post: play the run's evaluation video (recorded first if it has none) to show(frame),
        (height, width, 3) uint8, at 10 frames/s, on this client's worker thread. One video per
        client: a new one stops the one before, and a burst of requests plays only the last.
        Returns at once (only the name is checked here: PanelError)."""
        folder = run_folder(self.runs_dir, run_name, "video")
        with self._lock:
            worker = self._workers.get(client)
            if worker is None:
                worker = self._workers[client] = ClientWorker(f"robot_app-panel-video-{client}")
        worker.post(lambda: self._video_job(worker, client, run_name, folder, show))

    def _video_job(self, worker: ClientWorker, client: int, run_name: str, folder: Path,
                   show: Callable[[np.ndarray], None]) -> None:
        """On the client's worker: build the video run, then play it (stoppable)."""
        try:
            run = self._checked("video", lambda: make_run(RunRequest(mode="video",
                                                                     source=str(folder))))
            if not worker.running(lambda: run.request_stop("another video")):
                return  # a newer request came while this one was built
            self._record(client, "play video", run_name)
            run.run(on_record=lambda stream, record, _p: show(record["image"])
                    if stream == "frame" else None)
        except Exception as exc:  # noqa: BLE001 - shown to the operator in the log
            self._record(client, "video failed", str(exc).splitlines()[0])

    def stop_video(self, client: int) -> None:
        """Stop this client's video (no-op when none plays)."""
        worker = self._workers.get(client)
        if worker is not None:
            worker.stop()

    def forget_client(self, client: int) -> None:
        """The client left: its video stops, its worker ends, its control is released."""
        with self._lock:
            worker = self._workers.pop(client, None)
        if worker is not None:
            worker.close()
        self.release_control(client)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Stop every run of the session and wait for them (the panel is closing)."""
        with self._lock:
            runs = [(self.run, self._thread), (self.replay_run, self._replay)]
            workers, self._workers = list(self._workers.values()), {}
        for run, thread in runs:
            if run is not None and thread is not None and thread.is_alive():
                run.request_stop("panel closed")
        for worker in workers:
            worker.close()
        deadline = time.monotonic() + timeout_s
        for thread in [t for _, t in runs] + [w.thread for w in workers]:
            if thread is not None:
                thread.join(max(0.0, deadline - time.monotonic()))

    # -- what clients render --------------------------------------------------------------------
    def snapshot(self) -> dict:
        self.control.poll()  # a request the holder left unanswered is granted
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
        return {"controller": self.controller, "control_asked_by": self.control.pending,
                "estop_by": self.estop_by, "running": self.running,
                "replaying": self.replaying,
                "run_dir": str(self.run_dir) if self.run_dir else "", "run_error": self.run_error,
                "estop_latched": self.estop_latched, "arm_state": arm_state, "arms": arms,
                "progress": progress, "log": list(self.log[-12:])}

    def past_runs(self) -> list[dict]:
        return list_runs(self.runs_dir)

    def _record(self, client: int | None, action: str, detail: str = "") -> None:
        """One operator-log entry, in memory (the last ones are shown) and as one JSON line of
        operator.log: a name with a newline in it stays inside its string."""
        now = time.time()
        entry = {"time": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now)),
                 "t": now, "client": client, "action": action, "detail": detail}
        line = json.dumps(entry, ensure_ascii=True) + "\n"
        with self._log_lock:
            self.log.append(entry)
            del self.log[:-LOG_KEPT]
            with self.log_path.open("a") as handle:
                handle.write(line)
