"""The model-based cells: asynchronous runs (LocalRuntime) and the sequential baseline, both
at realtime pacing up to the cell's robot-time budget, and task variants (a copy of the task's
TOML with some values edited, in the cell folder)."""

from __future__ import annotations

from robot_app.experiments.cell import (EVAL_INTERVAL_ROBOT_S, Cell,
                                        final_evaluation, finished)


def edit_toml_value(text: str, section: str, key: str, value: float) -> str:
    """`text` with `key = ...` of [section] set to `value`; the key must be there exactly once
    (a task names each joint twice: in [initial.joint_positions] and in
    [control.torque_limits_nm])."""
    lines, current, hits = text.splitlines(keepends=True), "", 0
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("[") and stripped.endswith("]"):
            current = stripped.strip("[]").strip()
        elif current == section and stripped.split("=", 1)[0].strip() == key and "=" in stripped:
            comment = line[line.index("#"):].rstrip("\n") if "#" in line else ""
            lines[i] = f"{key} = {value!r}" + (f"  {comment}" if comment else "") + "\n"
            hits += 1
    if hits != 1:
        raise ValueError(f"expected one {key!r} in [{section}], found {hits}")
    return "".join(lines)


def cell_pass_rate(task: str) -> float:
    """A cell's criterion, as `robot-app run` has it: the task file's pass_rate (0.9, the
    task's validation refuses less; shape matching asks for 0.95)."""
    from robot_app.tasks import load_task

    return load_task(task).pass_rate


def cell_pass_margin(task: str) -> float:
    """A cell's pass margin, as `robot-app run` has it: the task file's pass_margin, else the
    learner's default (learning.telemetry.PASS_MARGIN, 0.2)."""
    from robot_app.learning.telemetry import PASS_MARGIN
    from robot_app.tasks import load_task

    margin = load_task(task).pass_margin
    return PASS_MARGIN if margin is None else margin


def cell_eval_episodes(task: str, grid_setting: int) -> int:
    """A cell's first evaluation set, as `robot-app run` has it: the task file's
    eval_episodes, part of its criterion like pass_rate; where the file sets none, the grid's
    --eval-episodes (grid_setting)."""
    from robot_app.tasks import load_task

    first = load_task(task).eval_episodes
    return grid_setting if first is None else first


def cell_confirm_episodes(task: str) -> int | None:
    """A cell's confirmation set, as `robot-app run` has it: the task file's confirm_episodes,
    else None (as many as the first set)."""
    from robot_app.tasks import load_task

    return load_task(task).confirm_episodes


def cell_max_kl(task: str, algo: str, max_kl: float | None = None) -> float | None:
    """A cell's trust region, as `robot-app run` has it: the method's own (max_kl), else the
    task file's mbmpo_max_kl for MB-MPO, else None (the improver's default)."""
    from robot_app.learning.improvers import trust_region
    from robot_app.tasks import load_task

    return trust_region(algo, load_task(task), max_kl)


def cell_points_from_joints(task: str) -> bool:
    """A cell's dynamics model, as `robot-app run` has it: the points from the forward
    kinematics of the predicted joints where the task file's model_points says "joints"."""
    from robot_app.tasks import load_task

    return load_task(task).model_points == "joints"


def cell_obs_normalizer(task: str, obs_normalizer: str | None = None) -> str | None:
    """A cell's policy normaliser, as `robot-app run` has it: the method's own, else the task
    file's obs_normalizer, else None (the config's default)."""
    from robot_app.tasks import load_task

    return obs_normalizer or load_task(task).obs_normalizer


def task_for(cell: Cell, overrides: dict[str, dict[str, float]] | None) -> str:
    """The cell's task name, or, for a variant, the path of a copy of the task's TOML in the
    cell folder with the values of `overrides` ({section: {key: value}}) changed, so that the
    run folder says exactly what ran and the evaluator reads the same file via config.json."""
    from robot_app.tasks import load_task

    if not overrides:
        return cell.task
    text = load_task(cell.task).source.read_text()
    for section, values in overrides.items():
        for key, value in values.items():
            text = edit_toml_value(text, section, key, value)
    path = cell.folder / f"{cell.task}.toml"
    path.write_text(text)
    load_task(path)  # the edited copy is still a valid task (ConfigError otherwise)
    return str(path.resolve())


