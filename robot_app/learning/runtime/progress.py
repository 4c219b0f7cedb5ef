"""The live state of a run (Progress): what the progress display, the panel and status.json
read. The supervisor (runtime.base.Runtime) updates it from the workers' telemetry records."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, fields

import numpy as np

from robot_app.control import reset_move

# status.json fields a resumed run takes over from its earlier sessions
CARRIED_OVER = ("success_robot_time_s", "reset_robot_time_s", "resets_detoured",
                "resets_away_from_start", "delivered_policy",
                "delivered_success_rate", "delivered_final_distance_m", "delivered_robot_time_s",
                "delivered_policy_version")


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
    reset_robot_time_s: float = 0.0  # the physical reset moves' share of robot_time_s (s)
    # Physical resets that were pressed against the scene and brought to the start by the
    # detour, and those that ended away from it (stalled, timed out, stopped: those episodes
    # began where the arm was; robot_app.control.reset_move).
    resets_detoured: int = 0
    resets_away_from_start: int = 0
    # The policy the run delivers (robot_app.learning.delivery): "checkpoints/success.pt" once
    # an evaluation passed, else "checkpoints/best.pt" (the best evaluated), "" before any; and
    # that evaluation's success rate, median final distance (m), the training robot time (s)
    # and the policy version it had.
    delivered_policy: str = ""
    delivered_success_rate: float = float("nan")
    delivered_final_distance_m: float = float("nan")
    delivered_robot_time_s: float = float("nan")
    delivered_policy_version: int = 0
    collection_started: float = float("nan")  # time.time() of the first episode's start
    collection_ended: float = float("nan")  # of the last pushed episode's end
    collection_s: float = 0.0  # sum of the episodes' wall durations (per arm, summed)
    started: float = field(default_factory=time.time)
    learning_ended: float = float("nan")  # the last worker finished its step and saved
    ended: float = float("nan")  # every worker process has exited
    error: str = ""
    limit: str = ""  # what ended collection: "trajectory cap", "robot-time budget", ... or ""
    estop_requested: str = ""  # the operator's reason while an e-stop is requested
    quarantined: int = 0  # bad trajectories moved to data/quarantine/ (every session's)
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
                self.reset_robot_time_s += float(record.get("reset_robot_time_s", 0.0))
                outcome = record.get("reset_outcome", "")
                self.resets_detoured += outcome == reset_move.DETOURED
                self.resets_away_from_start += outcome in reset_move.AWAY_FROM_START
            elif stream == "model":
                self.model_version, self.model_val_loss = record["version"], record["val_loss"]
            elif stream == "policy":
                self.policy_version, self.policy_staleness = record["version"], record["staleness"]
            elif stream == "eval":
                self.eval_success_rate = record["success_rate"]
                self.eval_final_distance_m = record["final_distance_m"]
                self._deliver(record)

    def _deliver(self, record: dict) -> None:
        """An evaluation whose parameters were saved as success.pt (always the delivered one)
        or best.pt (delivered while none passed) becomes the delivered policy."""
        saved = str(record.get("saved") or "").split("+")
        passed_before = self.delivered_policy.endswith("success.pt")
        name = ("success.pt" if "success.pt" in saved else
                "best.pt" if "best.pt" in saved and not passed_before else None)
        if name is None:
            return
        self.delivered_policy = f"checkpoints/{name}"
        self.delivered_success_rate = float(record["success_rate"])
        self.delivered_final_distance_m = float(record["final_distance_m"])
        self.delivered_robot_time_s = float(record["robot_time_s"])
        self.delivered_policy_version = int(record["policy_version"])

    def snapshot(self) -> dict:
        with self._lock:
            snap = {f.name: getattr(self, f.name) for f in fields(self)
                    if not f.name.startswith("_")}
            snap["arms"] = dict(self.arms)
            return snap
