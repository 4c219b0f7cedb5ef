"""The sequential baseline as a run object, so the panel drives it like an asynchronous run.

    run = SequentialRun(SequentialConfig(task="reach", pacing="realtime"), run_dir)
    run.run(on_record=...)        # from any thread: run.estop(), run.reset_estop(), request_stop()

train_sequential runs in one thread of this process (it is one loop: collect, fit, improve);
its telemetry goes through the same supervisor as the asynchronous runtimes (metrics, status,
progress, stop on success), with the arm's e-stop signals as thread events. The run folder then
holds the asynchronous runs' streams with their columns (metrics/data.csv, model.csv,
policy.csv, eval.csv, safety.csv), which the panel's plots read, and one row per iteration in
metrics/sequential.csv (IterationStats.to_row, plus the wall_time every record carries).
"""

from __future__ import annotations

import queue
import threading
import time

from robot_app.control.operator import EventArmSignals
from robot_app.learning.runtime.base import Runtime, guarded
from robot_app.learning.sequential import train_sequential


class SequentialRun(Runtime):
    """SequentialConfig's trainer under the Runtime supervisor (one "data0" worker: a thread)."""

    mode = "sequential"

    def _launch(self) -> None:
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._arm = EventArmSignals()
        if self.progress.estop_requested:
            self._arm.estop.set()
        self._code: int | None = None

        def emit(stream: str, record: dict) -> None:
            self._queue.put((stream, {"wall_time": time.time(), **record}))

        def body() -> None:
            train_sequential(self.config, task=self.task, should_stop=self._stop.is_set,
                             arm=self._arm, emit=emit,
                             checkpoint_dir=self.run_dir / "checkpoints", run_dir=self.run_dir,
                             on_iteration=lambda stats: emit("sequential", stats.to_row()))

        def main() -> None:
            self._code = 0 if guarded("data", 0, body, emit) else 1

        self._thread = threading.Thread(target=main, name="robot_app-sequential", daemon=True)
        self._thread.start()

    def _records(self, timeout_s: float) -> list[tuple[str, dict]]:
        got = []
        try:
            got.append(self._queue.get(timeout=timeout_s) if timeout_s > 0
                       else self._queue.get_nowait())
            while True:
                got.append(self._queue.get_nowait())
        except queue.Empty:
            pass
        return got

    def _exit_codes(self) -> dict[str, int | None]:
        return {"data0": self._code if hasattr(self, "_thread") else None}

    def _signal_stop(self) -> None:
        if hasattr(self, "_stop"):
            self._stop.set()

    def _set_arm_signals(self, estop: bool, reset: bool) -> None:
        if not hasattr(self, "_arm"):
            return
        self._arm.set(estop=estop, reset=reset)

    def _terminate(self) -> None:
        pass  # a thread cannot be killed; it checks the stop at every control tick

    def _close(self) -> None:
        if hasattr(self, "_thread"):
            self._thread.join(10.0)
