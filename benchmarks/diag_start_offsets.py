"""Success of `robot-app eval` episodes by how far each one's start puts the object off its
target's axis.

    .venv/bin/python benchmarks/diag_start_offsets.py EVAL.json [EVAL.json ...]
        [--bins-mm 6 12 18] [--json FILE]

Each EVAL.json is what `robot-app eval RUN --json` printed (or the run's eval/eval.json): the
reset seed and the success of every episode. For each seed this draws the same start again on a
MuJoCo arm of the run's task (a teleport reset: the joint angles the evaluation's reset moved
to, PR2Env.reset(seed=...)), and measures how far the object's first point (the peg's tip on
shape matching, the brick's rim centre on lego stacking) is from its target across base z, in
mm: on the insertion tasks, off the hole's or the base brick's axis. It prints, per file and
over all files of one task, the episodes and successes in each bin (default: under 6, 6-12,
12-18 and beyond 18 mm), and the share of the starts beyond the middle edge. The same 50
`robot-app eval` starts serve every run of a task, so a policy that misses the far starts reads
lower there than on the in-run evaluator's draws (docs/results.md 0.20 item 3, 0.24, 0.25).

A diagnostic, not a speed benchmark: nothing in it depends on the CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_app.env import PR2Env  # noqa: E402
from robot_app.errors import ConfigError  # noqa: E402
from robot_app.kinematics import target_points  # noqa: E402
from robot_app.runs import TASK_COPY, read_run  # noqa: E402
from robot_app.tasks import Task, load_task  # noqa: E402
from robot_app.types import POINTS_SLICE  # noqa: E402

EXIT_BAD_INPUT = 2


class BadEvalFile(ValueError):
    """An EVAL.json this script cannot use; the message says why and what to do."""


def read_eval(path: Path) -> tuple[str, list[int], list[bool]]:
    """(task reference, reset seeds, successes) of one `robot-app eval --json` report. The task
    comes from the run folder's config.json when it is still there (a task given as a file
    path), else the report's task name."""
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise BadEvalFile(f"{path}: not a readable JSON file ({error}); pass the output of "
                          f"`robot-app eval RUN --json`") from error
    seeds, successes = report.get("seeds"), report.get("successes")
    if not isinstance(seeds, list) or not isinstance(successes, list) or not seeds \
            or len(seeds) != len(successes):
        raise BadEvalFile(f"{path}: needs lists 'seeds' and 'successes' of one length, as "
                          f"`robot-app eval RUN --json` writes them")
    task = report.get("task")
    run_dir = report.get("run_dir")
    if run_dir and (Path(run_dir) / "config.json").is_file():
        saved, _ = read_run(Path(run_dir))
        task = (saved.get("config") or {}).get("task", task)
        if (Path(run_dir) / TASK_COPY).is_file():  # the task the run trained on, byte for byte
            task = str(Path(run_dir) / TASK_COPY)
    if not task:
        raise BadEvalFile(f"{path}: names no task and no run folder with a config.json")
    return str(task), [int(s) for s in seeds], [bool(s) for s in successes]


def start_offsets_mm(task: Task, seeds: list[int]) -> dict[int, float]:
    """Per reset seed: the first object point's distance from its target across base z at the
    start (mm), with the evaluation's reset noise (the task's noise_rad)."""
    target_xy = target_points(task)[0, :2]
    env = PR2Env(task, pacing="fast", reset_mode="teleport")
    try:
        offsets = {}
        for seed in dict.fromkeys(seeds):  # each seed once, in order
            obs, _ = env.reset(seed=seed)
            tip_xy = obs[POINTS_SLICE][:2]
            offsets[seed] = 1000.0 * float(np.linalg.norm(tip_xy - target_xy))
        return offsets
    finally:
        env.close()


def binned(offsets_mm: list[float], successes: list[bool], edges_mm: list[float]) -> list[dict]:
    """Episodes and successes per bin [edge_i, edge_i+1) (mm), from 0 to infinity."""
    bounds = [0.0, *edges_mm, float("inf")]
    index = np.searchsorted(np.asarray(edges_mm), np.asarray(offsets_mm), side="right")
    rows = []
    for i in range(len(bounds) - 1):
        mask = index == i
        episodes, ok = int(mask.sum()), int(np.asarray(successes)[mask].sum())
        rows.append({"from_mm": bounds[i], "to_mm": bounds[i + 1], "episodes": episodes,
                     "successes": ok, "success_rate": ok / episodes if episodes else None})
    return rows


def _line(rows: list[dict]) -> str:
    parts = []
    for row in rows:
        to = "" if row["to_mm"] == float("inf") else f"{row['to_mm']:g}"
        span = f">{row['from_mm']:g}" if not to else f"{row['from_mm']:g}-{to}"
        rate = "-" if row["success_rate"] is None else f"{100 * row['success_rate']:.1f} %"
        parts.append(f"{span} mm: {row['successes']}/{row['episodes']} ({rate})")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("evals", nargs="+", type=Path, metavar="EVAL.json")
    parser.add_argument("--bins-mm", nargs="+", type=float, default=[6.0, 12.0, 18.0],
                        metavar="MM", help="the bins' inner edges (mm, increasing)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every number here")
    args = parser.parse_args(argv)
    edges = list(args.bins_mm)
    if any(e <= 0 for e in edges) or edges != sorted(set(edges)):
        print(f"error: --bins-mm must be positive and increasing, got {edges}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        reports = [(path, *read_eval(path)) for path in args.evals]
        # each task once; a task file moved or removed since its run is refused here
        tasks = {ref: load_task(ref) for _, ref, _, _ in reports}
    except (BadEvalFile, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT

    by_task: dict[str, dict] = {}
    files = []
    for path, task_ref, seeds, successes in reports:
        name = tasks[task_ref].name
        pooled = by_task.setdefault(name, {"offsets": {}, "episodes": []})
        missing = [s for s in seeds if s not in pooled["offsets"]]
        if missing:
            pooled["offsets"].update(start_offsets_mm(tasks[task_ref], missing))
        offsets = [pooled["offsets"][s] for s in seeds]
        pooled["episodes"].extend(zip(offsets, successes))
        rows = binned(offsets, successes, edges)
        files.append({"file": str(path), "task": name, "bins": rows})
        print(f"{path}: {name}, {sum(successes)}/{len(successes)} succeeded; {_line(rows)}")
    totals = {}
    for name, pooled in by_task.items():
        offsets, successes = zip(*pooled["episodes"])
        rows = binned(list(offsets), list(successes), edges)
        middle = edges[len(edges) // 2] if len(edges) > 1 else edges[0]
        starts = list(pooled["offsets"].values())
        far = float(np.mean([o > middle for o in starts]))
        totals[name] = {"bins": rows, "distinct_starts": len(starts),
                        f"share_of_starts_beyond_{middle:g}_mm": far}
        print(f"{name}, all {len(offsets)} episodes: {_line(rows)}; {100 * far:.0f} % of the "
              f"{len(starts)} distinct starts beyond {middle:g} mm")
    if args.json:
        args.json.write_text(json.dumps({"bins_mm": edges, "files": files, "tasks": totals},
                                        indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
