"""Replays the physical reset from where recorded trajectories left the arm: the guarded move
(robot_app.control.reset_move: straight, detour, push ended) against the straight move alone,
on the MuJoCo arm, from the same states.

    .venv/bin/python benchmarks/bench_reset_replay.py RUN_OR_RUNS_DIR... [--first N] [--json F]

Each argument is a run folder (robot-app run's, with task.toml and data/traj-*.npz) or a folder
holding run folders at any depth. From every trajectory among the first N of each run (default
60: the flailing ones, where resets go wrong), the arm is placed at the trajectory's last
state (q rad, qd rad/s) and both moves run to the task's start, without the safety layer or
the control loop (MuJoCo steps only, so thousands take a minute). Robot time is simulated
time: the figures do not depend on the CPU. A run whose task is not in tasks/ is skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tomllib
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_reset import unguarded  # noqa: E402
from robot_app import cpu  # noqa: E402
from robot_app.control import reset_move  # noqa: E402
from robot_app.control.pd import JointMove  # noqa: E402
from robot_app.errors import RobotAppError  # noqa: E402
from robot_app.kinematics import ArmKinematics  # noqa: E402
from robot_app.robot.sim import ArmSim  # noqa: E402
from robot_app.tasks import load_task  # noqa: E402
from robot_app.types import OBS_DIM  # noqa: E402


def run_folders(paths: list[Path]) -> list[Path]:
    """Every run folder (one with task.toml and data/) at or under the given paths."""
    found = []
    for path in paths:
        if not path.exists():
            raise SystemExit(f"{path}: no such folder")
        candidates = [path, *path.rglob("task.toml")]
        for candidate in candidates:
            folder = candidate.parent if candidate.name == "task.toml" else candidate
            if (folder / "task.toml").is_file() and (folder / "data").is_dir():
                found.append(folder)
    return sorted(set(found))


def replay(folder: Path, first: int, arms: dict) -> list[dict]:
    """Both moves from the last state of each of the run's first `first` trajectories."""
    try:
        name = tomllib.loads((folder / "task.toml").read_text())["name"]
        if name not in arms:
            task = load_task(name)
            arms[name] = (task, ArmKinematics.from_task(task), ArmSim(task))
    except (RobotAppError, KeyError, tomllib.TOMLDecodeError) as error:
        print(f"  skipped {folder}: {error}", file=sys.stderr)
        return []
    task, kinematics, sim = arms[name]
    rows = []
    for path in sorted((folder / "data").glob("traj-*.npz"))[:first]:
        end = np.load(path)["next_obs"][-1].astype(float)
        row = {"run": str(folder), "trajectory": path.name, "task": name}
        for label in ("guarded", "straight"):
            sim.reset(end[:7], end[7:14])
            observation = np.zeros(OBS_DIM)
            observation[:7], observation[7:14] = sim.q, sim.qd

            def step(torques):
                sim.step(torques)
                following = np.zeros(OBS_DIM)
                following[:7], following[7:14] = sim.q, sim.qd
                return following

            with contextlib.nullcontext() if label == "guarded" else unguarded():
                _, outcome, seconds = reset_move.move_to_start(
                    JointMove, task, kinematics, task.initial_q, observation, step)
            row[label] = {"outcome": outcome, "seconds": round(float(seconds), 3)}
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--first", type=int, default=60)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    print(cpu.header())
    folders = run_folders(args.paths)
    arms: dict = {}
    rows = [row for folder in folders for row in replay(folder, args.first, arms)]
    if not rows:
        print(f"no trajectories found under {', '.join(map(str, args.paths))}")
        return 1
    print(f"{len(rows)} trajectory ends from {len(folders)} runs (the first {args.first} of each)")
    summary = {}
    for label in ("straight", "guarded"):
        outcomes = Counter(row[label]["outcome"] for row in rows)
        seconds = np.array([row[label]["seconds"] for row in rows])
        summary[label] = {"outcomes": dict(outcomes), "total_s": float(seconds.sum()),
                          "p99_s": float(np.percentile(seconds, 99))}
        print(f"  {label:8s} total {seconds.sum():7.0f} s  p99 {np.percentile(seconds, 99):5.2f} s  "
              + "  ".join(f"{k}: {v}" for k, v in sorted(outcomes.items())))
    later = [row["guarded"]["seconds"] - row["straight"]["seconds"] for row in rows
             if row["straight"]["outcome"] == reset_move.REACHED]
    summary["slower_than_straight_s"] = {"over_0.5": sum(d > 0.5 for d in later),
                                         "over_1.0": sum(d > 1.0 for d in later)}
    print(f"  of the moves the straight one completes, the guarded one is > 0.5 s slower in "
          f"{summary['slower_than_straight_s']['over_0.5']}, > 1 s in "
          f"{summary['slower_than_straight_s']['over_1.0']}")
    print(f"  guarded / straight total robot time: "
          f"{summary['guarded']['total_s'] / summary['straight']['total_s']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"meta": {"first": args.first, "runs": len(folders),
                                                  "cpu": {**asdict(cpu.detect()),
                                                          "header": cpu.header()}},
                                         "summary": summary, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