def run_async(cell: Cell, algo: str, ema_weight: float | None = None,
              max_kl: float | None = None, learning_order: str = "interleaved",
              collection_batch: int = 1, obs_normalizer: str | None = None,
              task_overrides: dict | None = None) -> dict:
    """An asynchronous run (local worker processes) of the cell; see cell.Method."""
    from robot_app.learning.dynamics import DynamicsConfig
    from robot_app.learning.runtime import LocalRuntime
    from robot_app.learning.workers import AsyncConfig
    from robot_app.runs import save_task_copy, write_run_config
    from robot_app.tasks import load_task

    s = cell.settings
    # The ensemble's seed follows the cell's: AsyncConfig.dynamics.seed is 0 unless set.
    task = task_for(cell, task_overrides)
    normaliser = cell_obs_normalizer(task, obs_normalizer)
    dynamics = DynamicsConfig(seed=cell.seed, points_from_joints=cell_points_from_joints(task),
                              **({} if ema_weight is None else {"ema_weight": ema_weight}))
    config = AsyncConfig(task=task, algo=algo, seed=cell.seed,
                         pacing="realtime",
                         time_scale=s.time_scale, total_trajectories=1_000_000,
                         robot_time_budget_s=s.budget_s, stop_on_success=not s.full_budget,
                         success_rate=cell_pass_rate(task), pass_margin=cell_pass_margin(task),
                         confirm_episodes=cell_confirm_episodes(task),
                         eval_episodes=cell_eval_episodes(task, s.eval_episodes),
                         eval_interval_s=EVAL_INTERVAL_ROBOT_S / s.time_scale, dynamics=dynamics,
                         policy_max_kl=cell_max_kl(task, algo, max_kl),
                         learning_order=learning_order,
                         collection_batch=collection_batch,
                         **({} if normaliser is None else {"obs_normalizer": normaliser}))
    write_run_config(cell.folder, "async", config, runtime="local")
    save_task_copy(cell.folder, load_task(task))
    progress = finished(LocalRuntime(config, cell.folder, tensorboard=False).run())
    return {"config": config.model_dump(mode="json"), "trajectories": progress.trajectories,
            "env_steps": progress.env_steps, "robot_time_s": progress.robot_time_s,
            "budget_robot_time_s": s.budget_s, "stop_reason": progress.reason,
            "final": final_evaluation(cell.folder, cell.seed)}


def run_sequential(cell: Cell, algo: str) -> dict:
    """The sequential baseline (SequentialRun) on the cell, realtime pacing; see cell.Method."""
    from robot_app.learning.runtime.sequential_run import SequentialRun
    from robot_app.learning.sequential import SequentialConfig
    from robot_app.runs import save_task_copy, write_run_config
    from robot_app.tasks import load_task

    s = cell.settings
    config = SequentialConfig(task=cell.task, algo=algo, seed=cell.seed, pacing="realtime",
                              time_scale=s.time_scale, iterations=100_000,
                              robot_time_budget_s=s.budget_s, stop_on_success=not s.full_budget,
                              success_rate=cell_pass_rate(cell.task),
                              pass_margin=cell_pass_margin(cell.task),
                              confirm_episodes=cell_confirm_episodes(cell.task),
                              policy_max_kl=cell_max_kl(cell.task, algo),
                              model_points_from_joints=cell_points_from_joints(cell.task),
                              eval_episodes=cell_eval_episodes(cell.task, s.eval_episodes),
                              **({} if (normaliser := cell_obs_normalizer(cell.task)) is None
                                 else {"obs_normalizer": normaliser}))
    write_run_config(cell.folder, "sequential", config)
    save_task_copy(cell.folder, load_task(cell.task))
    # SequentialRun writes the same metrics/eval.csv and status.json as an async run.
    progress = finished(SequentialRun(config, cell.folder, tensorboard=False).run())
    return {"config": config.model_dump(), "trajectories": progress.trajectories,
            "env_steps": progress.env_steps, "robot_time_s": progress.robot_time_s,
            "budget_robot_time_s": s.budget_s, "stop_reason": progress.reason,
            "final": final_evaluation(cell.folder, cell.seed)}
