"""The experiment grid: (task x method x seed) cells run one after another, one result.json
per cell, then the aggregate.

Every cell writes its run folder OUT/<task>/<method>/seed<N>/ (config.json, status.json,
metrics/eval.csv, checkpoints/) and, once it has finished, result.json there. Re-running the
same grid skips every cell that has a result.json; a cell folder without one was interrupted
and is removed and run again from scratch. Model-based methods run at realtime pacing
(Settings.time_scale robot seconds per wall second) up to Settings.budget_s of training robot
time; model-free ones (stable-baselines3) run at fast pacing for Settings.model_free_steps env
steps, their robot time being env steps x control period. After the grid every result.json
under OUT is summarised in OUT/aggregate.json, OUT/aggregate.md, OUT/curves_<task>.png and
OUT/time_to_success.png (robot_app.experiments.report).

run_experiment_grid returns the exit status: 0; 1 when a cell failed (its folder is left to
rerun); 130 on Ctrl-C (the running cell restarts). A bad request (unknown task or method, a
value <= 0, a finished cell of OUT run with other settings) raises ConfigError before any cell
runs.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import shutil
import sys
import time
import traceback
from dataclasses import asdict
from pathlib import Path

from robot_app.errors import ConfigError
from robot_app.experiments.cell import SUCCESS_RATE, Cell, Settings, cell_folder
from robot_app.experiments.methods import ISSUE_METHODS, METHODS
from robot_app.experiments.model_free import run_model_free
from robot_app.experiments.report import write_aggregate

# Torch threads of the cells that run in this process (sequential, model-free), as the async
# workers have (AsyncConfig.torch_threads): two OpenMP threads on a shared 2-core machine slow
# SAC's updates 5-8x as soon as another process is busy.
TORCH_THREADS = 1
# Time scale 2, not 10: at 10, 30 s of robot time is 3 s of wall time, less than the first
# MB-MPO policy step takes on 2 busy cores, and the async cell would end with no evaluation.
QUICK = {"tasks": ["reach"], "seeds": [0], "time_scale": 2.0, "budget_s": 30.0,
         "model_free_steps": 600, "model_free_eval_every": 200}
# Issue 16's grid: seeds 0-9 per task; 600 s of robot time covers its worst-seed targets
# (reach 5 min, the insertions 10 min) with the physical resets counted.
DEFAULTS = {"tasks": ["reach", "shape_matching", "lego_stacking"], "seeds": list(range(10)),
            "time_scale": 1.0, "budget_s": 600.0, "model_free_steps": 30_000,
            "model_free_eval_every": 3000}


def machine_info() -> dict:
    import torch

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads_in_process": torch.get_num_threads()}


def first_success(rows: list[dict], success_rate: float = SUCCESS_RATE) -> dict | None:
    """The first eval row that meets a cell's criterion (its config's success_rate)."""
    from robot_app.learning.telemetry import evaluation_passes

    return next((r for r in rows if evaluation_passes(r, success_rate)), None)


def run_cell(cell: Cell) -> dict:
    """Run one cell from scratch into cell.folder and write its result.json; returns it."""
    from robot_app.runs import finite_or_null, read_metrics, write_json

    cell.folder.mkdir(parents=True)
    method = METHODS[cell.method]
    started = time.monotonic()
    outcome = method.run(cell, **method.params)
    wall = time.monotonic() - started
    rows = read_metrics(cell.folder, "eval")
    hit = first_success(rows, outcome["config"].get("success_rate", SUCCESS_RATE))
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


def check_request(tasks: list[str], methods: list[str], settings: Settings) -> str | None:
    """The one-line complaint about the grid asked for, or None."""
    from robot_app.tasks import available_tasks

    known = available_tasks()
    for name in tasks:
        if name not in known:
            return f"unknown task {name!r}; known tasks: {', '.join(known)}"
    for name in methods:
        if name not in METHODS:
            return f"unknown method {name!r}; known methods: {', '.join(METHODS)}"
    if any(METHODS[m].run is run_model_free for m in methods) \
            and importlib.util.find_spec("stable_baselines3") is None:
        return ("methods sac and ppo need stable-baselines3: `.venv/bin/pip install -e .[test]` "
                "(or `pip install stable-baselines3`)")
    if min(settings.budget_s, settings.time_scale, settings.eval_episodes,
           settings.model_free_steps, settings.model_free_eval_every) <= 0:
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


def write_report(out: Path) -> str:
    """aggregate.json / .md and the plots of every result.json under out; the Markdown table."""
    return write_aggregate(out, list(METHODS), SUCCESS_RATE, list(ISSUE_METHODS))


def run_experiment_grid(out: Path, tasks: list[str], methods: list[str], seeds: list[int],
                        settings: Settings, aggregate_only: bool = False) -> int:
    """Run the grid into out (resumable, see the module docstring) and write the aggregate;
    aggregate_only: run nothing. Returns the exit status; raises ConfigError on a bad request."""
    cells = [Cell(task, method, seed, cell_folder(out, task, method, seed), settings)
             for task in tasks for seed in seeds for method in methods]
    problem = check_request(tasks, methods, settings)
    problem = problem or (None if aggregate_only else check_settings(cells))
    if problem:
        raise ConfigError(problem)
    failed: list[str] = []
    if cells and not aggregate_only:
        import torch

        torch.set_num_threads(TORCH_THREADS)
    try:
        run_grid([] if aggregate_only else cells, failed)
    except KeyboardInterrupt:
        print("\ninterrupted: the cell that was running has no result.json; run the same "
              "command again to go on (that cell restarts from scratch)", file=sys.stderr)
        return 130
    print(f"\n{write_report(out)}\naggregate in {out}", flush=True)
    if failed:
        print(f"{len(failed)} cell(s) failed: {'; '.join(failed)}", file=sys.stderr)
        return 1
    return 0
