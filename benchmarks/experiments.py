"""Experiment grid: (task x method x seed) runs, one result.json per cell, then an aggregate.

    .venv/bin/python benchmarks/experiments.py --quick --methods async-mbmpo seq-mbmpo sac
    .venv/bin/python benchmarks/experiments.py --tasks reach shape_matching lego_stacking \\
        --methods async-mbmpo seq-mbmpo async-metrpo async-meppo sac ppo --seeds 0 1 2 3
    .venv/bin/python benchmarks/experiments.py --aggregate-only --out results/grid

Every cell writes its run folder OUT/<task>/<method>/seed<N>/ (config.json, status.json,
metrics/eval.csv, checkpoints/) and, once it has finished, result.json there. Re-running the
same command skips every cell that has a result.json; a cell folder without one was interrupted
and is removed and run again from scratch. Model-based methods run at realtime pacing
(--time-scale robot seconds per wall second) up to --budget-s of training robot time; model-free
ones (stable-baselines3) run at fast pacing for --model-free-steps env steps, their robot time
being env steps x control period. Success: the first evaluation with a success rate >= 80 %.
After the grid (or with --aggregate-only) every result.json under OUT is summarised in
OUT/aggregate.json, OUT/aggregate.md, OUT/curves_<task>.png and OUT/time_to_success.png.
Exit status: 0; 2 for a bad command line (or a finished cell of OUT run with other settings);
1 when a cell failed (its folder is left to rerun); 130 on Ctrl-C (the running cell restarts).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from experiments_report import write_aggregate  # the scripts' folder is on sys.path

SUCCESS_RATE = 0.8  # of one evaluation's deterministic episodes: the cell has succeeded
FINAL_EPISODES = 10  # the final evaluation of every cell, reset seeds episode_seeds(1000 + seed)
EVAL_INTERVAL_ROBOT_S = 5.0  # async: robot seconds between evaluations, at any time scale
# Torch threads of the cells that run in this process (sequential, model-free), as the async
# workers have (AsyncConfig.torch_threads): two OpenMP threads on a shared 2-core machine slow
# SAC's updates 5-8x as soon as another process is busy.
TORCH_THREADS = 1
ISSUE_METHODS = ("async-mbmpo", "seq-mbmpo", "async-metrpo", "async-meppo", "sac", "ppo")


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
    task: str
    method: str
    seed: int
    folder: Path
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


# --- model-based cells ------------------------------------------------------------------------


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


def _finished(progress):
    """The runtime turns Ctrl-C and SIGTERM into a clean stop and returns: that cell is not
    finished (no result.json), so the interrupt goes on to stop the grid."""
    if progress.reason.startswith("interrupted"):
        raise KeyboardInterrupt
    return progress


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
              collection_batch: int = 1,
              task_overrides: dict | None = None) -> dict:
    from robot_app.learning.dynamics import DynamicsConfig
    from robot_app.learning.runtime import LocalRuntime
    from robot_app.learning.workers import AsyncConfig
    from robot_app.runs import write_json

    s = cell.settings
    # The ensemble's seed follows the cell's: AsyncConfig.dynamics.seed is 0 unless set.
    dynamics = DynamicsConfig(seed=cell.seed, **({} if ema_weight is None
                                                 else {"ema_weight": ema_weight}))
    config = AsyncConfig(task=task_for(cell, task_overrides), algo=algo, seed=cell.seed,
                         pacing="realtime",
                         time_scale=s.time_scale, total_trajectories=1_000_000,
                         robot_time_budget_s=s.budget_s, stop_on_success=not s.full_budget,
                         success_rate=SUCCESS_RATE, eval_episodes=s.eval_episodes,
                         eval_interval_s=EVAL_INTERVAL_ROBOT_S / s.time_scale, dynamics=dynamics,
                         policy_max_kl=max_kl, learning_order=learning_order,
                         collection_batch=collection_batch)
    write_json(cell.folder / "config.json", {"mode": "async", "runtime": "local",
                                             "config": config.model_dump(mode="json")})
    progress = _finished(LocalRuntime(config, cell.folder, tensorboard=False).run())
    return {"config": config.model_dump(mode="json"), "trajectories": progress.trajectories,
            "env_steps": progress.env_steps, "robot_time_s": progress.robot_time_s,
            "budget_robot_time_s": s.budget_s, "stop_reason": progress.reason,
            "final": final_evaluation(cell.folder, cell.seed)}


def run_sequential(cell: Cell, algo: str) -> dict:
    from robot_app.learning.runtime.sequential_run import SequentialRun
    from robot_app.learning.sequential import SequentialConfig
    from robot_app.runs import write_json

    s = cell.settings
    config = SequentialConfig(task=cell.task, algo=algo, seed=cell.seed, pacing="realtime",
                              time_scale=s.time_scale, iterations=100_000,
                              robot_time_budget_s=s.budget_s, stop_on_success=not s.full_budget,
                              success_rate=SUCCESS_RATE, eval_episodes=s.eval_episodes)
    write_json(cell.folder / "config.json", {"mode": "sequential", "config": config.model_dump()})
    # SequentialRun writes the same metrics/eval.csv and status.json as an async run.
    progress = _finished(SequentialRun(config, cell.folder, tensorboard=False).run())
    return {"config": config.model_dump(), "trajectories": progress.trajectories,
            "env_steps": progress.env_steps, "robot_time_s": progress.robot_time_s,
            "budget_robot_time_s": s.budget_s, "stop_reason": progress.reason,
            "final": final_evaluation(cell.folder, cell.seed)}


# --- model-free cells (stable-baselines3) ------------------------------------------------------


def _episodes(env, act, seeds: list[int]) -> list[dict]:
    from robot_app.learning.sequential import collect_rollout

    return [collect_rollout(env, act, seed=s) for s in seeds]


def run_model_free(cell: Cell, algo: str) -> dict:
    import gymnasium as gym

    from robot_app.env import PR2Env
    from robot_app.evaluation import episode_seeds
    from robot_app.runs import MetricsWriter, write_json
    from robot_app.tasks import load_task

    import stable_baselines3 as sb3  # optional: check_args has made sure it is there
    from stable_baselines3.common.logger import Logger

    s = cell.settings
    task = load_task(cell.task)
    period = task.control_period_s
    # Actions in [-1, 1], torque = a x limits: the model-based policies' convention, so that
    # collect_rollout (the evaluator of every method) runs these policies unchanged.
    unit = np.ones(len(task.torque_limits), np.float32)  # float32 bounds: no gymnasium warning
    env = gym.wrappers.RescaleAction(PR2Env(task, pacing="fast"), -unit, unit)
    eval_env = PR2Env(task, pacing="fast")
    hyper: dict = {"seed": cell.seed, "device": "cpu", "verbose": 0}
    if algo == "ppo":  # one rollout per update at most the budget, a multiple of the batch 64
        hyper["n_steps"] = max(64, min(2048, s.model_free_steps) // 64 * 64)
    model = {"sac": sb3.SAC, "ppo": sb3.PPO}[algo]("MlpPolicy", env, **hyper)
    # A logger with no outputs: sb3's default one makes an empty /tmp/SB3-<date> folder per run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    config = {"algo": algo, "task": cell.task, "pacing": "fast", "action_scaling": "[-1, 1]",
              "total_env_steps": s.model_free_steps, "eval_every_steps": s.model_free_eval_every,
              "eval_episodes": s.eval_episodes, "stop_on_success": not s.full_budget,
              "success_rate": SUCCESS_RATE, "stable_baselines3": sb3.__version__,
              "hyperparameters": {**hyper, **{k: getattr(model, k) for k in
                                              ("learning_rate", "gamma", "batch_size")}},
              "policy_kwargs": str(model.policy_kwargs)}
    write_json(cell.folder / "config.json", {"mode": algo, "config": config})
    writer = MetricsWriter(cell.folder, tensorboard=False)
    rng = np.random.default_rng([cell.seed, 2000])
    state = {"episodes": 0, "evaluated": 0, "versions": 0, "stop": "budget reached"}

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs.astype(np.float32), deterministic=True)[0]

    def evaluate(steps: int) -> bool:
        runs = _episodes(eval_env, act, [int(rng.integers(2**31)) for _ in range(s.eval_episodes)])
        state["versions"] += 1
        success = float(np.mean([r["success"] for r in runs]))
        writer.write("eval", {"wall_time": time.time(), "policy_version": state["versions"],
                              "robot_time_s": steps * period, "trajectories": state["episodes"],
                              "env_steps": steps, "success_rate": success,
                              "final_distance_m": float(np.median([r["final_distance"]
                                                                   for r in runs])),
                              "return": float(np.mean([r["return"] for r in runs]))})
        state["evaluated"] = steps
        return success >= SUCCESS_RATE and not s.full_budget

    def on_step(local_vars: dict, _globals: dict) -> bool:  # False ends model.learn
        steps = local_vars["self"].num_timesteps
        state["episodes"] += int(np.sum(local_vars["dones"]))
        if steps % s.model_free_eval_every == 0 and evaluate(steps):
            state["stop"] = "success"
            return False
        return steps < s.model_free_steps  # PPO would finish its last rollout otherwise

    try:
        model.learn(total_timesteps=s.model_free_steps, callback=on_step)
        steps = model.num_timesteps
        if state["evaluated"] != steps:  # the last point of the curve is the final policy
            evaluate(steps)
        (cell.folder / "checkpoints").mkdir()
        model.save(cell.folder / "checkpoints" / "model.zip")
        seeds = episode_seeds(1000 + cell.seed, FINAL_EPISODES)  # evaluate_policy_checkpoint's
        runs = _episodes(eval_env, act, seeds)
    finally:
        writer.close()
        env.close()
        eval_env.close()
    distances = [float(r["final_distance"]) for r in runs]
    write_json(cell.folder / "status.json", {"state": "completed", "mode": algo,
                                             "reason": state["stop"], "env_steps": steps})
    return {"config": config, "trajectories": state["episodes"], "env_steps": steps,
            "robot_time_s": steps * period,
            "budget_robot_time_s": s.model_free_steps * period, "stop_reason": state["stop"],
            "final": {"median_final_distance_m": float(np.median(distances)),
                      "success_rate": float(np.mean([bool(r["success"]) for r in runs])),
                      "final_distances_m": distances, "episode_seeds": seeds}}


OLD_LIMITS = {"l_upper_arm_roll_joint": 3.0, "l_elbow_flex_joint": 3.0,
              "l_forearm_roll_joint": 1.0, "l_wrist_flex_joint": 1.0, "l_wrist_roll_joint": 1.0}
MODEL_FREE_KEYS = ("model_free_steps", "model_free_eval_every", "eval_episodes", "full_budget")
METHODS: dict[str, Method] = {
    "async-mbmpo": Method(run_async, {"algo": "mbmpo"}, about="asynchronous MB-MPO"),
    "async-metrpo": Method(run_async, {"algo": "metrpo"}, about="asynchronous ME-TRPO"),
    "async-meppo": Method(run_async, {"algo": "meppo"}, about="asynchronous ME-PPO"),
    "async-mbmpo-ema0.9": Method(run_async, {"algo": "mbmpo", "ema_weight": 0.9},
                                 about="async MB-MPO, model early-stopping EMA weight 0.9"),
    "async-mbmpo-ema0.999": Method(run_async, {"algo": "mbmpo", "ema_weight": 0.999},
                                   about="async MB-MPO, model early-stopping EMA weight 0.999"),
    "async-mbmpo-kl0.01": Method(run_async, {"algo": "mbmpo", "max_kl": 0.01},
                                 about="async MB-MPO, the seed paper's trust region 0.01 "
                                       "(default 0.03)"),
    # The seed paper's ablations: model and policy learning in turns while the arm collects
    # (section 5.2, "partially asynchronous"), a new policy once per N = 5 trajectories (5.3).
    "partial-async-metrpo": Method(run_async, {"algo": "metrpo", "learning_order": "in_order"},
                                   about="ME-TRPO, model and policy learning in turns "
                                         "(E=50, G=5), collection asynchronous"),
    "partial-async-mbmpo": Method(run_async, {"algo": "mbmpo", "learning_order": "in_order"},
                                  about="MB-MPO, model and policy learning in turns (E=50, G=5)"),
    "batch-async-mbmpo": Method(run_async, {"algo": "mbmpo", "collection_batch": 5},
                                about="MB-MPO, a new policy once per 5 trajectories"),
    # The insertion tasks as they were before the torque-limit tuning of docs/results.md,
    # section 3 (the five light joints at 3, 3, 1, 1, 1 N·m instead of 1, 1, 0.2, 0.2, 0.1),
    # and that with reset noise 0.005 rad instead of 0.02 (uniform +- per joint).
    "async-mbmpo-old-limits": Method(
        run_async, {"algo": "mbmpo", "task_overrides": {"control.torque_limits_nm": OLD_LIMITS}},
        about="async MB-MPO, the insertion tasks' earlier torque limits 10, 10, 3, 3, 1, 1, 1 N·m"),
    "async-mbmpo-old-limits-noise0.005": Method(
        run_async, {"algo": "mbmpo", "task_overrides": {"control.torque_limits_nm": OLD_LIMITS,
                                                        "initial": {"noise_rad": 0.005}}},
        about="async MB-MPO, the earlier torque limits and reset noise 0.005 rad"),
    "seq-mbmpo": Method(run_sequential, {"algo": "mbmpo"},
                        about="sequential MB-MPO (N=5, E<=50, G=5), realtime pacing"),
    "sac": Method(run_model_free, {"algo": "sac"}, MODEL_FREE_KEYS, "SAC (stable-baselines3)"),
    "ppo": Method(run_model_free, {"algo": "ppo"}, MODEL_FREE_KEYS, "PPO (stable-baselines3)"),
}


# --- one cell -----------------------------------------------------------------------------------


def cell_folder(out: Path, task: str, method: str, seed: int) -> Path:
    return out / task / method / f"seed{seed}"


def machine_info() -> dict:
    import torch

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads_in_process": torch.get_num_threads()}


def first_success(rows: list[dict]) -> dict | None:
    return next((r for r in rows if r["success_rate"] >= SUCCESS_RATE), None)


def run_cell(cell: Cell) -> dict:
    """Run one cell from scratch into cell.folder and write its result.json; returns it."""
    from robot_app.runs import finite_or_null, read_metrics, write_json

    cell.folder.mkdir(parents=True)
    method = METHODS[cell.method]
    started = time.monotonic()
    outcome = method.run(cell, **method.params)
    wall = time.monotonic() - started
    rows = read_metrics(cell.folder, "eval")
    hit = first_success(rows)
    result = {
        "task": cell.task, "method": cell.method, "seed": cell.seed,
        "robot_time_to_success_s": hit["robot_time_s"] if hit else None,
        "env_steps_to_success": int(hit["env_steps"]) if hit else None,
        "trajectories": outcome["trajectories"], "env_steps": outcome["env_steps"],
        "robot_time_s": outcome["robot_time_s"],
        "budget_robot_time_s": outcome["budget_robot_time_s"],
        "stop_reason": outcome["stop_reason"],
        "final_median_distance_m": outcome["final"]["median_final_distance_m"],
        "final_success_rate": outcome["final"]["success_rate"],
        "final_evaluation": outcome["final"], "wall_s": wall,
        "curve": [[r["robot_time_s"], int(r["env_steps"]), r["final_distance_m"],
                   r["success_rate"]] for r in rows],
        "curve_columns": ["robot_time_s", "env_steps", "final_distance_m", "success_rate"],
        "config": outcome["config"], "settings": asdict(cell.settings),
        "machine": machine_info()}
    result = finite_or_null(result)  # strict JSON, and the same values in memory
    write_json(cell.folder / "result.json", result)  # written last: the cell's "done" mark
    return result


def describe(r: dict) -> str:
    reached = (f"success at {r['robot_time_to_success_s']:.0f} s robot time "
               f"({r['env_steps_to_success']} steps)" if r["robot_time_to_success_s"] is not None
               else "no success")
    d = r["final_median_distance_m"]
    return (f"{reached}; {r['trajectories']} trajectories, {r['robot_time_s']:.0f} s robot time; "
            f"final d {'-' if d is None else f'{d:.4f}'} m, "
            f"final success {r['final_success_rate'] or 0:.0%}; wall {r['wall_s']:.0f} s")


# --- the command line ---------------------------------------------------------------------------


# Time scale 2, not 10: at 10, 30 s of robot time is 3 s of wall time, less than the first
# MB-MPO policy step takes on 2 busy cores, and the async cell would end with no evaluation.
QUICK = {"tasks": ["reach"], "seeds": [0], "time_scale": 2.0, "budget_s": 30.0,
         "model_free_steps": 600, "model_free_eval_every": 200}
DEFAULTS = {"tasks": ["reach", "shape_matching", "lego_stacking"], "seeds": [0, 1, 2, 3],
            "time_scale": 1.0, "budget_s": 300.0, "model_free_steps": 30_000,
            "model_free_eval_every": 3000}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="methods:\n" + "\n".join(f"  {k:22s}{m.about}" for k, m in METHODS.items()))
    parser.add_argument("--tasks", nargs="+", help="default: all three")
    parser.add_argument("--methods", nargs="+", default=list(ISSUE_METHODS),
                        help=f"of: {', '.join(METHODS)} (default: {' '.join(ISSUE_METHODS)})")
    parser.add_argument("--seeds", type=int, nargs="+", help="default: 0 1 2 3")
    parser.add_argument("--budget-s", type=float, help="model-based robot-time budget (300)")
    parser.add_argument("--time-scale", type=float, help="robot s per wall s, realtime cells (1)")
    parser.add_argument("--eval-episodes", type=int, default=5,
                        help="deterministic episodes per evaluation during training")
    parser.add_argument("--out", type=Path, default=Path("results/grid"))
    parser.add_argument("--full-budget", action="store_true",
                        help="do not stop a cell at its first success: curves over the budget")
    parser.add_argument("--model-free-steps", type=int, help="env steps of sac/ppo (30000)")
    parser.add_argument("--model-free-eval-every", type=int, help="env steps (3000)")
    parser.add_argument("--aggregate-only", action="store_true",
                        help="summarise the result.json files under --out; run nothing")
    parser.add_argument("--quick", action="store_true",
                        help="smoke grid: reach, seed 0, time scale 2, 30 s, 600 model-free steps")
    args = parser.parse_args(argv)
    for key, default in DEFAULTS.items():  # --quick fills only what was not given
        if getattr(args, key) is None:
            setattr(args, key, QUICK[key] if args.quick else default)
    return args


def check_args(args: argparse.Namespace) -> str | None:
    """The one-line complaint about the command line, or None."""
    from robot_app.tasks import available_tasks

    tasks = available_tasks()
    for name in args.tasks:
        if name not in tasks:
            return f"unknown task {name!r}; known tasks: {', '.join(tasks)}"
    for name in args.methods:
        if name not in METHODS:
            return f"unknown method {name!r}; known methods: {', '.join(METHODS)}"
    if any(METHODS[m].run is run_model_free for m in args.methods) \
            and importlib.util.find_spec("stable_baselines3") is None:
        return ("methods sac and ppo need stable-baselines3: `.venv/bin/pip install -e .[test]` "
                "(or `pip install stable-baselines3`)")
    if min(args.budget_s, args.time_scale, args.eval_episodes, args.model_free_steps,
           args.model_free_eval_every) <= 0:
        return ("--budget-s, --time-scale, --eval-episodes, --model-free-steps and "
                "--model-free-eval-every must be > 0")
    return None


def check_settings(cells: list[Cell]) -> str | None:
    """A finished cell of this grid run with other settings: refuse rather than mix them."""
    from robot_app.runs import read_json

    for cell in cells:
        path = cell.folder / "result.json"
        if not path.exists():
            continue
        saved, now = read_json(path).get("settings", {}), asdict(cell.settings)
        diff = [k for k in METHODS[cell.method].settings_keys if saved.get(k) != now[k]]
        if diff:
            return (f"{path} was run with {', '.join(f'{k}={saved.get(k)}' for k in diff)}, this "
                    f"command asks {', '.join(f'{k}={now[k]}' for k in diff)}: use another "
                    f"--out, or delete that cell folder")
    return None


def run_grid(cells: list[Cell], failed: list[str]) -> None:
    """Every cell in turn: skip the finished, clear and rerun the interrupted, run the rest."""
    for cell in cells:
        name = f"{cell.task} {cell.method} seed {cell.seed}"
        if (cell.folder / "result.json").exists():
            print(f"{name}: skipped (result.json exists)", flush=True)
            continue
        note = ""
        if cell.folder.exists():
            shutil.rmtree(cell.folder)
            note = "interrupted earlier (no result.json): folder removed, rerun from scratch; "
        try:
            result = run_cell(cell)
        except Exception as exc:  # noqa: BLE001 - one failed cell must not stop the grid
            failed.append(name)
            print(f"{name}: {note}FAILED {type(exc).__name__}: {exc}\n{traceback.format_exc()}"
                  f"(its folder is left without result.json and will be rerun)", flush=True)
            continue
        print(f"{name}: {note}{describe(result)}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    problem = check_args(args)
    settings = Settings(args.budget_s, args.time_scale, args.eval_episodes, args.full_budget,
                        args.model_free_steps, args.model_free_eval_every)
    cells = [Cell(task, method, seed, cell_folder(args.out, task, method, seed), settings)
             for task in args.tasks for seed in args.seeds for method in args.methods]
    problem = problem or (None if args.aggregate_only else check_settings(cells))
    if problem:
        print(f"experiments.py: {problem}", file=sys.stderr)
        return 2
    failed: list[str] = []
    if cells and not args.aggregate_only:
        import torch

        torch.set_num_threads(TORCH_THREADS)
    try:
        run_grid([] if args.aggregate_only else cells, failed)
    except KeyboardInterrupt:
        print("\ninterrupted: the cell that was running has no result.json; run the same "
              "command again to go on (that cell restarts from scratch)", file=sys.stderr)
        return 130
    table = write_aggregate(args.out, list(METHODS), SUCCESS_RATE, list(ISSUE_METHODS))
    print(f"\n{table}\naggregate in {args.out}", flush=True)
    if failed:
        print(f"{len(failed)} cell(s) failed: {'; '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
