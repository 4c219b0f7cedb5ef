"""The experiment grid's aggregate: the table (JSON and Markdown) and the plots, from the
result.json files that robot_app.experiments.grid writes (see its docstring).

    write_aggregate(out, known_methods, success_rate, main_methods) -> the Markdown table

Plots: curves_<task>.png and time_to_success.png show the main methods (the issue's
comparison); every other method (ablations, tuning variants) goes into
curves_<task>_ablations.png and time_to_success_ablations.png, beside the reference method
(the first main one, async MB-MPO), so that neither plot has more lines than colours.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np


def load_results(out: Path) -> list[dict]:
    from robot_app.runs import read_json

    results = []
    for path in sorted(out.glob("*/*/seed*/result.json")):
        result = read_json(path)
        result["policy_steps_per_robot_s"] = _policy_steps_per_robot_s(path.parent, result)
        results.append(result)
    return results


def _policy_steps_per_robot_s(folder: Path, result: dict) -> float | None:
    """Policy steps the cell's policy worker took per second of training robot time (async
    cells: one row of metrics/policy.csv per step); None for the others."""
    from robot_app.runs import read_json

    config, policy = folder / "config.json", folder / "metrics" / "policy.csv"
    if not (config.exists() and policy.exists()) or read_json(config).get("mode") != "async":
        return None
    with policy.open() as handle:
        steps = sum(1 for _ in handle) - 1  # the header
    robot_time = result.get("robot_time_s") or 0.0
    return steps / robot_time if robot_time > 0 else None


def _median_or_none(values: list[float]) -> float | None:
    """Median with failures as inf: None ("not reached") when half or more are inf."""
    if not values:
        return None
    m = statistics.median(values)
    return None if math.isinf(m) else float(m)


def method_order(names, known: list[str]) -> list[str]:
    """The registry's order (known), then any other method found in OUT."""
    names = set(names)
    return [m for m in known if m in names] + sorted(names - set(known))


def aggregate(results: list[dict], known: list[str]) -> dict:
    order = method_order((r["method"] for r in results), known)
    table: dict = {}
    for task in sorted({r["task"] for r in results}):
        table[task] = {}
        for method in order:
            rows = sorted((r for r in results if r["task"] == task and r["method"] == method),
                          key=lambda r: r["seed"])
            if not rows:
                continue
            inf = math.inf
            times = [r["robot_time_to_success_s"] for r in rows]
            steps = [r["env_steps_to_success"] for r in rows]
            distances = [r["final_median_distance_m"] for r in rows
                         if r["final_median_distance_m"] is not None]
            rates = [r["policy_steps_per_robot_s"] for r in rows
                     if r.get("policy_steps_per_robot_s") is not None]
            table[task][method] = {
                "seeds": [r["seed"] for r in rows], "succeeded": sum(t is not None for t in times),
                "median_robot_time_to_success_s": _median_or_none(
                    [inf if t is None else t for t in times]),
                "median_env_steps_to_success": _median_or_none(
                    [inf if n is None else n for n in steps]),
                "median_final_distance_m": statistics.median(distances) if distances else None,
                "median_policy_steps_per_robot_s": statistics.median(rates) if rates else None,
                "robot_time_to_success_s": times, "env_steps_to_success": steps,
                "final_median_distance_m": [r["final_median_distance_m"] for r in rows],
                "budget_robot_time_s": [r["budget_robot_time_s"] for r in rows]}
    return table


def aggregate_markdown(table: dict, success_rate: float) -> str:
    def show(value, fmt: str) -> str:
        return "not reached" if value is None else format(value, fmt)

    lines = ["# Experiment grid", "",
             f"Success: the first evaluation with >= {success_rate:.0%} of its episodes (or the "
             "task file's pass_rate where it asks for more: shape matching 95 %) below "
             "the task's threshold less the pass margin (a run's pass_margin; its eval.csv's "
             "pass_rate, or the success rate in a run from before the margin). Medians over "
             "seeds; a seed that never succeeded counts as infinite (\"not reached\" when half "
             "or more did not); per seed, - is not reached. Final distance: median over 10 "
             "deterministic episodes of the final policy, then over seeds. Policy steps per "
             "robot s: the async policy worker's steps per second of training robot time "
             "(its computation per sample), median over seeds.", ""]
    for task, methods in table.items():
        lines += [f"## {task}", "", "| method | seeds succeeded / seeds | robot s to success "
                  "per seed | median robot s to success | median env steps to success | median "
                  "final distance (m) | policy steps per robot s |",
                  "|---|---|---|---|---|---|---|"]
        for method, a in methods.items():
            d, rate = a["median_final_distance_m"], a["median_policy_steps_per_robot_s"]
            per_seed = ", ".join("-" if t is None else f"{t:.0f}"
                                 for t in a["robot_time_to_success_s"])
            lines.append(f"| {method} | {a['succeeded']} / {len(a['seeds'])} | {per_seed} | "
                         f"{show(a['median_robot_time_to_success_s'], '.0f')} | "
                         f"{show(a['median_env_steps_to_success'], '.0f')} | "
                         f"{'-' if d is None else f'{d:.4f}'} | "
                         f"{'-' if rate is None else f'{rate:.2f}'} |")
        lines.append("")
    return "\n".join(lines)


def _colours(methods, known: list[str]) -> dict[str, tuple]:
    import matplotlib

    palette = matplotlib.colormaps["tab10"]
    return {m: palette((known.index(m) if m in known else len(known) + i) % 10)
            for i, m in enumerate(methods)}


