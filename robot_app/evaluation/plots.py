"""The learning curves of a run folder (its metrics/*.csv streams) as one PNG."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from robot_app.evaluation.run_policy import read_run_config
from robot_app.runs import RunError, run_task

PLOT_NAME = "learning_curves.png"


# --- 3. learning curves ------------------------------------------------------------------------


def _read_csv(file: Path) -> list[dict]:
    if not file.exists():
        return []
    with file.open(newline="") as handle:
        return [{k: _number(v) for k, v in row.items() if k is not None}
                for row in csv.DictReader(handle)]


def _number(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


def _series(rows: list[dict], x_keys: tuple[str, ...], y_key: str):
    """(x, y) float arrays of the rows having a finite y and x (the first x key present)."""
    x_key = next((k for k in x_keys if rows and k in rows[0]), None)
    if x_key is None or not rows or y_key not in rows[0]:
        return None
    pairs = [(r.get(x_key), r.get(y_key)) for r in rows]
    pairs = [(x, y) for x, y in pairs if isinstance(x, float) and isinstance(y, float)
             and math.isfinite(x) and math.isfinite(y)]
    if not pairs:
        return None
    x, y = np.array(pairs, dtype=float).T
    return x, y


def _threshold(run_dir: Path, config: dict) -> float | None:
    try:
        return float(run_task(run_dir, config["task"]).success_threshold_m)
    except Exception:  # noqa: BLE001 - the plot does without the line
        return None


def plot_learning_curves(run_dir: str | Path, path: str | Path) -> dict:
    """A PNG of the run's learning curves (matplotlib's Agg canvas; no pyplot, no display).

    Async runs (metrics/<stream>.csv): final distance per trajectory and the evaluations'
    median vs the run's robot time, with the task's success threshold; evaluation success rate;
    return per trajectory; model validation loss vs model version; data staleness (policy
    versions behind, per trajectory) and policy staleness (model versions behind, per policy
    step). Sequential runs (metrics/sequential.csv, or metrics.csv at the run root): the same
    per iteration. Panels whose stream or columns are missing are skipped.

    Returns {"path", "panels", "missing"}. Raises RunError when the folder holds no metrics.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dir, path = Path(run_dir), Path(path)
    mode, config, _ = read_run_config(run_dir)
    threshold = _threshold(run_dir, config)
    metrics = run_dir / "metrics"
    streams = {name: _read_csv(metrics / f"{name}.csv")
               for name in ("data", "model", "policy", "eval", "sequential")}
    if not streams["sequential"]:
        streams["sequential"] = _read_csv(run_dir / "metrics.csv")
    drawn = [p for p in _panels(streams) if any(s is not None for _, s, _ in p[3])]
    expected = ("sequential",) if mode == "sequential" else ("data", "model", "policy", "eval")
    missing = [name for name in expected if not streams[name]]
    if not drawn:
        raise RunError(f"{run_dir} has no metrics to plot (looked for metrics/data.csv, "
                       f"model.csv, policy.csv, eval.csv, sequential.csv and metrics.csv): "
                       f"the run recorded nothing yet")
    cols = 2 if len(drawn) > 1 else 1
    rows = math.ceil(len(drawn) / cols)
    figure = Figure(figsize=(6.0 * cols, 3.4 * rows + 0.5), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    figure.suptitle(f"{run_dir.name}  ({config.get('task', '?')}, {mode})")
    for index, panel in enumerate(drawn):
        _draw(figure.add_subplot(rows, cols, index + 1), panel, threshold)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    figure.savefig(tmp, format="png")
    os.replace(tmp, path)
    return {"path": str(path), "panels": [p[0] for p in drawn], "missing": missing}


def _panels(streams: dict[str, list[dict]]) -> list[tuple]:
    """Every panel: (title, x label, y label, [(label, (x, y) or None, style)], threshold line?,
    log y?), for async streams and sequential rows alike (absent series are None)."""
    data, model, policy, evals, seq = (streams[k] for k in
                                       ("data", "model", "policy", "eval", "sequential"))
    robot_time = ("total_robot_time_s", "robot_time_s")
    panels = []
    distance = [("per trajectory", _series(data, robot_time, "final_distance_m"), "dots"),
                ("evaluation (median)", _series(evals, ("robot_time_s",), "final_distance_m"),
                 "line"),
                ("training (median per iteration)",
                 _series(seq, ("robot_time_s",), "final_distance_m"), "line"),
                ("evaluation (median)", _series(seq, ("robot_time_s",), "eval_final_distance_m"),
                 "line")]
    panels.append(("final distance", "training robot time (s)", "final distance (m)", distance,
                   True, True))
    success = [("evaluation", _series(evals, ("robot_time_s",), "success_rate"), "line"),
               ("training", _series(seq, ("robot_time_s",), "success_rate"), "line"),
               ("evaluation", _series(seq, ("robot_time_s",), "eval_success_rate"), "line")]
    panels.append(("success rate", "training robot time (s)", "success rate", success,
                   False, False))
    returns = [("per trajectory", _series(data, robot_time, "return"), "dots"),
               ("evaluation (mean)", _series(evals, ("robot_time_s",), "return"), "line"),
               ("training (mean per iteration)", _series(seq, ("robot_time_s",), "mean_return"),
                "line")]
    panels.append(("return", "training robot time (s)", "episode return", returns, False, False))
    losses = [("ensemble (mean over members)", _series(model, ("version",), "val_loss"), "line")]
    panels.append(("model validation loss", "model version", "validation loss", losses,
                   False, True))
    if seq:
        panels.append(("model validation loss", "iteration", "validation loss",
                       [("after fitting", _series(seq, ("iteration",), "model_val_loss"),
                         "line")], False, True))
    panels.append(("data staleness", "training robot time (s)", "policy versions behind",
                   [("per trajectory", _series(data, robot_time, "staleness"), "dots")],
                   False, False))
    panels.append(("policy staleness", "policy version", "model versions behind",
                   [("per policy step", _series(policy, ("version",), "staleness"), "line")],
                   False, False))
    return panels


def _draw(axes, panel: tuple, threshold: float | None) -> None:
    """One panel of _panels on `axes`."""
    title, xlabel, ylabel, series, with_threshold, log_y = panel
    positive = True
    for label, xy, style in series:
        if xy is None:
            continue
        x, y = xy
        positive &= bool(np.all(y > 0))
        if style == "dots":
            axes.plot(x, y, ".", markersize=4, alpha=0.5, label=label)
        else:
            axes.plot(x, y, "-o", markersize=3, linewidth=1.5, label=label)
    if with_threshold and threshold is not None:
        axes.axhline(threshold, color="tab:red", linestyle="--", linewidth=1,
                     label=f"success threshold {threshold:g} m")
    if log_y and positive:
        axes.set_yscale("log")
    if title == "success rate":
        axes.set_ylim(-0.05, 1.05)
    axes.set_title(title)
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=8)
