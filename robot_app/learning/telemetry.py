"""Typed telemetry: one record class per stream, the same for every trainer.

    record = DataRecord(worker=0, seq=3, ...)
    emit(*record.item())                 # emit(stream, dict): what the runtimes carry
    again = DataRecord.from_record(row)  # a dict or a metrics CSV row (extra keys ignored)

`to_record()` gives the dict the runtimes carry and MetricsWriter writes (metrics/<stream>.csv):
its keys, in field order, are the CSV columns, so an asynchronous run and a sequential one
write the same columns per stream, which the panel's and the evaluation's plots read. The
runtimes add "wall_time" (s, time.time()) to every record, the supervisor "total_robot_time_s"
to data records; from_record ignores keys it does not know.

Units: robot and wall times in s, distances in m, torques in N·m, angles in rad, points in m in
the arm's base frame.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from typing import ClassVar

import numpy as np

# Fields whose record key is a Python keyword.
_KEYS = {"episode_return": "return"}
_CASTS = {"int": int, "float": float, "str": str, "bool": bool}


class _Record:
    stream: ClassVar[str]

    def to_record(self) -> dict:
        return {_KEYS.get(f.name, f.name): getattr(self, f.name) for f in fields(self)}

    def item(self) -> tuple[str, dict]:
        """(stream, record): the two arguments of an emit callable."""
        return self.stream, self.to_record()

    @classmethod
    def from_record(cls, record: dict):
        """The record from its dict (or a CSV row of floats: numbers are cast back to the
        field's type). Raises KeyError naming a missing key."""
        values = {}
        for f in fields(cls):
            key = _KEYS.get(f.name, f.name)
            if key not in record and f.default is not MISSING:
                continue  # a column added later (an older run's CSV lacks it): its default
            value = record[key]
            cast = _CASTS.get(str(f.type))
            values[f.name] = cast(value) if cast is not None else value
        return cls(**values)


@dataclass(frozen=True)
class DataRecord(_Record):
    """One collected episode ("data"). robot_time_s: this arm's cumulative training robot time;
    episode_robot_time_s: this episode's, reset included (reset_robot_time_s of it was the
    reset move; 0 for a teleport), reset_outcome how that move ended (reset_move's "reached",
    "stalled", ...: away from the start, the episode began where the arm was). policy_version:
    the policy that collected it; member: whose adaptation (-1: the policy itself).
    staleness: policy versions published meanwhile. safety_events / safety_zeroed / overruns: steps changed by a safety
    stage / sent as zero torque / control-loop overruns."""

    stream: ClassVar[str] = "data"
    worker: int
    seq: int
    steps: int
    robot_time_s: float
    episode_robot_time_s: float
    episode_return: float
    final_distance_m: float
    success: int
    policy_version: int
    member: int
    wall_s: float
    wall_end: float
    staleness: int
    overruns: int
    safety_events: int
    safety_zeroed: int
    reset_robot_time_s: float = 0.0
    reset_outcome: str = ""

    @classmethod
    def of(cls, episode, *, worker: int, seq: int, robot_time_s: float,
           episode_robot_time_s: float, policy_version: int, member: int,
           staleness: int) -> DataRecord:
        """The record of one steps.Episode."""
        return cls(worker=worker, seq=seq, steps=episode.steps, robot_time_s=float(robot_time_s),
                   episode_robot_time_s=float(episode_robot_time_s),
                   episode_return=episode.episode_return,
                   final_distance_m=float(episode.final_distance_m), success=int(episode.success),
                   policy_version=int(policy_version), member=int(member),
                   wall_s=episode.wall_end - episode.wall_start, wall_end=episode.wall_end,
                   staleness=int(staleness), overruns=int(episode.overruns),
                   safety_events=int(episode.safety_events),
                   safety_zeroed=int(episode.safety_zeroed),
                   reset_robot_time_s=float(episode.reset_robot_time_s),
                   reset_outcome=str(episode.reset_outcome))


@dataclass(frozen=True)
class ModelRecord(_Record):
    """One epoch of the ensemble ("model"), or the model side's last record at the end.
    val_loss: mean validation MSE over members; transitions / trajectories: what it has been
    given so far; pulled: trajectories taken since the last record; step_s: the epoch's wall
    time."""

    stream: ClassVar[str] = "model"
    version: int
    epoch: int
    val_loss: float
    members_stopped: int
    transitions: int
    trajectories: int
    pulled: int
    step_s: float


@dataclass(frozen=True)
class PolicyRecord(_Record):
    """One policy step ("policy"). staleness: model versions published since the one it used.
    stats: the improver's scalars (imagined_return, kl, entropy, ...), flattened into the record."""

    stream: ClassVar[str] = "policy"
    version: int
    model_version: int
    staleness: int
    step_s: float
    stats: dict[str, float] = field(default_factory=dict)

    def to_record(self) -> dict:
        return {"version": self.version, "model_version": self.model_version,
                "staleness": self.staleness, "step_s": self.step_s,
                **{k: float(v) for k, v in self.stats.items()}}

    @classmethod
    def from_record(cls, record: dict) -> PolicyRecord:
        named = ("version", "model_version", "staleness", "step_s")
        return cls(int(record["version"]), int(record["model_version"]),
                   int(record["staleness"]), float(record["step_s"]),
                   {k: float(v) for k, v in record.items()
                    if k not in named and k != "wall_time" and isinstance(v, (int, float))})


@dataclass(frozen=True)
class EvalRecord(_Record):
    """Deterministic episodes of one policy version on a simulated arm ("eval"), against the
    training robot time, trajectories and env steps that policy had. success_rate in [0, 1]:
    the fraction of episodes that ended below the task's threshold; pass_rate: below the pass
    distance (the threshold less the run's pass margin; see evaluation_passes); final_distance_m:
    the median; episode_return: the mean; episodes: how many (eval_episodes plus the
    confirmation set's confirmation_episodes when the first set passed and a second, fresh set
    was run: then success_rate, final_distance_m and episode_return cover both sets, and
    pass_rate is the lower of the two sets' rates, so each set passes on its own;
    confirm_evaluation). saved: the checkpoints these exact
    parameters were saved as ("success.pt", "best.pt", both joined by "+", or "";
    robot_app.learning.delivery). restarted_to: the best version this evaluation sent the policy
    worker back to (AsyncConfig.restart_drop; 0: none)."""

    stream: ClassVar[str] = "eval"
    policy_version: int
    robot_time_s: float
    trajectories: int
    env_steps: int
    success_rate: float
    final_distance_m: float
    episode_return: float
    episodes: int = 0
    pass_rate: float = float("nan")
    saved: str = ""
    restarted_to: int = 0

    @classmethod
    def of(cls, episodes, *, policy_version: int, robot_time_s: float, trajectories: int,
           env_steps: int, pass_distance_m: float, confirmation=()) -> EvalRecord:
        """The record of a non-empty list of steps.Episode; pass_distance_m: what pass_rate
        counts the final distances (m) against (pass_distance). confirmation: the episodes of a
        second, fresh set of the same parameters (confirm_evaluation): the record covers both
        sets, and pass_rate is the lower of their two rates."""
        pass_rate = pass_rate_of(episodes, pass_distance_m)
        if confirmation:
            pass_rate = min(pass_rate, pass_rate_of(confirmation, pass_distance_m))
        episodes = list(episodes) + list(confirmation)
        distances = [e.final_distance_m for e in episodes]
        return cls(policy_version=policy_version, robot_time_s=float(robot_time_s),
                   trajectories=int(trajectories), env_steps=int(env_steps),
                   success_rate=float(np.mean([e.success for e in episodes])),
                   final_distance_m=float(np.median(distances)),
                   episode_return=float(np.mean([e.episode_return for e in episodes])),
                   episodes=len(episodes), pass_rate=pass_rate)


PASS_MARGIN = 0.2  # the default pass margin: a fraction of the task's threshold
# A restart (AsyncConfig.restart_drop) goes back only to a best evaluation at least this good
# (success rate): below it there is no skill to lose, and going back would only undo the
# learning that is still to come. Here, not in eval_worker, so the CLI's help can name it
# without importing torch.
RESTART_MIN_BEST = 0.5


def pass_rate_of(episodes, pass_distance_m: float) -> float:
    """The fraction of episodes (steps.Episode) that ended below pass_distance_m (m)."""
    return float(np.mean([e.final_distance_m < pass_distance_m for e in episodes]))


def pass_distance(threshold_m: float, pass_margin: float = PASS_MARGIN) -> float:
    """The final distance (m) an in-run evaluation's episodes must end below to count for its
    pass: the task's success threshold less the pass margin (a fraction of it).

    Why a margin: a run stops at its first passing evaluation, so the policy it delivers is the
    first one to cross the bar, and it sits just under it (reach, seeds 0-9 with no margin:
    25-30 mm against 30 mm); on fresh episodes such a policy misses some (86-88 % of 50 on two
    seeds). Learning goes on improving after that first crossing (reach seed 9, run on: 28 mm at
    its pass, 23 mm 31 s of robot time later, 10 mm at 300 s), so a guard band costs a little
    robot time and leaves the delivered policy clear of the threshold the user measures it
    against. It makes the criterion stricter, never looser.
    """
    return float(threshold_m) * (1.0 - float(pass_margin))


def confirm_evaluation(first, more, *, pass_distance_m: float, success_rate: float,
                       confirm: bool = True):
    """The confirmation set of an in-run evaluation: `more()` (confirm_episodes, by default
    another eval_episodes, fresh episodes of the same parameters, or None when stopped) when
    the first set passed and confirm is on; () otherwise. None: stopped during the
    confirmation.

    Why: a run evaluates every few seconds and stops at the first evaluation that passes, so
    it picks, among many evaluations of policies that are nearly there, the one that passed by
    luck. On shape matching (seeds 0 and 2, 2026-12-19) the passing evaluations did 95 % and
    90 % of 20; the policies they delivered then did 88 % and 74 % of 50 fresh episodes (a
    policy either inserts or jams: the margin cannot help there). A second set drawn after
    that selection is not selected on: its rate is an honest estimate, and a pass needs both.
    At 18 of 20, a set passes 92 % of the time for a policy that truly does 95 %, and 9 % for
    one at 75 %: the confirmation turns away ten in eleven of the latter's lucky passes, and
    sends the former back to learning 8 % of the time.
    """
    if not confirm or pass_rate_of(first, pass_distance_m) < success_rate:
        return ()
    return more()


def confirmation_episodes(config) -> int:
    """The size of a run's confirmation set: its confirm_episodes, else as many as the first
    set (eval_episodes)."""
    return config.confirm_episodes or config.eval_episodes


def evaluation_passes(evaluation: dict, success_rate: float) -> bool:
    """Whether an "eval" record (EvalRecord fields) meets a run's criterion: at least
    success_rate of its episodes ended below the pass distance. A record of a run from before
    the pass margin has no pass_rate; its success_rate (below the threshold) counts then."""
    rate = evaluation.get("pass_rate")
    if not isinstance(rate, (int, float)) or not np.isfinite(rate):
        rate = evaluation["success_rate"]
    return float(rate) >= success_rate


@dataclass(frozen=True)
class SafetyRecord(_Record):
    """An operator event on one arm ("safety"): event "estop" or "reset", at that arm's robot
    time; reason: why (an e-stop's); tick: the arm's live-block tick it latched at (-1: none).
    The stream's CSV takes its columns from the first event (an e-stop's)."""

    stream: ClassVar[str] = "safety"
    worker: int
    event: str
    robot_time_s: float
    reason: str = ""
    tick: int = -1

    @classmethod
    def from_record(cls, record: dict) -> SafetyRecord:
        tick = record.get("tick")  # absent or empty (a CSV cell) for a reset
        return cls(int(record["worker"]), str(record["event"]), float(record["robot_time_s"]),
                   str(record.get("reason") or ""), -1 if tick in (None, "") else int(tick))


@dataclass(frozen=True)
class ArmRecord(_Record):
    """The arm's live state, every control tick ("arm"; for the panel, not written to CSV).
    state: "active", "e-stop", "fault", ...; q (7,) rad; points and targets (9,) m; torque_sent
    (7,) N·m."""

    stream: ClassVar[str] = "arm"
    worker: int
    state: str
    q: list[float]
    points: list[float]
    targets: list[float]
    torque_sent: list[float]
    robot_time_s: float


STREAMS: dict[str, type[_Record]] = {cls.stream: cls for cls in (
    DataRecord, ModelRecord, PolicyRecord, EvalRecord, SafetyRecord, ArmRecord)}