def _step_values(curve: list, grid: np.ndarray) -> np.ndarray:
    """The distance the latest evaluation at or before each grid time saw (NaN before the first;
    after the last, a stopped seed keeps its last value)."""
    times = np.array([p[0] for p in curve])
    values = np.array([p[2] for p in curve])
    index = np.searchsorted(times, grid, side="right") - 1
    return np.where(index >= 0, values[np.clip(index, 0, None)], np.nan)


def plot_curves(results: list[dict], task: str, path: Path, known: list[str],
                methods: list[str]) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter

    from robot_app.tasks import load_task

    rows = [r for r in results if r["task"] == task and r["curve"]]
    colours = _colours(methods, methods)  # distinct colours within the plot
    fig, ax = plt.subplots(figsize=(8, 5), dpi=100)
    for method in methods:
        curves = [r["curve"] for r in rows if r["method"] == method]
        if not curves:
            continue
        start = max(min(c[0][0] for c in curves), 1e-2)
        grid = np.geomspace(start, max(max(c[-1][0] for c in curves), start * 1.01), 200)
        values = np.array([_step_values(c, grid) for c in curves])
        known = ~np.isnan(values).all(axis=0)
        grid, values = grid[known], np.maximum(values[:, known], 1e-6)
        ax.fill_between(grid, np.nanmin(values, 0), np.nanmax(values, 0), step="post",
                        color=colours[method], alpha=0.2, linewidth=0)
        ax.step(grid, np.nanmedian(values, 0), where="post", color=colours[method],
                label=f"{method} ({len(curves)} seeds)")
    ax.axhline(load_task(task).success_threshold_m, color="k", linestyle="--", linewidth=1,
               label="success threshold")
    ax.set(xscale="log", yscale="log", xlabel="training robot time (s)",
           ylabel="evaluation: median final distance (m)",
           title=f"{task}: median over seeds, band min-max")
    for which in (ax.xaxis.set_major_formatter, ax.xaxis.set_minor_formatter):
        which(LogFormatter(labelOnlyBase=False, minor_thresholds=(1, 0.4)))  # 30, not 3x10^1
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_time_to_success(table: dict, path: Path, methods: list[str]) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter

    table = {task: {m: cells[m] for m in methods if m in cells} for task, cells in table.items()}
    table = {task: cells for task, cells in table.items() if cells}
    colours = _colours(methods, methods)
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(8, 5), dpi=100)
    labelled: set[str] = set()
    for t, (task, cells) in enumerate(table.items()):
        for k, method in enumerate(methods):
            if method not in cells:
                continue
            a, x = cells[method], t - 0.4 + (k + 0.5) * width
            median = a["median_robot_time_to_success_s"]
            label = None if method in labelled else method
            labelled.add(method)
            if median is not None:
                ax.bar(x, median, width * 0.9, color=colours[method], label=label)
            else:  # not reached: an empty hatched bar up to the budget
                ax.bar(x, max(a["budget_robot_time_s"]), width * 0.9, fill=False, hatch="//",
                       edgecolor=colours[method], label=label)
            for time_s, budget in zip(a["robot_time_to_success_s"], a["budget_robot_time_s"]):
                ax.plot(x, budget if time_s is None else time_s, "x" if time_s is None else "o",
                        color="k", markersize=4)
    ax.set_xticks(range(len(table)), list(table))
    ax.set(yscale="log", ylabel="training robot time to success (s)")
    ax.set_title("median over seeds (hatched: not reached, up to the budget)\n"
                 "seeds: o reached, x not reached (drawn at the budget)", fontsize=10)
    for which in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
        which(LogFormatter(labelOnlyBase=False, minor_thresholds=(1, 0.4)))
    ax.grid(True, axis="y", which="both", alpha=0.3)
    if labelled:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_groups(table: dict, main: list[str]) -> dict[str, list[str]]:
    """File name -> the methods it shows (in table order): the main methods, and the others
    beside the reference (main[0]) in *_ablations.png, where there are both."""
    plots: dict[str, list[str]] = {}

    def split(stem: str, methods: list[str]) -> None:
        ours = [m for m in methods if m in main]
        others = [m for m in methods if m not in main]
        plots[f"{stem}.png"] = ours or others  # a grid of ablations only: they are the main plot
        if ours and others:
            plots[f"{stem}_ablations.png"] = [m for m in methods if m == main[0] or m in others]

    for task, cells in table.items():
        split(f"curves_{task}", list(cells))
    split("time_to_success", list(dict.fromkeys(m for cells in table.values() for m in cells)))
    return plots


def write_aggregate(out: Path, known: list[str], success_rate: float,
                    main: list[str] | None = None) -> str:
    """Summarise every result.json under out into aggregate.json / .md and the plots; known:
    the harness's methods in registry order (table rows); main: the methods of the main plots
    (default: all)."""
    import matplotlib

    matplotlib.use("Agg")
    from robot_app.runs import write_json

    results = load_results(out)
    if not results:
        return f"no finished cell (result.json) under {out} yet"
    table = aggregate(results, known)
    plots = plot_groups(table, list(main or known))
    write_json(out / "aggregate.json", {"success_rate": success_rate, "cells": len(results),
                                        "tasks": table, "plots": plots})  # NaN/inf as null
    text = aggregate_markdown(table, success_rate)
    (out / "aggregate.md").write_text(text + "\n")
    for name, methods in plots.items():
        if name.startswith("curves_"):
            task = name.removeprefix("curves_").removesuffix(".png").removesuffix("_ablations")
            plot_curves(results, task, out / name, known, methods)
        else:
            plot_time_to_success(table, out / name, methods)
    return text
