"""Per-seed report of a set of run folders: each seed, the worst seed, and their curves.

    rows = [seed_row(run) for run in runs]          # one run folder each (async or sequential)
    summary = summarise(rows)                       # median and worst time to the pass, ...
    print(seeds_markdown(rows, summary))
    plot_seed_curves(rows, "curves.png")            # median and min-max band over the seeds

On the command line: `robot-app experiments seeds RUN [RUN ...] [--curves PNG] [--json]`.

Why: a skill is judged by its worst seed, not by a median (issue 16), and docs/results.md gives
every seed. This reads only what a run leaves in its folder, so it reports runs made any way
(`robot-app run`, `bash scripts/run.sh`, the panel, a grid cell):

- the robot time to the pass: status.json's success_robot_time_s (training robot time of the
  first evaluation that passed, resets included; s), None when no evaluation passed;
- the resets and trajectories up to it: metrics/data.csv (every session's rows);
- the delivered policy (success.pt, else best.pt, else policy.pt: learning.delivery) and, when
  `robot-app eval RUN --episodes N` has measured that very checkpoint, its success rate and
  final distances (eval/eval.json); a check of another checkpoint is not counted for it;
- the curve: metrics/eval.csv's median final distance against training robot time.

A seed that never passed counts as slower than every seed that did (its time is "not in S s",
S the robot time it ran), so the worst seed and the median are never flattered by leaving it
out.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import asdict, dataclass, field
from pathlib import Path

from robot_app.errors import ConfigError


@dataclass
class SeedRow:
    """One run folder's figures (times in s of training robot time, distances in m)."""

    run_dir: str
    task: str
    mode: str
    seed: int | None
    state: str
    robot_time_s: float  # what the run spent in all (resets included)
    time_to_pass_s: float | None  # None: no evaluation passed
    resets_to_pass_s: float  # reset robot time up to the pass (or to the end)
    trajectories_to_pass: int
    delivered: str  # the checkpoint's file name
    # the delivered checkpoint's own check (`robot-app eval RUN`), None when it has none
    check_episodes: int | None = None
    check_success_rate: float | None = None
    check_median_distance_m: float | None = None
    check_worst_distance_m: float | None = None
    # the eval.csv curve: (training robot time s, median final distance m) per evaluation
    curve: list[tuple[float, float]] = field(default_factory=list)


def seed_row(run_dir: str | Path) -> SeedRow:
    """The figures of one run folder (see the module doc). RunError when it is no run folder."""
    from robot_app.evaluation.run_policy import read_run_config
    from robot_app.learning.delivery import delivered_policy_path
    from robot_app.runs import read_json, read_metrics, run_summary

    run_dir = Path(run_dir)
    summary = run_summary(run_dir)  # RunError for a folder without config.json
    mode, config, _ = read_run_config(run_dir)
    data = [r for r in read_metrics(run_dir, "data") if isinstance(r.get("steps"), float)]
    passed_at = summary.get("success_robot_time_s")
    upto = [r for r in data if passed_at is None
            or _total_robot_time(r) <= passed_at + 1e-6]
    delivered = delivered_policy_path(run_dir)
    row = SeedRow(run_dir=str(run_dir), task=str(summary.get("task")), mode=str(mode),
                  seed=config.get("seed"), state=str(summary["state"]),
                  robot_time_s=float(summary.get("robot_time_s") or
                                     (_total_robot_time(data[-1]) if data else 0.0)),
                  time_to_pass_s=passed_at, delivered=delivered.name,
                  resets_to_pass_s=float(sum(_number(r.get("reset_robot_time_s"))
                                             for r in upto)),
                  trajectories_to_pass=len(upto))
    check = run_dir / "eval" / "eval.json"
    if check.exists():
        report = read_json(check)
        same = Path(str(report.get("checkpoint", ""))).name == delivered.name
        distances = [d for d in report.get("final_distances_m") or []
                     if isinstance(d, (int, float))]
        rate = report.get("success_rate")
        # the policy alone, as delivered; a report without its figures (hand-edited, cut
        # short) counts as no check rather than failing the whole table
        if same and not report.get("planner") and distances and isinstance(rate, (int, float)):
            row.check_episodes = len(distances)
            row.check_success_rate = float(rate)
            row.check_median_distance_m = float(statistics.median(distances))
            row.check_worst_distance_m = float(max(distances))
    row.curve = [(float(r["robot_time_s"]), float(r["final_distance_m"]))
                 for r in read_metrics(run_dir, "eval")
                 if isinstance(r.get("robot_time_s"), float)
                 and isinstance(r.get("final_distance_m"), float)
                 and math.isfinite(r["final_distance_m"])]
    return row


def _number(value) -> float:
    """A metrics cell as read_metrics gives it: its float, or 0 for an empty or text cell."""
    return float(value) if isinstance(value, float) and math.isfinite(value) else 0.0


