"""The seed paper's claim, measured: asynchronous learning takes the robot's collection time.

    .venv/bin/python benchmarks/bench_async.py                       # ratio: 40 trajectories each
    .venv/bin/python benchmarks/bench_async.py --success --seeds 0 1 # robot time to success
    .venv/bin/python benchmarks/bench_async.py --quick               # smoke run, < 30 s

Part 1, ratio (realtime pacing, PR2Reach, the same N trajectories in both modes):
  wall / collection, where wall runs from the first episode's start to the end of learning and
  collection is the sum of the episodes' wall durations (what the arm alone would take). Async
  MB-MPO learns while the arm moves (goal <= 1.02, the limit is 1.00); sequential MB-MPO (N=5
  rollouts, E<=50 epochs, G=5 steps per iteration) stops the arm while it learns. Both final
  policies are then evaluated the same way (10 deterministic episodes on a simulated arm),
  which compares them at equal robot time. Process start-up (spawning the workers, a few
  seconds) comes before the first episode and is reported apart.

Part 2, --success: training robot time until the evaluation success rate reaches 80 %, async
(the evaluator runs beside the run on its own simulated arm) vs sequential (evaluation after
each iteration), per seed, up to --budget-s of robot time.

Exit status 0 whatever the outcome: a benchmark reports.

The first line printed is the CPU (robot_app.cpu.header(); threads: this process's, which the
sequential mode learns with; each async worker uses AsyncConfig.torch_threads, 1). Both modes
learn in float32. --quick: 5 trajectories at time scale 10 (15 s of robot time, 1.5 s of
collection wall time per mode: one sequential iteration) and 3 final evaluation episodes; the
sequential fit, process start-up and the final evaluations come on top of that (under 30 s in
all on this 2-core machine, measured).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from _timing import write_json

from robot_app import cpu
from robot_app.evaluation import evaluate_policy_checkpoint
from robot_app.learning.runtime import LocalRuntime
from robot_app.learning.sequential import SequentialConfig, train_sequential
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import write_run_config
from robot_app.tasks import load_task


def run_async(task: str, trajectories: int, seed: int, time_scale: float, out: Path,
              success: bool, budget_s: float) -> dict:
    config = AsyncConfig(task=task, seed=seed, time_scale=time_scale,
                         total_trajectories=trajectories, robot_time_budget_s=budget_s,
                         stop_on_success=success, eval_episodes=5 if success else 0)
    run_dir = out / f"async-seed{seed}"
    run_dir.mkdir(parents=True)
    write_run_config(run_dir, "async", config, runtime="local")
    launched = time.time()
    p = LocalRuntime(config, run_dir, tensorboard=False).run().snapshot()
    wall = p["learning_ended"] - p["collection_started"]
    return {"mode": "async", "seed": seed, "trajectories": p["trajectories"],
            "robot_time_s": p["robot_time_s"], "wall_s": wall, "collection_s": p["collection_s"],
            "ratio": wall / p["collection_s"], "startup_s": p["collection_started"] - launched,
            "success_robot_time_s": p["success_robot_time_s"], "run_dir": str(run_dir)}


def run_sequential(task: str, trajectories: int, seed: int, time_scale: float, out: Path,
                   success: bool, budget_s: float) -> dict:
    rollouts = 5
    config = SequentialConfig(task=task, seed=seed, pacing="realtime", time_scale=time_scale,
                              iterations=max(1, trajectories // rollouts) if not success else 1000,
                              rollouts_per_iteration=rollouts, robot_time_budget_s=budget_s,
                              stop_on_success=success, eval_episodes=5 if success else 0)
    run_dir = out / f"sequential-seed{seed}"
    run_dir.mkdir(parents=True)
    write_run_config(run_dir, "sequential", config)
    started = time.monotonic()
    history = train_sequential(config, checkpoint_dir=run_dir / "checkpoints")
    wall = time.monotonic() - started
    last = history[-1]
    reached = [h.robot_time_s for h in history if h.eval_success_rate >= config.success_rate]
    horizon = load_task(task).control.horizon_steps
    return {"mode": "sequential", "seed": seed, "trajectories": last.env_steps // horizon,
            "robot_time_s": last.robot_time_s, "wall_s": wall,
            "collection_s": last.collection_wall_s, "ratio": wall / last.collection_wall_s,
            "startup_s": 0.0, "success_robot_time_s": reached[0] if reached else float("nan"),
            "run_dir": str(run_dir)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reach")
    parser.add_argument("--trajectories", type=int, default=40)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="robot seconds per wall second (1: real time, as the issue asks)")
    parser.add_argument("--success", action="store_true",
                        help="part 2: robot time to success instead of the ratio")
    parser.add_argument("--budget-s", type=float, default=600.0, help="part 2 robot-time budget")
    parser.add_argument("--quick", action="store_true",
                        help="5 trajectories at time scale 10, 3 evaluation episodes (< 30 s)")
    parser.add_argument("--out", default=None, help="keep the run folders here")
    parser.add_argument("--modes", nargs="+", default=["async", "sequential"],
                        choices=("async", "sequential"),
                        help="which to run (sequential's robot time to success does not depend "
                             "on pacing: benchmarks/bench_learning.py measures it fast)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    print(cpu.header(), flush=True)
    eval_episodes = 10
    if args.quick:  # a smoke run: one sequential iteration, a short async run
        args.trajectories, args.time_scale, eval_episodes = 5, 10.0, 3
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_async-"))
    budget = args.budget_s if args.success else 10_000.0
    if args.success:  # the robot-time budget or success ends these runs, not a count
        args.trajectories = 100_000

    results = []
    for seed in args.seeds:
        for runner in [{"async": run_async, "sequential": run_sequential}[m] for m in args.modes]:
            r = runner(args.task, args.trajectories, seed, args.time_scale, out, args.success,
                       budget)
            report = evaluate_policy_checkpoint(r["run_dir"], episodes=eval_episodes,
                                                seed=1000 + seed)
            r.update(eval_median_final_distance_m=report.median_final_distance_m,
                     eval_success_rate=report.success_rate)
            results.append(r)
            print(f"{r['mode']:10s} seed {seed}: {r['trajectories']} trajectories, "
                  f"{r['robot_time_s']:.0f} s robot time; wall {r['wall_s']:.1f} s / collection "
                  f"{r['collection_s']:.1f} s = {r['ratio']:.3f} (start-up {r['startup_s']:.1f} "
                  f"s before); final policy: median distance "
                  f"{r['eval_median_final_distance_m']:.4f} m, success {r['eval_success_rate']:.0%}"
                  + (f"; success at {r['success_robot_time_s']:.0f} s robot time"
                     if args.success else ""), flush=True)

    print(f"\n{args.task}, time scale {args.time_scale:g}, run folders in {out}")
    print(f"{'mode':10s} {'wall/collection':>16s} {'final d (m)':>12s} {'eval ok':>8s} "
          f"{'robot s to success':>19s}")
    for mode in args.modes:
        rows = [r for r in results if r["mode"] == mode]
        ratio = statistics.median(r["ratio"] for r in rows)
        distance = statistics.median(r["eval_median_final_distance_m"] for r in rows)
        ok = statistics.median(r["eval_success_rate"] for r in rows)
        to_success = [r["success_robot_time_s"] for r in rows]
        shown = ", ".join("-" if t != t else f"{t:.0f}" for t in to_success)
        print(f"{mode:10s} {ratio:16.3f} {distance:12.4f} {ok:8.0%} {shown:>19s}")
    write_json(args.json, {"task": args.task, "time_scale": args.time_scale,
                           "trajectories": args.trajectories, "results": results})


if __name__ == "__main__":
    main()
