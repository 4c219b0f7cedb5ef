"""One cell of the experiment grid: what the command line decides for it, where it runs, and
the final evaluation that every method gets.

Every cell writes its run folder OUT/<task>/<method>/seed<N>/ (config.json, status.json,
metrics/eval.csv, checkpoints/) and, once it has finished, result.json there (robot_app.
experiments.grid). Success: the first evaluation that passes: at least SUCCESS_RATE (or the
task file's pass_rate) of its episodes below the task's threshold less the pass margin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

SUCCESS_RATE = 0.9  # of one evaluation's deterministic episodes: the cell has succeeded (the
# criterion of AsyncConfig.success_rate)
FINAL_EPISODES = 50  # the final evaluation of every cell (its delivered policy), reset seeds episode_seeds(1000 + seed)
EVAL_INTERVAL_ROBOT_S = 5.0  # async: robot seconds between evaluations, at any time scale


@dataclass(frozen=True)
class Settings:
    """What the command line decides for every cell; stored in result.json to detect a rerun
    into the same OUT with other settings."""

    budget_s: float  # training robot time of a model-based cell (s)
    time_scale: float  # robot s per wall s of the realtime model-based cells
    eval_episodes: int  # deterministic episodes per evaluation during training
    full_budget: bool  # False: a cell stops at its first successful evaluation
    model_free_steps: int  # env steps of a model-free cell
    model_free_eval_every: int  # env steps between its evaluations


@dataclass
class Cell:
    task: str  # a task name in tasks/
    method: str  # a key of robot_app.experiments.methods.METHODS
    seed: int
    folder: Path  # the cell's run folder
    settings: Settings


@dataclass(frozen=True)
class Method:
    """How to run one cell: run(cell, **params) -> {"config", "trajectories", "env_steps",
    "robot_time_s", "budget_robot_time_s", "stop_reason", "final"} after writing the cell's
    metrics/eval.csv."""

    run: Callable[..., dict]
    params: dict = field(default_factory=dict)
    settings_keys: tuple[str, ...] = ("budget_s", "time_scale", "eval_episodes", "full_budget")
    about: str = ""


def cell_folder(out: Path, task: str, method: str, seed: int) -> Path:
    return out / task / method / f"seed{seed}"


def final_evaluation(folder: Path, seed: int) -> dict:
    """10 deterministic episodes of the cell's policy checkpoint (None values if it has none)."""
    from robot_app.evaluation import evaluate_policy_checkpoint
    from robot_app.runs import RunError

    try:
        report = evaluate_policy_checkpoint(folder, episodes=FINAL_EPISODES, seed=1000 + seed)
    except RunError as exc:
        return {"median_final_distance_m": None, "success_rate": None, "error": str(exc)}
    return {"median_final_distance_m": report.median_final_distance_m,
            "success_rate": report.success_rate, "final_distances_m": report.final_distances_m,
            "episode_seeds": report.seeds}


def finished(progress):
    """The runtime turns Ctrl-C and SIGTERM into a clean stop and returns: that cell is not
    finished (no result.json), so the interrupt goes on to stop the grid."""
    if progress.reason.startswith("interrupted"):
        raise KeyboardInterrupt
    return progress