def _total_robot_time(row: dict) -> float:
    """A data.csv row's cumulative training robot time (s; older runs: robot_time_s)."""
    value = row.get("total_robot_time_s")
    return value if isinstance(value, float) else _number(row.get("robot_time_s"))


def summarise(rows: list[SeedRow]) -> dict:
    """Over the seeds: how many passed, the median and worst time to the pass (a seed that did
    not pass counts as infinitely slow: the median is None when half or more did not pass, the
    worst None when any did not), the slowest seed, and the delivered checks (min, mean, how
    many seeds were checked)."""
    if not rows:
        raise ConfigError("no run folders to report")
    tasks = sorted({r.task for r in rows})
    if len(tasks) > 1:
        raise ConfigError(f"the runs are of several tasks ({', '.join(tasks)}): report one task "
                          f"at a time, since each has its own threshold and targets")
    times = [math.inf if r.time_to_pass_s is None else r.time_to_pass_s for r in rows]
    median = statistics.median(times)
    slowest = max(rows, key=lambda r: (math.inf if r.time_to_pass_s is None
                                       else r.time_to_pass_s, r.robot_time_s))
    checked = [r.check_success_rate for r in rows if r.check_success_rate is not None]
    return {"task": tasks[0], "seeds": len(rows),
            "passed": sum(r.time_to_pass_s is not None for r in rows),
            "median_time_to_pass_s": None if math.isinf(median) else float(median),
            "worst_time_to_pass_s": None if math.isinf(max(times)) else float(max(times)),
            "slowest_seed": slowest.seed, "slowest_run": slowest.run_dir,
            "checked": len(checked),
            "delivered_min_success_rate": min(checked) if checked else None,
            "delivered_mean_success_rate": statistics.fmean(checked) if checked else None}


def seeds_markdown(rows: list[SeedRow], summary: dict) -> str:
    """The per-seed table, then the summary line."""
    header = ("| seed | robot time to the pass (resets included) | of it resets | trajectories "
              "| delivered | its check | median / worst final distance | run |")
    lines = [header, "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r.seed is None, r.seed or 0, r.run_dir)):
        time = (f"{r.time_to_pass_s:.1f} s" if r.time_to_pass_s is not None
                else f"no pass in {r.robot_time_s:.0f} s")
        check = (f"**{r.check_success_rate:.0%}** of {r.check_episodes}"
                 if r.check_episodes else "not checked")
        distance = (f"{r.check_median_distance_m * 1e3:.1f} / "
                    f"{r.check_worst_distance_m * 1e3:.1f} mm" if r.check_episodes else "-")
        lines.append(f"| {r.seed} | {time} | {r.resets_to_pass_s:.1f} s | "
                     f"{r.trajectories_to_pass} | {r.delivered} | {check} | {distance} | "
                     f"{Path(r.run_dir).name} |")
    s = summary
    median = ("not reached (half or more did not pass)" if s["median_time_to_pass_s"] is None
              else f"{s['median_time_to_pass_s']:.1f} s")
    worst = (f"{s['worst_time_to_pass_s']:.1f} s" if s["worst_time_to_pass_s"] is not None
             else "no pass")
    lines.append("")
    lines.append(f"{s['task']}: {s['passed']} of {s['seeds']} seeds passed; median time to the "
                 f"pass {median}; worst {worst} (seed {s['slowest_seed']})")
    if s["checked"]:
        lines.append(f"delivered policies checked on {s['checked']} of {s['seeds']} seeds: "
                     f"worst {s['delivered_min_success_rate']:.0%}, mean "
                     f"{s['delivered_mean_success_rate']:.1%}")
    unchecked = [r for r in rows if not r.check_episodes]
    if unchecked:
        lines.append("not checked: " + ", ".join(f"seed {r.seed}" for r in unchecked)
                     + " (`robot-app eval RUN --episodes 50 --no-video --no-plot` checks the "
                       "delivered policy)")
    return "\n".join(lines)


def plot_seed_curves(rows: list[SeedRow], path: str | Path, label: str | None = None) -> Path:
    """The evaluations' median final distance against training robot time: the median over the
    seeds and their min-max band (experiments.report.plot_curves, one method), and the task's
    threshold. ConfigError when no run has an evaluation."""
    from robot_app.experiments.report import plot_curves

    task = summarise(rows)["task"]
    with_curves = [r for r in rows if r.curve]
    if not with_curves:
        raise ConfigError("none of the runs has an evaluation in metrics/eval.csv to plot")
    name = label or f"{with_curves[0].mode}"
    results = [{"task": task, "method": name, "curve": [[t, 0, d, 0.0] for t, d in r.curve]}
               for r in with_curves]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(results, task, path, [name], [name])
    return path


def report_seeds(runs: list[str | Path]) -> tuple[list[SeedRow], dict]:
    """(rows, summary) of the run folders; ConfigError for none, or runs of several tasks."""
    rows = [seed_row(run) for run in runs]
    return rows, summarise(rows)


def rows_as_dicts(rows: list[SeedRow]) -> list[dict]:
    return [asdict(r) for r in rows]
