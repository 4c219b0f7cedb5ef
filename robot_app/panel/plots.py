"""What the panel shows of a run folder: its numbers and its learning curves (metrics/*.csv).

    plots = add_plots(client.gui)            # one uPlot per curve, in the client's GUI
    line = update_plots(plots, run_dir)      # redraw from the folder; the worker-rates line
    key = metrics_signature(run_dir)         # changes when a metrics file grows

A plot is sent to the browser as a whole, and uPlot redraws it whole: the panel redraws only
when the metrics changed, and sends at most MAX_POINTS points per curve (evenly thinned, the
newest kept), so a long run costs the page no more than a short one.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from robot_app.runs import read_metrics


def numbers(p: dict) -> str:
    def shown(value, spec):
        return "-" if value != value else format(value, spec)

    return (f"robot time {p['robot_time_s']:.1f} s, {p['trajectories']} trajectories  \n"
            f"last final distance {shown(p['last_final_distance_m'], '.4f')} m, "
            f"return {shown(p['last_return'], '.1f')}  \n"
            f"model v{p['model_version']} (loss {shown(p['model_val_loss'], '.3f')}), "
            f"policy v{p['policy_version']}  \n"
            f"staleness: data {shown(p['data_staleness'], '.0f')}, "
            f"policy {shown(p['policy_staleness'], '.0f')}  \n"
            f"eval: {shown(p['eval_success_rate'], '.0%')} success, "
            f"{shown(p['eval_final_distance_m'], '.4f')} m")


PLOTS = {  # name: (title, x key, [y keys], stream)
    "distance": ("final distance (m) vs robot time (s)", "total_robot_time_s",
                 ["final_distance_m"], "data"),
    "return": ("return vs robot time (s)", "total_robot_time_s", ["return"], "data"),
    "eval": ("evaluation: final distance (m) vs robot time (s)", "robot_time_s",
             ["final_distance_m", "success_rate"], "eval"),
    "model": ("model validation loss vs model version", "version", ["val_loss"], "model"),
    "policy": ("policy: staleness (model versions) vs policy version", "version",
               ["staleness", "step_s"], "policy"),
    "safety": ("safety per trajectory: steps changed / zeroed", "total_robot_time_s",
               ["safety_events", "safety_zeroed"], "data"),
}


def add_plots(gui) -> dict:
    from viser import uplot

    plots = {}
    for name, (title, x, ys, _) in PLOTS.items():
        data = tuple(np.zeros(1) for _ in range(1 + len(ys)))
        series = (uplot.Series(label=x),) + tuple(
            uplot.Series(label=y, stroke=color, width=2)
            for y, color in zip(ys, ("#1f77b4", "#d62728")))
        plots[name] = gui.add_uplot(data, series, title=title, aspect=2.0,
                                    scales={"x": {"time": False}, "y": {"auto": True}})
    return plots


RATE_WINDOW_S = 30.0  # worker rates over the last half minute of records
MAX_POINTS = 300  # per curve sent to the browser


def metrics_signature(folder: Path) -> tuple:
    """(name, size) of every metrics file of the run folder: equal while nothing was added."""
    try:
        return tuple(sorted((f.name, f.stat().st_size) for f in (folder / "metrics").glob("*.csv")))
    except OSError:  # a folder being removed
        return ()


def _thinned(rows: list) -> list:
    if len(rows) <= MAX_POINTS:
        return rows
    step = len(rows) / MAX_POINTS
    keep = sorted({int(i * step) for i in range(MAX_POINTS)} | {len(rows) - 1})
    return [rows[i] for i in keep]


def update_plots(plots: dict, folder: Path) -> str:
    """Redraw the curves from the run folder's metrics; returns the worker-rates line."""
    cache: dict[str, list[dict]] = {}
    for name, (_, x, ys, stream) in PLOTS.items():
        rows = cache.setdefault(stream, read_metrics(folder, stream))
        rows = _thinned([r for r in rows if isinstance(r.get(x), float)])
        if not rows:
            continue
        arrays = [np.array([r[x] for r in rows])] + [
            np.array([r.get(y, np.nan) if isinstance(r.get(y), float) else np.nan for r in rows])
            for y in ys]
        plots[name].data = tuple(arrays)
    now = time.time()

    def rate(stream: str) -> float:
        recent = [r for r in cache.get(stream) or read_metrics(folder, stream)
                  if isinstance(r.get("wall_time"), float) and now - r["wall_time"] <= RATE_WINDOW_S]
        return len(recent) / RATE_WINDOW_S

    return (f"rates (last {RATE_WINDOW_S:.0f} s): data {60 * rate('data'):.1f} trajectories/min, "
            f"model {rate('model'):.1f} epochs/s, policy {rate('policy'):.2f} steps/s")
