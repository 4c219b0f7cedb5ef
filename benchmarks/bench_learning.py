"""Robot time to success of the sequential trainer on a PR2 task, over seeds.

    .venv/bin/python benchmarks/bench_learning.py                 # reach, MB-MPO, seeds 0 1
    .venv/bin/python benchmarks/bench_learning.py --task shape_matching --seeds 0 --budget-s 300
    .venv/bin/python benchmarks/bench_learning.py --quick          # a 2-iteration smoke run

Robot time is env steps x control period of the training rollouts (teleport resets take no
robot time); the deterministic evaluation episodes after each iteration are reported apart.
"Success" is the evaluation success rate (final distance below the task's threshold) reaching
80 %. Exit status 0 whatever the outcome: a benchmark reports.

The first line printed is the CPU (robot_app.cpu.header()): wall times depend on it. The learner
runs in float32 (DynamicsConfig's default). --quick: 2 iterations of 2 rollouts, at most 2 model
epochs and 1 policy step each, 1 evaluation episode, per seed, on one torch thread (a smoke
run, not a measurement); under 30 s with the default two seeds. The default run keeps torch's
default threads (2 here).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from robot_app import cpu
from robot_app.learning.sequential import SequentialConfig, train_sequential


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reach")
    parser.add_argument("--algo", default="mbmpo", choices=("mbmpo", "metrpo", "meppo"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--budget-s", type=float, default=600.0, help="robot-time budget (s)")
    parser.add_argument("--quick", action="store_true", help="2 tiny iterations (smoke test)")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    if args.quick:
        # Two OpenMP threads on a shared 2-core machine wait on the busy core at every op: a
        # quick seed took 8 s or 54 s from one minute to the next with 2, as the other
        # learners here (experiments.py, bench_gym.py, the async workers) run with 1.
        torch.set_num_threads(1)
    print(cpu.header(), flush=True)

    results = []
    for seed in args.seeds:
        config = SequentialConfig(
            task=args.task, algo=args.algo, seed=seed, robot_time_budget_s=args.budget_s,
            iterations=2 if args.quick else 60, rollouts_per_iteration=2 if args.quick else 5,
            max_epochs=2 if args.quick else 50, policy_steps=1 if args.quick else 5,
            eval_episodes=1 if args.quick else 5)
        started = time.monotonic()
        history = train_sequential(config)
        last = history[-1]
        success = last.eval_success_rate >= config.success_rate
        results.append({
            "seed": seed, "success": success, "iterations": len(history),
            "robot_time_s": last.robot_time_s, "env_steps": last.env_steps,
            "eval_robot_time_s": last.eval_robot_time_s,
            "eval_final_distance_m": last.eval_final_distance_m,
            "best_eval_final_distance_m": min(h.eval_final_distance_m for h in history),
            "wall_s": time.monotonic() - started})
        r = results[-1]
        print(f"{args.task} {args.algo} seed {seed}: "
              f"{'success' if success else 'no success'} after {r['robot_time_s']:.0f} s robot "
              f"time ({r['env_steps']} steps, {r['iterations']} iterations), eval final distance "
              f"{r['eval_final_distance_m']:.4f} m (best {r['best_eval_final_distance_m']:.4f} m), "
              f"wall {r['wall_s']:.0f} s", flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
